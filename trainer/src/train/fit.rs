//! The training loop: epochs of Adam over the loader, validation at every scale with the runtime's
//! metrics, a JSON-lines log, `last`/`best` checkpoints and the training-curve PNG in the run directory.
//!
//! Crash safety: every file is replaced atomically, the log before the checkpoint, and the checkpoint
//! file carries weights and optimizer state together. `--resume` takes the epoch from the checkpoint and
//! drops any log line written after it, so a killed run continues from its last completed epoch.

use super::checkpoint::{self, CheckpointMeta};
use super::curve;
use super::evaluate::{batch_tensors, evaluate, labels_of, to_u8, trained_scales, EvalResult};
use super::loss::{class_weight_tensor, total_loss, weights_from_counts, ClassWeighting};
use super::optim::Adam;
use super::run_log::{read_log, write_log, EpochRecord, RunPaths};
use crate::data::augment::{rare_scores, CropFocus};
use crate::data::dataset::Dataset;
use crate::data::loader::{EpochLoader, LoaderOptions};
use crate::data::sensor::SensorAugment;
use crate::model::{HeadWindow, ModelConfig, Net, Variant};
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::metrics::Confusion;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainOptions {
    pub data: PathBuf,
    pub out: PathBuf,
    pub epochs: usize,
    pub batch: usize,
    /// Random x-y crop side for training samples (the network is fully convolutional in x and y).
    pub crop: Option<usize>,
    /// Crops drawn per sample, the most labelled one kept ([`crate::data::augment::informed_crop`]).
    #[serde(default = "one")]
    pub crop_candidates: usize,
    /// What makes one candidate crop better ([`CropFocus`]).
    #[serde(default)]
    pub crop_focus: CropFocus,
    /// Yaw and pitch about the sensor and dropped beams ([`crate::data::sensor`]).
    #[serde(default)]
    pub sensor: SensorAugment,
    /// Loss weights per class: the reference's, or from the class shares of `data`'s training frames.
    #[serde(default)]
    pub class_weights: ClassWeighting,
    pub lr: f64,
    /// Learning-rate factor per epoch (the reference's 0.98).
    pub lr_decay: f64,
    pub seed: u64,
    pub variant: Variant,
    pub grid: GridDims,
    pub release: String,
    pub train_sequences: Vec<String>,
    pub val_sequences: Vec<String>,
    pub flips: bool,
    pub workers: usize,
    /// Cap on training samples per epoch and on validation frames (None = all).
    pub max_train: Option<usize>,
    pub max_val: Option<usize>,
    pub threads: Option<usize>,
    /// cpu, cuda or auto (cuda when libtorch sees a GPU).
    pub device: String,
    /// Start from these weights (fine-tuning) instead of the reference initialization; the optimizer
    /// starts fresh.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Validation root when it is not `data` (the real protocol scores on frames built another way).
    #[serde(default)]
    pub val_data: Option<PathBuf>,
    /// Each frame of `data` appears this many times per epoch (with its own crop and flip), so a small
    /// real set is not drowned by `mix`.
    #[serde(default = "one")]
    pub repeat: usize,
    /// Extra training frames from another root (e.g. simulated ones beside real fine-tuning frames).
    #[serde(default)]
    pub mix: Option<MixData>,
    /// The first this many epochs train the coarse heads only and never compute the 1:1 branch,
    /// whose 3D head is most of a step's cost: several trunk updates for the price of one.
    #[serde(default)]
    pub coarse_epochs: usize,
    /// Train for the observed-voxel rule the runtime labels with: where the input scan hit a voxel,
    /// the loss leaves empty out of the softmax (and ignores the rare empty target there), so the
    /// heads learn only which class a hit voxel is, never whether it is empty.
    #[serde(default)]
    pub observed_loss: bool,
    /// In epochs that train it, the 1:1 head runs on a random window of this side of each batch's
    /// crop ([`HeadWindow`]), at about (side / crop)^2 of its cost; the rest of the network, and
    /// every coarser head, still sees the whole crop.
    #[serde(default)]
    pub head_window: Option<usize>,
    /// Validate after every this many epochs and after the last one (a full-size validation pass
    /// costs about half a windowed fine-tuning epoch; a run whose last epoch alone matters skips the rest).
    #[serde(default = "one")]
    pub val_every: usize,
    #[serde(skip)]
    pub progress: bool,
}

