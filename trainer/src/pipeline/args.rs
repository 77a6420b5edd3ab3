//! The default job's knobs (`trainer pipeline --help`), the fine-tuning recipes, and the checks that
//! refuse a contradictory set before any stage runs.

use crate::train::loss::LovaszClasses;
use anyhow::{ensure, Result};
use clap::Args;
use lmsc_runtime::grid::GridDims;
use std::path::PathBuf;

#[derive(Args, Debug, Clone)]
pub struct PipelineArgs {
    /// Simulated dataset root (generated when absent).
    #[arg(long, default_value = "data/synth")]
    pub data: PathBuf,
    /// Run directory: the simulated pre-training, `real/` (folds and the final fine-tuning) and
    /// `models/` (the exported graphs).
    #[arg(
        long = "out",
        alias = "run",
        value_name = "RUN",
        default_value = "runs/default"
    )]
    pub run: PathBuf,
    /// Where `--install` puts the graphs.
    #[arg(long, default_value = "models")]
    pub models: PathBuf,
    /// Replace `--models` with this run's graphs and card at the end.
    #[arg(long)]
    pub install: bool,
    /// How many simulated sequences: all but the last train, the last validates.
    #[arg(long = "num-sequences", alias = "sequences", default_value_t = 4)]
    pub sequences: usize,
    /// LiDAR scans per simulated sequence (every 5th gets SSC labels, as in SemanticKITTI).
    #[arg(long, default_value_t = 100)]
    pub scans: usize,
    /// Simulated pre-training epochs (~65 s each on 2 cores: 60 crops plus a 4-frame validation).
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    /// Samples per optimizer step.
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// Training crop side (voxels); validation is full size.
    #[arg(long, default_value_t = 64)]
    pub crop: usize,
    /// Validation frames per epoch.
    #[arg(long, default_value_t = 4)]
    pub val_frames: usize,
    /// Seed of the simulation and of every training stage.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Skip the simulated pre-training and start the real stages from these weights. Default, when real
    /// scans are used: the committed `models/pretrained/sim.safetensors` (this job's own 20-epoch
    /// simulated run), so the job stays well under an hour; `--pretrain-sim` runs it again instead.
    #[arg(long, value_name = "CHECKPOINT")]
    pub pretrained: Option<PathBuf>,
    /// Run the simulated pre-training even when real scans are used.
    #[arg(long, conflicts_with = "pretrained")]
    pub pretrain_sim: bool,
    /// Real labelled scans: a SemanticKITTI root with sequences/NN/{velodyne,labels,poses.txt,calib.txt}
    /// (only 00-07, 09, 10 are read). Default: the project's shared mini set, when it is there.
    #[arg(long, value_name = "ROOT")]
    pub real: Option<PathBuf>,
    /// Simulation only, even when real scans are there.
    #[arg(long)]
    pub no_real: bool,
    /// Folds of the real-data protocol (by sequence); 0 skips the protocol.
    #[arg(long, default_value_t = 5)]
    pub folds: usize,
    /// How long the real fine-tuning trains: `quick` keeps the job near 30 min on 2 cores, `full`
    /// is the shipped model's (~2.5x the job time). `--real-epochs`, `--real-coarse-epochs` and
    /// `--real-lr-decay` override its parts.
    #[arg(long, value_enum, default_value_t = Recipe::Quick)]
    pub recipe: Recipe,
    /// Fine-tuning epochs on the real frames (each fold and the final model), `--real-coarse-epochs`
    /// of them first (~7 s each on 2 cores), then full ones (~12 s each with the 32 head window,
    /// ~34 s without) (README, "Real data"). Default: the recipe's.
    #[arg(long)]
    pub real_epochs: Option<usize>,
    /// Of those, the first N train the 1:2-1:8 heads only: no 1:1 branch, a fifth of a full epoch's
    /// cost. On fold 1, 40 of them before 12 full epochs scored 1:1 54.7 / 6.1 against 50.5 / 5.6 for
    /// 16 full epochs. Default: the recipe's.
    #[arg(long, value_name = "N")]
    pub real_coarse_epochs: Option<usize>,
    /// Fine-tuning learning-rate factor per epoch. Default: the recipe's.
    #[arg(long)]
    pub real_lr_decay: Option<f64>,
    /// Fine-tuning runs (the folds and the shipped model) trained at once on a CPU, each a child
    /// process with its share of the cores; 0: one per core (two single-threaded runs train 1.5-1.7x
    /// the samples per second of one two-threaded run on the 2-core Zen 3). With a CUDA device they
    /// train one after another on it.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub jobs: usize,
    /// Fine-tuning crop side.
    #[arg(long, default_value_t = 64)]
    pub real_crop: usize,
    /// Fine-tuning crops drawn per sample, the most labelled one kept.
    #[arg(long, default_value_t = 4)]
    pub real_crop_candidates: usize,
    /// Which fine-tuning crop wins: the most labelled, or weighted towards rare classes (`runs/r17`:
    /// nested 1:1 62.4 / 8.5 against 61.1 / 7.8 for the labelled count; README, "Real data").
    #[arg(long, value_enum, default_value_t = crate::data::augment::CropFocus::Rare)]
    pub real_crop_focus: crate::data::augment::CropFocus,
    /// Fine-tuning yaw about the sensor, +-DEG per sample (0 = off).
    #[arg(long, value_name = "DEG", default_value_t = 0.0)]
    pub real_yaw: f32,
    /// Fine-tuning chance per sample of dropping every other beam (0 = off).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub real_beam_drop: f32,
    /// Fine-tuning chance per real sample of its input at 32, 16 or 8 layers instead (every 2nd, 4th
    /// or 8th ring of the scan, as the LMSCNet paper's ablation; 0 = off) (docs/training.md, "Fewer beams").
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub real_layer_drop: f32,
    /// The first fine-tuning epoch that --real-layer-drop applies in (0: every epoch); the epochs
    /// before it are those of the same job without dropout.
    #[arg(long, value_name = "EPOCH", default_value_t = 0)]
    pub real_layer_drop_from: usize,
    /// Fine-tuning pitch about the sensor's lateral axis, +-DEG per sample (0 = off). Real roads climb
    /// and fall (sequence 09 climbs ~4 degrees, 10 falls below the grid). +-1.5 (`runs/r14`, shipped)
    /// mends fold 09+10 (1:1 IoU 31.1 -> 49.7) and keeps the mIoU; +-3 (`runs/r13`) lifts IoU further
    /// but costs 1.4 points of nested 1:1 mIoU (README, "Pitch").
    #[arg(long, value_name = "DEG", default_value_t = 1.5)]
    pub real_pitch: f32,
    /// Each real training frame this many times per fine-tuning epoch (own crop and flip each time).
    #[arg(long, default_value_t = 1)]
    pub real_repeat: usize,
    /// Fine-tune for the observed-voxel rule: no loss on whether a voxel the scan hit is empty
    /// (`trainer train --observed-loss`).
    #[arg(long)]
    pub real_observed_loss: bool,
    /// Fine-tuning weight of a Lovász-softmax term beside each scale's cross-entropy (0 = off;
    /// `trainer train --lovasz`).
    #[arg(long, value_name = "W", default_value_t = 0.0)]
    pub real_lovasz: f64,
    /// The classes the fine-tuning's Lovász term averages over (`trainer train --lovasz-classes`).
    #[arg(long, value_enum, default_value_t = LovaszClasses::All)]
    pub real_lovasz_classes: LovaszClasses,
    /// Fine-tuning's full epochs run the 1:1 head on a random N x N window of each crop
    /// (`trainer train --head-window`; 0: on the whole crop). A 32 window of the 64 crop costs a
    /// third of the time, so the schedule's 34 full epochs take what 12 took without it.
    #[arg(long, value_name = "N", default_value_t = 32)]
    pub real_head_window: usize,
    /// Simulated frames mixed into every fine-tuning epoch (keeps the simulated skills).
    #[arg(long, default_value_t = 20)]
    pub mix_sim: usize,
    /// Fine-tuning learning rate (x `--real-lr-decay` per epoch).
    #[arg(long, default_value_t = 1e-3)]
    pub real_lr: f64,
    /// Fine-tuning loss weights per class.
    #[arg(long, value_enum, default_value_t = crate::train::loss::ClassWeighting::Reference)]
    pub real_class_weights: crate::train::loss::ClassWeighting,
    /// Leave the 1:1 output unfused: no 1:2 / 1:4 log-probabilities added to it (default: the
    /// weights chosen on the folds, `trainer/src/train/fusion_choice.rs`).
    #[arg(long)]
    pub no_fusion: bool,
    /// Choose the fusion by the best 1:1 mIoU among the candidates within this many IoU points of
    /// the best candidate's IoU (default: the best mIoU of all; docs/experiments.md, "A fusion choice
    /// that keeps the IoU").
    #[arg(long, value_name = "POINTS")]
    pub fusion_iou_tolerance: Option<f64>,
    /// Grid (tests use a small one; the default is SemanticKITTI's).
    #[arg(long, default_value = "256x256x32", hide = true)]
    pub grid: GridDims,
}

