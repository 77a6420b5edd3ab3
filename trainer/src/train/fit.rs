//! The training loop: epochs of Adam over the loader (`step.rs` is one step), validation at every
//! scale with the runtime's metrics, a JSON-lines log, `last`/`best` checkpoints and the training-curve
//! PNG in the run directory.
//!
//! Crash safety: every file is replaced atomically, the log before the checkpoint, and the checkpoint
//! file carries weights and optimizer state together. `--resume` takes the epoch from the checkpoint and
//! drops any log line written after it, so a killed run continues from its last completed epoch.

use super::checkpoint::{self, CheckpointMeta};
use super::curve;
use super::evaluate::{evaluate, to_u8, trained_scales, EvalResult};
use super::loss::{class_weight_tensor, weights_from_counts, ClassWeighting};
use super::optim::Adam;
use super::options::run_options;
use super::run_log::{read_log, write_log, EpochRecord, RunPaths};
use super::step::step;
use crate::data::augment::{rare_scores, CropFocus};
use crate::data::dataset::Dataset;
use crate::data::loader::{EpochLoader, LoaderOptions};
use crate::model::{ModelConfig, Net};
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::metrics::Confusion;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// The options' first home, which callers still name as `fit::TrainOptions`.
pub use super::options::{parse_device, MixData, TrainOptions};

#[derive(Debug)]
pub struct TrainSummary {
    pub run: PathBuf,
    pub best: PathBuf,
    pub last: PathBuf,
    pub records: Vec<EpochRecord>,
}

/// Trains a fresh run in `opts.out`, or continues the run there when `resume` is set.
pub fn train(opts: TrainOptions, resume: bool) -> Result<TrainSummary> {
    let opts = run_options(opts, resume)?;
    let paths = RunPaths::new(&opts.out);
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
    opts.validate()?;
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
        load_init(&mut net, init, cfg)?;
    }
    let mut adam = Adam::new(net.trainable_named(), opts.lr);
    // A run killed before its first checkpoint has only its options: the folder may be missing too.
    std::fs::create_dir_all(paths.last.parent().context("run dir")?)
        .with_context(|| format!("creating run directory {}", opts.out.display()))?;
    let (start_epoch, records) = start(&mut net, &mut adam, &opts, &paths, resume)?;
    let (weights, crop_scores) = class_terms(&opts, &train_ds, cfg.num_classes, device)?;
    let mut run = Run {
        opts: &opts,
        paths: &paths,
        cfg,
        net,
        adam,
        train_ds,
        val_ds,
        loader: opts.loader(crop_scores),
        weights,
        scales: trained_scales(opts.variant),
        records,
    };
    for epoch in start_epoch + 1..=opts.epochs {
        let rec = run.epoch(epoch)?;
        run.records.push(rec);
        run.save(epoch)?;
    }
    if run.records.is_empty() {
        bail!(
            "nothing to do: the run already completed {} epochs (raise --epochs to continue)",
            start_epoch
        );
    }
    Ok(TrainSummary {
        run: paths.dir.clone(),
        best: paths.best.clone(),
        last: paths.last.clone(),
        records: run.records,
    })
}

/// Loads `--init`'s weights into `net`, after checking they are this project's and this model's.
fn load_init(net: &mut Net, init: &Path, cfg: ModelConfig) -> Result<()> {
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
        .with_context(|| format!("loading the initial weights {}", init.display()))
}