/// [`TrainOptions::observed_loss`]: per scale, the logits with empty pushed out of reach where the
/// input `x` hit the voxel, and the targets with empty there ignored.
fn observed_targets(
    outs: &[Tensor],
    targets: &[Tensor],
    x: &Tensor,
    scales: &[Scale],
) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
    let mut o = Vec::with_capacity(outs.len());
    let mut t = Vec::with_capacity(outs.len());
    for ((logits, target), &scale) in outs.iter().zip(targets).zip(scales) {
        let hit = super::evaluate::hit_mask(x, scale)?;
        let size = logits.size();
        // -1e4 on class 0 (not -inf: the softmax stays finite and its gradient exact zero there).
        let empty = hit.unsqueeze(1).to_kind(logits.kind()) * -1e4;
        let rest = Tensor::zeros(
            [size[0], size[1] - 1, size[2], size[3], size[4]],
            (logits.kind(), logits.device()),
        );
        o.push(logits + Tensor::cat(&[empty, rest], 1));
        let drop = hit.logical_and(&target.eq(0));
        t.push(target.masked_fill(&drop, lmsc_runtime::grid::IGNORE_LABEL as i64));
    }
    Ok((o, t))
}

fn one() -> usize {
    1
}

/// A window of `side` (at most the batch's) at a uniform random place in the batch `x` `[B, X, Y, Z]`.
fn head_window(x: &Tensor, side: usize, rng: &mut impl Rng) -> HeadWindow {
    let size = x.size();
    let (sx, sy) = (size[1] as usize, size[2] as usize);
    let side = side.min(sx).min(sy);
    HeadWindow {
        x: rng.random_range(0..=sx - side),
        y: rng.random_range(0..=sy - side),
        side,
    }
}

/// Training frames of a second dataset, mixed into every epoch.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MixData {
    pub data: PathBuf,
    pub sequences: Vec<String>,
    /// At most this many of its frames per epoch (a different random subset each epoch).
    pub per_epoch: usize,
}

#[derive(Debug)]
pub struct TrainSummary {
    pub run: PathBuf,
    pub best: PathBuf,
    pub last: PathBuf,
    pub records: Vec<EpochRecord>,
}

pub fn parse_device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        "cuda" => bail!("--device cuda: libtorch sees no CUDA GPU here; use --device cpu"),
        "auto" => Ok(Device::cuda_if_available()),
        other => bail!("--device {other:?}: expected cpu, cuda or auto"),
    }
}

/// The options a resumed run goes on with: the saved ones, except that the schedule may be extended
/// and libtorch's thread count fit to the machine it resumes on.
fn resumed_options(mut prev: TrainOptions, given: &TrainOptions) -> TrainOptions {
    prev.epochs = given.epochs.max(prev.epochs);
    if given.threads.is_some() {
        prev.threads = given.threads;
    }
    prev.progress = given.progress;
    prev.out = given.out.clone();
    prev
}