/// The real fine-tuning's length. Both keep the full recipe's shape (coarse epochs, then full ones with
/// the 1:1 head on a window) and end at about the same learning rate.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recipe {
    /// 34 epochs, the first 20 coarse, lr x 0.925 per epoch: the default job, near 30 min on 2 cores.
    Quick,
    /// 74 epochs, the first 40 coarse, lr x 0.965 per epoch: the shipped model's.
    Full,
}

impl Recipe {
    /// (epochs, coarse epochs, lr decay per epoch).
    pub fn schedule(self) -> (usize, usize, f64) {
        match self {
            Recipe::Quick => (34, 20, 0.925),
            Recipe::Full => (74, 40, 0.965),
        }
    }
}

impl PipelineArgs {
    /// The fine-tuning's (epochs, coarse epochs, lr decay): the recipe's, with any part overridden.
    pub fn real_schedule(&self) -> (usize, usize, f64) {
        let (e, c, d) = self.recipe.schedule();
        (
            self.real_epochs.unwrap_or(e),
            self.real_coarse_epochs.unwrap_or(c),
            self.real_lr_decay.unwrap_or(d),
        )
    }

    /// What the fusion stage's choice maximizes.
    pub fn fusion_objective(&self) -> crate::train::fusion_choice::Objective {
        crate::train::fusion_choice::Objective {
            iou_tolerance: self.fusion_iou_tolerance.map(|t| t / 100.0),
        }
    }