/// Where the run starts: a fresh one at epoch 0 with its options written; a resumed one after its last
/// checkpoint's epoch, weights, optimizer state and the log up to that epoch restored (or at epoch 0
/// when it was killed before its first checkpoint). Returns that epoch and the log so far.
fn start(
    net: &mut Net,
    adam: &mut Adam,
    opts: &TrainOptions,
    paths: &RunPaths,
    resume: bool,
) -> Result<(usize, Vec<EpochRecord>)> {
    if !resume {
        write_atomic(&paths.options, &serde_json::to_vec_pretty(opts)?)?;
        return Ok((0, Vec::new()));
    }
    if !paths.last.exists() {
        // Killed during its first epoch: nothing to load, and any log line has no checkpoint behind it.
        eprintln!(
            "resuming {} after epoch 0 (no checkpoint yet)",
            opts.out.display()
        );
        return Ok((0, Vec::new()));
    }
    let named = checkpoint::read_tensors(&paths.last)?;
    net.vs
        .load(&paths.last)
        .with_context(|| format!("loading {}", paths.last.display()))?;
    adam.load_state(&named, &paths.last)?;
    let start_epoch = named
        .get("train.epoch")
        .context("checkpoint has no train.epoch")?
        .int64_value(&[0]) as usize;
    let mut records = read_log(&paths.log)?;
    records.retain(|r| r.epoch <= start_epoch);
    // A resumed run already at its schedule's end would otherwise "succeed" doing nothing.
    if start_epoch >= opts.epochs {
        bail!(
            "nothing to do: the run already completed {start_epoch} epochs (raise --epochs to continue)"
        );
    }
    eprintln!("resuming {} after epoch {start_epoch}", opts.out.display());
    Ok((start_epoch, records))
}

/// The loss weights per class and the crop scores. The class counts of the run's own frames (not the
/// mixed-in ones) are read once, for whichever of the two needs them.
fn class_terms(
    opts: &TrainOptions,
    train_ds: &Dataset,
    num_classes: usize,
    device: Device,
) -> Result<(Tensor, Option<[f32; 20]>)> {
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
        _ => class_weight_tensor(num_classes, device)?,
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
    Ok((weights, crop_scores))
}

/// A run in progress: what each epoch reads and updates.
struct Run<'a> {
    opts: &'a TrainOptions,
    paths: &'a RunPaths,
    cfg: ModelConfig,
    net: Net,
    adam: Adam,
    train_ds: Arc<Dataset>,
    val_ds: Dataset,
    loader: LoaderOptions,
    weights: Tensor,
    /// Every head the model trains, finest first.
    scales: Vec<Scale>,
    records: Vec<EpochRecord>,
}

/// One epoch's training pass.
struct Pass {
    loss_sum: f64,
    seen: usize,
    /// The finest trained head's predictions against its targets.
    confusion: Confusion,
    seconds: f64,
}

