//! What a training run is told: [`TrainOptions`] (saved as the run's `options.json`, read back by
//! `--resume`), with `trainer train`'s defaults in one place ([`TrainOptions::new`]), the checks that
//! refuse a run that cannot train, and the device and loader settings derived from it.

use super::run_log::RunPaths;
use crate::data::augment::CropFocus;
use crate::data::dataset::{TRAIN_SEQUENCES, VAL_SEQUENCES};
use crate::data::loader::LoaderOptions;
use crate::data::sensor::SensorAugment;
use crate::model::Variant;
use crate::train::loss::{ClassWeighting, LovaszClasses};
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::grid::GridDims;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use tch::Device;

/// A training run's settings, written to the run's `options.json` (all but `progress`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Dataset root (`sequences/NN/voxels/`).
    pub data: PathBuf,
    /// Run directory.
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
    /// Weight of a Lovász-softmax term beside each scale's cross-entropy (0 = the reference loss):
    /// an IoU surrogate, every class alike ([`super::loss::lovasz_softmax`]).
    #[serde(default)]
    pub lovasz: f64,
    /// The classes the Lovász term averages over.
    #[serde(default)]
    pub lovasz_classes: LovaszClasses,
    /// In epochs that train it, the 1:1 head runs on a random window of this side of each batch's
    /// crop ([`crate::model::HeadWindow`]), at about (side / crop)^2 of its cost; the rest of the network, and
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

/// The serde default of the counts whose neutral value is 1.
fn one() -> usize {
    1
}

/// Training frames of a second dataset, mixed into every epoch.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MixData {
    pub data: PathBuf,
    pub sequences: Vec<String>,
    /// At most this many of its frames per epoch (a different random subset each epoch).
    pub per_epoch: usize,
}

impl TrainOptions {
    /// A run of `data` into `out` with `trainer train`'s defaults: 80 epochs of batch 4 over
    /// SemanticKITTI's split on its grid, full-size samples with flips, Adam at 1e-3 x 0.98 per epoch,
    /// seed 0, device auto, no progress output. Callers write only what differs
    /// (`..TrainOptions::new(data, out)`); a test keeps these equal to the command line's defaults.
    pub fn new(data: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        TrainOptions {
            data: data.into(),
            out: out.into(),
            epochs: 80,
            batch: 4,
            crop: None,
            crop_candidates: 1,
            crop_focus: CropFocus::Labelled,
            sensor: SensorAugment::default(),
            class_weights: ClassWeighting::Reference,
            lr: 1e-3,
            lr_decay: 0.98,
            seed: 0,
            variant: Variant::Multiscale,
            grid: GridDims::SEMANTIC_KITTI,
            release: "v1.1".into(),
            train_sequences: TRAIN_SEQUENCES.map(String::from).to_vec(),
            val_sequences: VAL_SEQUENCES.map(String::from).to_vec(),
            flips: true,
            workers: 2,
            max_train: None,
            max_val: None,
            threads: None,
            device: "auto".into(),
            init: None,
            val_data: None,
            repeat: 1,
            mix: None,
            coarse_epochs: 0,
            observed_loss: false,
            lovasz: 0.0,
            lovasz_classes: LovaszClasses::All,
            head_window: None,
            val_every: 1,
            progress: false,
        }
    }