/// Trains a fresh run in `opts.out`, or continues the run there when `resume` is set.
pub fn train(mut opts: TrainOptions, resume: bool) -> Result<TrainSummary> {
    let paths = RunPaths::new(&opts.out);
    if resume {
        let saved = std::fs::read(&paths.options).with_context(|| {
            format!(
                "--resume {}: no options.json (not a run directory?)",
                opts.out.display()
            )
        })?;
        let prev: TrainOptions = serde_json::from_slice(&saved)
            .with_context(|| format!("parsing {}", paths.options.display()))?;
        opts = resumed_options(prev, &opts);
    } else if paths.last.exists() {
        bail!(
            "{} already holds a run; pass --resume {0} to continue it or choose another --out",
            opts.out.display()
        );
    }
    if let Some(t) = opts.threads {
        tch::set_num_threads(t as i32);
    }
    let device = parse_device(&opts.device)?;
    let release: Release = opts.release.parse()?;
    // Open the data before creating anything, so a bad root leaves no run directory behind.
    let train_ds = Arc::new(training_set(&opts, release)?);
    let val_root = opts.val_data.as_ref().unwrap_or(&opts.data);
    let val_ds = Dataset::open(val_root, &opts.val_sequences, opts.grid, release)
        .context("validation set")?;
    if let Some(c) = opts.crop {
        ensure!(
            c % 8 == 0 && c > 0,
            "--crop {c}: must be a positive multiple of 8"
        );
    }
    opts.sensor.validate()?;
    ensure!(
        opts.val_every >= 1,
        "--val-every {}: must be at least 1",
        opts.val_every
    );
    if let Some(w) = opts.head_window {
        let crop = opts.crop.unwrap_or(opts.grid.x.min(opts.grid.y));
        ensure!(
            w > 0 && w <= crop,
            "--head-window {w}: must be between 1 and the training crop's side ({crop})"
        );
        ensure!(
            !opts.observed_loss,
            "--head-window and --observed-loss cannot be combined (the observed loss reads the whole crop's hits)"
        );
    }
    if opts.coarse_epochs > 0 && opts.coarse_epochs >= opts.epochs {
        // Legitimate as the first stage of a run resumed later with more epochs; a slip otherwise.
        eprintln!(
            "warning: --coarse-epochs {} >= --epochs {}: the 1:1 head does not train in this run",
            opts.coarse_epochs, opts.epochs
        );
    }
    train_ds
        .load(0)
        .context("reading the first training frame")?;
    for n in [&train_ds.notice, &val_ds.notice].into_iter().flatten() {
        eprintln!("{n}");
    }

    tch::manual_seed(opts.seed as i64);
    let cfg = ModelConfig {
        grid: opts.grid,
        num_classes: lmsc_runtime::grid::NUM_CLASSES,
        variant: opts.variant,
    };
    let mut net = Net::new(cfg, device)?;
    // A run resumed before its first checkpoint starts from its initial weights like a fresh one.
    if let (Some(init), false) = (&opts.init, resume && paths.last.exists()) {
        let meta = checkpoint::read_meta(init).with_context(|| {
            format!(
                "--init {}: not a checkpoint of this project",
                init.display()
            )
        })?;
        ensure!(
            meta.model == cfg,
            "--init {}: its model ({:?}) differs from this run's ({cfg:?})",
            init.display(),
            meta.model
        );
        net.vs
            .load(init)
            .with_context(|| format!("loading the initial weights {}", init.display()))?;
    }
    let trainable: Vec<(String, Tensor)> = net.trainable_named();
    let mut adam = Adam::new(trainable, opts.lr);
    let mut records = Vec::new();
    let mut start_epoch = 0;
    // A run killed before its first checkpoint has only its options: the folder may be missing too.
    std::fs::create_dir_all(paths.last.parent().context("run dir")?)
        .with_context(|| format!("creating run directory {}", opts.out.display()))?;
    if resume && !paths.last.exists() {
        // Killed during its first epoch: nothing to load, and any log line has no checkpoint behind it.
        eprintln!(
            "resuming {} after epoch 0 (no checkpoint yet)",
            opts.out.display()
        );
    } else if resume {
        let named = checkpoint::read_tensors(&paths.last)?;
        net.vs
            .load(&paths.last)
            .with_context(|| format!("loading {}", paths.last.display()))?;
        adam.load_state(&named, &paths.last)?;
        start_epoch = named
            .get("train.epoch")
            .context("checkpoint has no train.epoch")?
            .int64_value(&[0]) as usize;
        records = read_log(&paths.log)?;
        records.retain(|r| r.epoch <= start_epoch);
        // A resumed run already at its schedule's end would otherwise "succeed" doing nothing.
        if start_epoch >= opts.epochs {
            bail!(
                "nothing to do: the run already completed {start_epoch} epochs (raise --epochs to continue)"
            );
        }
        eprintln!("resuming {} after epoch {start_epoch}", opts.out.display());
    } else {
        write_atomic(&paths.options, &serde_json::to_vec_pretty(&opts)?)?;
    }

    let scales = trained_scales(opts.variant);
    // The class counts of the run's own frames (not the mixed-in ones), read once for whichever of
    // the loss weights and the crop scores needs them.
    let own_counts =
        if opts.class_weights != ClassWeighting::Reference || opts.crop_focus == CropFocus::Rare {
            let own = train_ds.mix_start.unwrap_or(train_ds.frames.len());
            Some(train_ds.class_counts(&train_ds.frames[..own])?)
        } else {
            None
        };
    let weights = match (opts.class_weights, &own_counts) {
        (w, Some(counts)) if w != ClassWeighting::Reference => {
            let values = weights_from_counts(counts, w);
            if opts.progress {
                eprintln!(
                    "class weights ({w:?}, from the training frames, empty = 1): {values:.1?}"
                );
            }
            Tensor::from_slice(&values)
                .to_kind(Kind::Float)
                .to_device(device)
        }
        _ => class_weight_tensor(cfg.num_classes, device)?,
    };
    let crop_scores = match (opts.crop_focus, &own_counts) {
        (CropFocus::Rare, Some(counts)) => {
            let scores = rare_scores(counts);
            if opts.progress {
                eprintln!("crop scores per class (rare focus): {scores:.1?}");
            }
            Some(scores)
        }
        _ => None,
    };
    let loader_opts = LoaderOptions {
        batch: opts.batch,
        shuffle: true,
        flips: opts.flips,
        crop: opts.crop,
        crop_candidates: opts.crop_candidates,
        crop_scores,
        sensor: opts.sensor,
        seed: opts.seed,
        workers: opts.workers,
        limit: opts.max_train,
    };
    let best_of = |rs: &[EpochRecord]| {
        rs.iter()
            .filter_map(|r| r.val_at(Scale::S1_1).map(|m| (m.miou, r.epoch)))
            .fold((f64::NEG_INFINITY, 0), |a, b| if b.0 > a.0 { b } else { a })
    };
    for epoch in start_epoch + 1..=opts.epochs {
        let lr = opts.lr * opts.lr_decay.powi(epoch as i32 - 1);
        adam.lr = lr;
        tch::manual_seed(opts.seed as i64 + epoch as i64);
        let epoch_scales = epoch_scales(&scales, epoch, opts.coarse_epochs);
        let loader = EpochLoader::new(epoch_set(&train_ds, &opts, epoch), loader_opts, epoch);
        let total = loader.len_samples();
        let pb = super::progress_bar(total as u64, &format!("epoch {epoch}"), opts.progress);
        let t0 = Instant::now();
        let (mut loss_sum, mut seen) = (0.0, 0usize);
        let mut train_conf = Confusion::new();
        let mut window_rng = ChaCha8Rng::seed_from_u64(opts.seed ^ ((epoch as u64) << 32));
        for b in loader {
            let b = b?;
            let (x, mut targets) = batch_tensors(&b, &epoch_scales, device)?;
            let window = match opts.head_window {
                Some(side) if epoch_scales[0] == Scale::S1_1 => {
                    let w = head_window(&x, side, &mut window_rng);
                    targets[0] = targets[0].narrow(1, w.x as i64, w.side as i64).narrow(
                        2,
                        w.y as i64,
                        w.side as i64,
                    );
                    Some(w)
                }
                _ => None,
            };
            let outs = match window {
                Some(w) => net.forward_windowed(&x, &epoch_scales, true, w)?,
                None => net.forward(&x, &epoch_scales, true)?,
            };
            let (loss, _) = match opts.observed_loss {
                true => {
                    let (outs, targets) = observed_targets(&outs, &targets, &x, &epoch_scales)?;
                    total_loss(&outs, &targets, &weights)?
                }
                false => total_loss(&outs, &targets, &weights)?,
            };
            adam.zero_grad();
            loss.backward();
            adam.step();
            let (pred, gt) = (labels_of(&outs[0]), &targets[0]);
            train_conf.add(&to_u8(&pred)?, &to_u8(gt)?, None)?;
            let l = loss.double_value(&[]);
            ensure!(
                l.is_finite(),
                "epoch {epoch}: loss became {l}; try a lower --lr"
            );
            loss_sum += l * b.len() as f64;
            seen += b.len();
            pb.inc(b.len() as u64);
            let rate = seen as f64 / t0.elapsed().as_secs_f64();
            pb.set_message(format!(
                "loss {:.4} lr {lr:.2e} {rate:.2} samples/s",
                loss_sum / seen as f64
            ));
        }
        pb.finish_and_clear();
        let train_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        // `max_val: Some(0)` trains without validation (the protocol scores its folds once, at the end);
        // coarse epochs validate only at their last: a validation pass costs about one coarse epoch.
        let last = epoch == opts.epochs;
        let skip = opts.max_val == Some(0)
            || (epoch < opts.coarse_epochs && !last)
            || (!epoch.is_multiple_of(opts.val_every) && !last);
        let eval = if skip {
            EvalResult {
                per_scale: vec![],
                confusions: vec![],
            }
        } else {
            evaluate(
                &net,
                &val_ds,
                opts.max_val,
                opts.batch.min(2),
                opts.progress,
            )?
        };
        let rec = EpochRecord {
            epoch,
            lr,
            train_loss: loss_sum / seen.max(1) as f64,
            train_samples: seen,
            train_seconds,
            train_iou: train_conf.report().iou_completion,
            train_miou: train_conf.report().miou,
            train_scale: epoch_scales[0].name().to_string(),
            val: eval.metrics(),
            val_seconds: t1.elapsed().as_secs_f64(),
        };
        if opts.progress && eval.per_scale.is_empty() {
            eprintln!(
                "epoch {epoch}/{}: train loss {:.4} ({seen} samples, {:.0} s)",
                opts.epochs, rec.train_loss, train_seconds
            );
        } else if opts.progress {
            eprintln!(
                "epoch {epoch}/{}: train loss {:.4} ({seen} samples, {:.0} s), validation ({:.0} s):\n{}",
                opts.epochs,
                rec.train_loss,
                train_seconds,
                rec.val_seconds,
                eval.table()
            );
        }
        records.push(rec);
        let (best_miou, best_epoch) = best_of(&records);
        let meta = CheckpointMeta {
            format: checkpoint::FORMAT,
            model: cfg,
            epoch,
            lr: opts.lr * opts.lr_decay.powi(epoch as i32),
            // No validation yet (or at all): 0, which JSON can hold (-inf it cannot).
            best_miou: if best_miou.is_finite() {
                best_miou
            } else {
                0.0
            },
            best_epoch,
            run: run_description(&opts, &records),
            fusion: Default::default(),
        };
        write_log(&paths.log, &records)?;
        let mut extra = adam.state();
        extra.push(("train.epoch".into(), Tensor::from_slice(&[epoch as i64])));
        if best_epoch == epoch || (best_epoch == 0 && epoch == opts.epochs) {
            checkpoint::save(&net, &paths.best, &meta, &[])?;
        }
        checkpoint::save(&net, &paths.last, &meta, &extra)?;
        if let Err(e) = curve::write_curve(&paths.curve, &records) {
            eprintln!("warning: training curve not drawn: {e:#}");
        }
    }
    if records.is_empty() {
        bail!(
            "nothing to do: the run already completed {} epochs (raise --epochs to continue)",
            start_epoch
        );
    }
    Ok(TrainSummary {
        run: paths.dir.clone(),
        best: paths.best.clone(),
        last: paths.last.clone(),
        records,
    })
}