impl Run<'_> {
    /// Trains and (when due) validates epoch `epoch`; returns its log record.
    fn epoch(&mut self, epoch: usize) -> Result<EpochRecord> {
        let opts = self.opts;
        let lr = opts.lr * opts.lr_decay.powi(epoch as i32 - 1);
        self.adam.lr = lr;
        tch::manual_seed(opts.seed as i64 + epoch as i64);
        let epoch_scales = epoch_scales(&self.scales, epoch, opts.coarse_epochs);
        let pass = self.train_pass(epoch, lr, &epoch_scales)?;
        let t1 = Instant::now();
        let eval = self.validate(epoch)?;
        let report = pass.confusion.report();
        let rec = EpochRecord {
            epoch,
            lr,
            train_loss: pass.loss_sum / pass.seen.max(1) as f64,
            train_samples: pass.seen,
            train_seconds: pass.seconds,
            train_iou: report.iou_completion,
            train_miou: report.miou,
            train_scale: epoch_scales[0].name().to_string(),
            val: eval.metrics(),
            val_seconds: t1.elapsed().as_secs_f64(),
        };
        if opts.progress && eval.per_scale.is_empty() {
            eprintln!(
                "epoch {epoch}/{}: train loss {:.4} ({} samples, {:.0} s)",
                opts.epochs, rec.train_loss, pass.seen, pass.seconds
            );
        } else if opts.progress {
            eprintln!(
                "epoch {epoch}/{}: train loss {:.4} ({} samples, {:.0} s), validation ({:.0} s):\n{}",
                opts.epochs,
                rec.train_loss,
                pass.seen,
                pass.seconds,
                rec.val_seconds,
                eval.table()
            );
        }
        Ok(rec)
    }

    /// One pass over the epoch's frames at the heads `scales`, at learning rate `lr`.
    fn train_pass(&mut self, epoch: usize, lr: f64, scales: &[Scale]) -> Result<Pass> {
        let opts = self.opts;
        let loader = EpochLoader::new(epoch_set(&self.train_ds, opts, epoch), self.loader, epoch);
        let total = loader.len_samples();
        let pb = super::progress_bar(total as u64, &format!("epoch {epoch}"), opts.progress);
        let t0 = Instant::now();
        let (mut loss_sum, mut seen) = (0.0, 0usize);
        let mut confusion = Confusion::new();
        let mut window_rng = ChaCha8Rng::seed_from_u64(opts.seed ^ ((epoch as u64) << 32));
        for b in loader {
            let b = b?;
            let s = step(
                &self.net,
                &mut self.adam,
                &self.weights,
                &b,
                scales,
                opts,
                &mut window_rng,
            )?;
            confusion.add(&to_u8(&s.pred)?, &to_u8(&s.target)?, None)?;
            let l = s.loss.double_value(&[]);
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
        Ok(Pass {
            loss_sum,
            seen,
            confusion,
            seconds: t0.elapsed().as_secs_f64(),
        })
    }

    /// The validation scores after `epoch`, or none when it is not due. `max_val: Some(0)` trains
    /// without validation (the protocol scores its folds once, at the end); coarse epochs validate
    /// only at their last: a validation pass costs about one coarse epoch.
    fn validate(&self, epoch: usize) -> Result<EvalResult> {
        let opts = self.opts;
        let last = epoch == opts.epochs;
        let skip = opts.max_val == Some(0)
            || (epoch < opts.coarse_epochs && !last)
            || (!epoch.is_multiple_of(opts.val_every) && !last);
        if skip {
            return Ok(EvalResult {
                per_scale: vec![],
                confusions: vec![],
            });
        }
        evaluate(
            &self.net,
            &self.val_ds,
            opts.max_val,
            opts.batch.min(2),
            opts.progress,
        )
    }

    /// Writes the log, the checkpoints (`best` when `epoch` is the best so far) and the curve.
    fn save(&self, epoch: usize) -> Result<()> {
        let opts = self.opts;
        let (best_miou, best_epoch) = best_of(&self.records);
        let meta = CheckpointMeta {
            format: checkpoint::FORMAT,
            model: self.cfg,
            epoch,
            lr: opts.lr * opts.lr_decay.powi(epoch as i32),
            // No validation yet (or at all): 0, which JSON can hold (-inf it cannot).
            best_miou: if best_miou.is_finite() {
                best_miou
            } else {
                0.0
            },
            best_epoch,
            run: run_description(opts, &self.records),
            fusion: Default::default(),
        };
        write_log(&self.paths.log, &self.records)?;
        let mut extra = self.adam.state();
        extra.push(("train.epoch".into(), Tensor::from_slice(&[epoch as i64])));
        if best_epoch == epoch || (best_epoch == 0 && epoch == opts.epochs) {
            checkpoint::save(&self.net, &self.paths.best, &meta, &[])?;
        }
        checkpoint::save(&self.net, &self.paths.last, &meta, &extra)?;
        if let Err(e) = curve::write_curve(&self.paths.curve, &self.records) {
            eprintln!("warning: training curve not drawn: {e:#}");
        }
        Ok(())
    }
}

/// The best 1:1 validation mIoU so far and its epoch (-inf and 0 before any validation).
fn best_of(records: &[EpochRecord]) -> (f64, usize) {
    records
        .iter()
        .filter_map(|r| r.val_at(Scale::S1_1).map(|m| (m.miou, r.epoch)))
        .fold((f64::NEG_INFINITY, 0), |a, b| if b.0 > a.0 { b } else { a })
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