    /// Refuses settings that cannot train, and warns of a schedule in which the 1:1 head never
    /// trains. The caller opens the data first, so a wrong root is what a user hears of first.
    pub fn validate(&self) -> Result<()> {
        if let Some(c) = self.crop {
            ensure!(
                c % 8 == 0 && c > 0,
                "--crop {c}: must be a positive multiple of 8"
            );
        }
        self.sensor.validate()?;
        ensure!(
            self.sensor.layer_drop_from <= self.epochs,
            "--layer-drop-from {} is after the last epoch ({}): the dropout would never apply",
            self.sensor.layer_drop_from,
            self.epochs
        );
        ensure!(
            self.lovasz >= 0.0 && self.lovasz.is_finite(),
            "--lovasz {}: must be a weight >= 0 (0: cross-entropy only)",
            self.lovasz
        );
        ensure!(
            self.lovasz > 0.0 || self.lovasz_classes == LovaszClasses::All,
            "--lovasz-classes needs a Lovász term: give it a weight with --lovasz W"
        );
        ensure!(
            self.val_every >= 1,
            "--val-every {}: must be at least 1",
            self.val_every
        );
        if let Some(w) = self.head_window {
            let crop = self.crop.unwrap_or(self.grid.x.min(self.grid.y));
            ensure!(
                w > 0 && w <= crop,
                "--head-window {w}: must be between 1 and the training crop's side ({crop})"
            );
            ensure!(
                !self.observed_loss,
                "--head-window and --observed-loss cannot be combined (the observed loss reads the whole crop's hits)"
            );
        }
        if self.coarse_epochs > 0 && self.coarse_epochs >= self.epochs {
            // Legitimate as the first stage of a run resumed later with more epochs; a slip otherwise.
            eprintln!(
                "warning: --coarse-epochs {} >= --epochs {}: the 1:1 head does not train in this run",
                self.coarse_epochs, self.epochs
            );
        }
        Ok(())
    }

    /// The training loader: shuffled, augmented as the options say, crops scored by `crop_scores`.
    pub fn loader(&self, crop_scores: Option<[f32; 20]>) -> LoaderOptions {
        LoaderOptions {
            batch: self.batch,
            shuffle: true,
            flips: self.flips,
            crop: self.crop,
            crop_candidates: self.crop_candidates,
            crop_scores,
            sensor: self.sensor,
            seed: self.seed,
            workers: self.workers,
            limit: self.max_train,
        }
    }
}

/// The libtorch device `--device` names; `cuda` without a CUDA libtorch or GPU is refused in one line.
pub fn parse_device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        "cuda" => bail!("--device cuda: libtorch sees no CUDA GPU here; use --device cpu"),
        "auto" => Ok(Device::cuda_if_available()),
        other => bail!("--device {other:?}: expected cpu, cuda or auto"),
    }
}

/// The options a run trains with: `given` for a fresh run (refused when `given.out` already holds
/// one), or for `resume` the run's saved `options.json` with what a resume may change: a longer
/// schedule, the thread count and the progress output.
pub fn run_options(given: TrainOptions, resume: bool) -> Result<TrainOptions> {
    let paths = RunPaths::new(&given.out);
    if resume {
        let saved = std::fs::read(&paths.options).with_context(|| {
            format!(
                "--resume {}: no options.json (not a run directory?)",
                given.out.display()
            )
        })?;
        let prev: TrainOptions = serde_json::from_slice(&saved)
            .with_context(|| format!("parsing {}", paths.options.display()))?;
        Ok(resumed_options(prev, &given))
    } else if paths.last.exists() {
        bail!(
            "{} already holds a run; pass --resume {0} to continue it or choose another --out",
            given.out.display()
        );
    } else {
        Ok(given)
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// `TrainOptions::new` is `trainer train --data D --out O`: the defaults live in two places (the
    /// flags' and the constructor's), and this keeps them equal.
    #[test]
    fn new_has_the_command_lines_defaults() {
        let cli = crate::cli::Cli::parse_from(["trainer", "train", "--data", "d", "--out", "o"]);
        let Some(crate::cli::Command::Train(a)) = cli.command else {
            panic!("not parsed as train: {:?}", cli.command)
        };
        let (from_cli, resume) = crate::commands::train_options(&a).unwrap();
        assert!(!resume);
        let new = TrainOptions {
            progress: true,
            ..TrainOptions::new("d", "o")
        };
        assert_eq!(format!("{from_cli:?}"), format!("{new:?}"));
    }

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

    /// A resume keeps the saved schedule and data but takes a longer schedule, a new thread count and
    /// the progress setting from the command line; without `--threads` the saved count stays.
    #[test]
    fn resume_takes_epochs_and_threads_only() {
        let saved = TrainOptions {
            epochs: 10,
            crop: Some(64),
            workers: 1,
            max_val: Some(6),
            threads: Some(1),
            device: "cpu".into(),
            ..TrainOptions::new("data/a", "runs/a")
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