/// The training frames: `data`'s sequences, each frame `repeat` times, then `mix`'s frames.
fn training_set(opts: &TrainOptions, release: Release) -> Result<Dataset> {
    ensure!(opts.repeat >= 1, "repeat must be at least 1");
    let mut ds = Dataset::open(&opts.data, &opts.train_sequences, opts.grid, release)
        .context("training set")?;
    let own = ds.frames.clone();
    for _ in 1..opts.repeat {
        ds.frames.extend(own.iter().cloned());
    }
    if let Some(m) = &opts.mix {
        let extra = Dataset::open(&m.data, &m.sequences, opts.grid, release)
            .with_context(|| format!("mixed-in training set {}", m.data.display()))?;
        if ds.notice.is_none() {
            ds.notice = extra.notice;
        }
        ds.mix_start = Some(ds.frames.len());
        ds.frames.extend(extra.frames);
    }
    Ok(ds)
}

/// The heads an epoch trains: all of `scales` (finest first), less 1:1 during the first
/// `coarse_epochs` when a coarser head is there to train instead.
fn epoch_scales(scales: &[Scale], epoch: usize, coarse_epochs: usize) -> Vec<Scale> {
    let coarse: Vec<Scale> = scales
        .iter()
        .copied()
        .filter(|&s| s != Scale::S1_1)
        .collect();
    if epoch <= coarse_epochs && !coarse.is_empty() {
        coarse
    } else {
        scales.to_vec()
    }
}

