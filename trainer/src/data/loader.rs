//! Loads, augments and batches samples on background threads so the training step never waits on I/O.
//!
//! Every sample's augmentation is seeded from (seed, epoch, position), so a run is repeatable no matter
//! how the worker threads are scheduled.

use super::augment::{flip_sample, informed_crop, Flip};
use super::dataset::{Dataset, Sample};
use anyhow::{Context, Result};
use rand::seq::SliceRandom;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::sync::mpsc;
use std::sync::Arc;
use std::thread;

#[derive(Clone, Copy, Debug)]
pub struct LoaderOptions {
    pub batch: usize,
    pub shuffle: bool,
    pub flips: bool,
    /// Random x-y crop side in voxels (None = full grid).
    pub crop: Option<usize>,
    /// Random crops drawn per sample; the one with the most labelled voxels is kept (1 = plain random).
    pub crop_candidates: usize,
    /// Per-class crop scores ([`super::augment::CropFocus::Rare`]); None counts labelled voxels.
    pub crop_scores: Option<[f32; 20]>,
    /// Yaw, pitch and dropped beams, applied before the crop.
    pub sensor: super::sensor::SensorAugment,
    pub seed: u64,
    pub workers: usize,
    /// Use at most this many samples per epoch (None = all).
    pub limit: Option<usize>,
}

impl Default for LoaderOptions {
    /// Full-size frames in dataset order, unaugmented, one per batch, on two loader threads: what an
    /// evaluation reads; training sets every field from its run's options
    /// ([`crate::train::options::TrainOptions::loader`]).
    fn default() -> Self {
        LoaderOptions {
            batch: 1,
            shuffle: false,
            flips: false,
            crop: None,
            crop_candidates: 1,
            crop_scores: None,
            sensor: super::sensor::SensorAugment::default(),
            seed: 0,
            workers: 2,
            limit: None,
        }
    }
}

/// The sample order of one epoch.
pub fn epoch_order(len: usize, opts: &LoaderOptions, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    if opts.shuffle {
        let mut rng = ChaCha8Rng::seed_from_u64(
            opts.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        order.shuffle(&mut rng);
    }
    if let Some(n) = opts.limit {
        order.truncate(n);
    }
    order
}

fn prepare(ds: &Dataset, index: usize, opts: &LoaderOptions, seed: u64) -> Result<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut s = ds.load(index)?;
    // Drawn only when asked, so runs without it keep their random streams.
    if opts.sensor.layer_drop > 0.0 && rng.random::<f32>() < opts.sensor.layer_drop {
        let layers =
            super::layers::LAYER_COUNTS[rng.random_range(0..super::layers::LAYER_COUNTS.len())];
        if let Some(g) = ds.load_layers(index, layers)? {
            s.occupancy = g;
        }
    }
    opts.sensor.apply(&mut s, &mut rng)?;
    if let Some(side) = opts.crop {
        s = informed_crop(
            &s,
            side,
            opts.crop_candidates,
            opts.crop_scores.as_ref(),
            &mut rng,
        )?;
    }
    if opts.flips {
        flip_sample(&mut s, Flip::random(&mut rng))?;
    }
    Ok(s)
}

/// Yields the batches of one epoch in order; loading runs ahead on `workers` threads.
pub struct EpochLoader {
    rx: mpsc::Receiver<(usize, Result<Sample>)>,
    pending: BTreeMap<usize, Result<Sample>>,
    next: usize,
    total: usize,
    batch: usize,
    _workers: Vec<thread::JoinHandle<()>>,
}

impl EpochLoader {
    pub fn new(ds: Arc<Dataset>, opts: LoaderOptions, epoch: usize) -> EpochLoader {
        let opts = LoaderOptions {
            sensor: opts.sensor.at_epoch(epoch),
            ..opts
        };
        let order = Arc::new(epoch_order(ds.len(), &opts, epoch));
        let total = order.len();
        let workers = opts.workers.max(1);
        // Bounded: at most a few batches are held in memory ahead of the training step.
        let (tx, rx) = mpsc::sync_channel(opts.batch.max(1) * 2);
        let handles = (0..workers)
            .map(|w| {
                let (ds, order, tx) = (ds.clone(), order.clone(), tx.clone());
                thread::spawn(move || {
                    for pos in (w..order.len()).step_by(workers) {
                        let seed = opts.seed
                            ^ ((epoch as u64) << 32)
                            ^ (pos as u64).wrapping_mul(0x2545_F491_4F6C_DD1D);
                        let r = prepare(&ds, order[pos], &opts, seed).with_context(|| {
                            format!(
                                "loading frame {}",
                                ds.frames[order[pos]].path("bin").display()
                            )
                        });
                        if tx.send((pos, r)).is_err() {
                            return; // the consumer stopped early
                        }
                    }
                })
            })
            .collect();
        EpochLoader {
            rx,
            pending: BTreeMap::new(),
            next: 0,
            total,
            batch: opts.batch.max(1),
            _workers: handles,
        }
    }

    pub fn len_samples(&self) -> usize {
        self.total
    }

    fn next_sample(&mut self) -> Result<Sample> {
        loop {
            if let Some(s) = self.pending.remove(&self.next) {
                self.next += 1;
                return s;
            }
            let (pos, s) = self.rx.recv().context("a data loader thread died")?;
            self.pending.insert(pos, s);
        }
    }
}

impl Iterator for EpochLoader {
    type Item = Result<Vec<Sample>>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.total {
            return None;
        }
        let n = self.batch.min(self.total - self.next);
        Some((0..n).map(|_| self.next_sample()).collect())
    }
}