    /// Refuses knobs that contradict each other, before anything is generated or trained.
    pub fn validate(&self) -> Result<()> {
        if let Some(t) = self.fusion_iou_tolerance {
            ensure!(
                t >= 0.0 && t.is_finite(),
                "--fusion-iou-tolerance {t}: must be IoU points >= 0"
            );
        }
        ensure!(
            self.sequences >= 2,
            "--num-sequences {}: need at least one training and one validation sequence",
            self.sequences
        );
        ensure!(
            self.real_lovasz > 0.0 || self.real_lovasz_classes == LovaszClasses::All,
            "--real-lovasz-classes needs a Lovász term: give it a weight with --real-lovasz W"
        );
        ensure!(
            self.real_layer_drop_from <= 1 || self.real_layer_drop > 0.0,
            "--real-layer-drop-from {} needs layer dropout to start: give it a chance with --real-layer-drop P",
            self.real_layer_drop_from
        );
        ensure!(
            self.real_layer_drop_from <= self.real_schedule().0,
            "--real-layer-drop-from {} is after the fine-tuning's last epoch ({}): the dropout would never apply",
            self.real_layer_drop_from,
            self.real_schedule().0
        );
        ensure!(
            self.real_head_window <= self.real_crop,
            "--real-head-window {}: must be at most --real-crop {} (0: no window)",
            self.real_head_window,
            self.real_crop
        );
        let (real_epochs, real_coarse_epochs, _) = self.real_schedule();
        ensure!(
            real_coarse_epochs == 0 || real_coarse_epochs < real_epochs,
            "--real-coarse-epochs {real_coarse_epochs} must be below --real-epochs {real_epochs}: the 1:1 \
             head trains only in the epochs after them (--real-coarse-epochs 0 trains full epochs only)"
        );
        Ok(())
    }

    /// The simulated sequences' names: all but the last train, the last validates.
    pub fn sim_split(&self) -> (Vec<String>, Vec<String>) {
        let mut train: Vec<String> = (0..self.sequences)
            .map(lmsc_runtime::kitti::sequence_folder)
            .collect();
        let val = train.split_off(train.len().saturating_sub(1));
        (train, val)
    }
}

impl Default for PipelineArgs {
    fn default() -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct P {
            #[command(flatten)]
            a: PipelineArgs,
        }
        P::parse_from(["pipeline"]).a
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        a: PipelineArgs,
    }

    fn args(flags: &[&str]) -> PipelineArgs {
        Cli::try_parse_from(std::iter::once("pipeline").chain(flags.iter().copied()))
            .unwrap()
            .a
    }

    #[test]
    fn the_fusion_tolerance_is_iou_points_and_never_negative() {
        assert_eq!(args(&[]).fusion_objective().iou_tolerance, None);
        let a = args(&["--fusion-iou-tolerance", "0.5"]);
        assert!(a.validate().is_ok());
        assert_eq!(a.fusion_objective().iou_tolerance, Some(0.005));
        for bad in ["-0.5", "NaN", "inf"] {
            let flag = format!("--fusion-iou-tolerance={bad}");
            let err = args(&[flag.as_str()]).validate().unwrap_err();
            assert!(err.to_string().contains("IoU points >= 0"), "{bad}: {err}");
        }
    }

    #[test]
    fn late_layer_dropout_needs_a_chance_and_an_epoch_the_schedule_reaches() {
        let ok = args(&[
            "--recipe",
            "full",
            "--real-layer-drop",
            "0.2",
            "--real-layer-drop-from",
            "61",
        ]);
        assert!(ok.validate().is_ok());
        let err = args(&["--real-layer-drop-from", "61"])
            .validate()
            .unwrap_err();
        assert!(err.to_string().contains("--real-layer-drop P"), "{err}");
        let err = args(&[
            "--recipe",
            "full",
            "--real-layer-drop",
            "0.2",
            "--real-layer-drop-from",
            "75",
        ])
        .validate()
        .unwrap_err();
        assert!(err.to_string().contains("last epoch (74)"), "{err}");
    }

    #[test]
    fn a_lovasz_class_set_without_a_lovasz_weight_is_refused() {
        assert!(args(&[]).validate().is_ok());
        let err = args(&["--real-lovasz-classes", "semantic"])
            .validate()
            .unwrap_err();
        assert!(err.to_string().contains("--real-lovasz W"), "{err}");
        let a = args(&["--real-lovasz", "0.5", "--real-lovasz-classes", "semantic"]);
        assert!(a.validate().is_ok());
        assert_eq!(a.real_lovasz_classes, LovaszClasses::Semantic);
    }
}