/// One epoch's frames: all of `data`'s (repeated), plus a fresh random `per_epoch` of the mixed-in ones.
fn epoch_set(ds: &Arc<Dataset>, opts: &TrainOptions, epoch: usize) -> Arc<Dataset> {
    let (Some(m), Some(start)) = (&opts.mix, ds.mix_start) else {
        return ds.clone();
    };
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed ^ 0x006d_6978 ^ epoch as u64);
    let mut extra = ds.frames[start..].to_vec();
    extra.shuffle(&mut rng);
    extra.truncate(m.per_epoch);
    let mut e = (**ds).clone();
    e.frames.truncate(start);
    e.frames.extend(extra);
    Arc::new(e)
}

/// What exported graphs record about the run that produced them.
fn run_description(opts: &TrainOptions, records: &[EpochRecord]) -> serde_json::Value {
    serde_json::json!({
        "data": opts.data,
        "run": opts.out,
        "epochs": records.last().map(|r| r.epoch),
        "batch": opts.batch,
        "crop": opts.crop,
        "crop_candidates": opts.crop_candidates,
        "crop_focus": opts.crop_focus,
        "coarse_epochs": opts.coarse_epochs,
        "head_window": opts.head_window,
        "sensor_augment": opts.sensor,
        "class_weights": opts.class_weights,
        "lr": opts.lr,
        "seed": opts.seed,
        "train_sequences": opts.train_sequences,
        "val_sequences": opts.val_sequences,
        "init": opts.init,
        "repeat": opts.repeat,
        "mix": opts.mix,
        "val": records.last().map(|r| &r.val),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--device cuda` without a CUDA libtorch (or GPU) is one clear line, never a crash later on.
    #[test]
    fn cuda_device_is_refused_clearly_without_cuda() {
        match parse_device("cuda") {
            Ok(d) => assert!(tch::Cuda::is_available() && d == Device::Cuda(0)),
            Err(e) => {
                assert!(!tch::Cuda::is_available());
                let msg = format!("{e:#}");
                assert!(
                    msg.contains("no CUDA") && msg.contains("--device cpu"),
                    "{msg}"
                );
                assert_eq!(msg.lines().count(), 1, "{msg}");
            }
        }
        assert!(parse_device("gpu").is_err());
        assert_eq!(parse_device("cpu").unwrap(), Device::Cpu);
    }

    /// Where the input hit a voxel, empty is out of the softmax and an empty target ignored; elsewhere
    /// logits and targets are untouched.
    #[test]
    fn observed_loss_leaves_empty_out_only_where_the_scan_hit() {
        let x = Tensor::from_slice(&[1u8, 0, 0, 0, 0, 0, 0, 0]).view([1, 2, 2, 2]);
        let logits = Tensor::zeros([1, 3, 2, 2, 2], (tch::Kind::Float, Device::Cpu));
        // Targets: empty at the hit voxel (0) and at voxel 1; class 2 at voxel 7.
        let target = Tensor::from_slice(&[0i64, 0, 1, 1, 1, 1, 1, 2]).view([1, 2, 2, 2]);
        let (o, t) = observed_targets(
            std::slice::from_ref(&logits),
            std::slice::from_ref(&target),
            &x,
            &[Scale::S1_1],
        )
        .unwrap();
        let empty: Vec<f32> = Vec::try_from(o[0].get(0).get(0).flatten(0, -1)).unwrap();
        assert!(empty[0] < -1e3, "the hit voxel's empty logit {}", empty[0]);
        assert!(empty[1..].iter().all(|&v| v == 0.0), "{empty:?}");
        let rest: Vec<f32> = Vec::try_from(o[0].narrow(1, 1, 2).flatten(0, -1)).unwrap();
        assert!(rest.iter().all(|&v| v == 0.0));
        let t: Vec<i64> = Vec::try_from(t[0].flatten(0, -1)).unwrap();
        assert_eq!(
            t,
            vec![lmsc_runtime::grid::IGNORE_LABEL as i64, 0, 1, 1, 1, 1, 1, 2]
        );
        // At 1:2 the one coarse voxel holds the hit, so its empty target is ignored too.
        let coarse = Tensor::from_slice(&[0i64]).view([1, 1, 1, 1]);
        let small = Tensor::zeros([1, 3, 1, 1, 1], (tch::Kind::Float, Device::Cpu));
        let (_, t) = observed_targets(&[small], &[coarse], &x, &[Scale::S1_2]).unwrap();
        assert_eq!(i64::try_from(t[0].flatten(0, -1).get(0)).unwrap(), 255);
    }

    /// A resume keeps the saved schedule and data but takes a longer schedule, a new thread count and
    /// the progress setting from the command line; without `--threads` the saved count stays.
    #[test]
    fn resume_takes_epochs_and_threads_only() {
        let saved = TrainOptions {
            data: "data/a".into(),
            out: "runs/a".into(),
            epochs: 10,
            batch: 4,
            crop: Some(64),
            crop_candidates: 1,
            crop_focus: Default::default(),
            sensor: SensorAugment::default(),
            class_weights: ClassWeighting::Reference,
            lr: 1e-3,
            lr_decay: 0.98,
            seed: 0,
            variant: Variant::Multiscale,
            grid: GridDims::SEMANTIC_KITTI,
            release: "v1.1".into(),
            train_sequences: vec!["00".into()],
            val_sequences: vec!["08".into()],
            flips: true,
            workers: 1,
            max_train: None,
            max_val: Some(6),
            threads: Some(1),
            device: "cpu".into(),
            init: None,
            val_data: None,
            repeat: 1,
            mix: None,
            coarse_epochs: 0,
            observed_loss: false,
            head_window: None,
            val_every: 1,
            progress: false,
        };
        let mut given = saved.clone();
        (given.data, given.batch, given.lr, given.crop) = (PathBuf::new(), 2, 0.5, None);
        (given.epochs, given.threads, given.progress) = (40, Some(2), true);
        let r = resumed_options(saved.clone(), &given);
        assert_eq!((r.epochs, r.threads, r.progress), (40, Some(2), true));
        assert_eq!(
            (r.data, r.batch, r.lr, r.crop),
            (saved.data.clone(), 4, 1e-3, Some(64))
        );
        given.threads = None;
        given.epochs = 5;
        let r = resumed_options(saved, &given);
        assert_eq!((r.epochs, r.threads), (10, Some(1)));
    }
}
