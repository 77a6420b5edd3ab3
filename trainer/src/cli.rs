//! Command-line arguments of the `trainer` binary (parsed in main.rs, run by the library modules).

use crate::model::Variant;
use clap::{Args, Parser, Subcommand};
use lmsc_runtime::grid::GridDims;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "trainer",
    version,
    about = "Train, evaluate and export LMSCNet (libtorch)."
)]
#[command(
    after_help = "Without a command, runs the whole default pipeline: simulated data -> train -> export -> run."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Parameters and FLOPs per output scale.
    Info(InfoArgs),
    /// Train LMSCNet on a SemanticKITTI-layout dataset.
    Train(TrainArgs),
    /// Evaluate a checkpoint on a dataset at every scale.
    Eval(EvalArgs),
    /// Export a checkpoint: one ONNX graph per scale plus manifest.json (or a reference state dict).
    Export(crate::export::ExportArgs),
    /// Time the tch eager forward per scale (the baseline the runtime bench compares against).
    BenchForward(BenchForwardArgs),
    /// Time full-size training steps and peak memory.
    BenchTrain(BenchTrainArgs),
    /// Build SemanticKITTI SSC voxels (.bin/.label/.invalid/.occluded) from a labelled scan sequence.
    SscLabels(lmsc_datagen::cli::SscLabelsArgs),
    /// Generate a simulated LiDAR dataset (KITTI-odometry layout plus SSC voxels).
    Synth(lmsc_datagen::cli::SynthArgs),
    /// Input density, known-voxel fraction and class histogram of a dataset.
    SynthStats(lmsc_datagen::cli::SynthStatsArgs),
    /// The default job with its knobs: simulated data -> train -> export -> run.
    Pipeline(crate::pipeline::PipelineArgs),
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    #[arg(long)]
    pub json: bool,
    /// Input grid (x, y, z); z is the network's channel count.
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    #[arg(long)]
    pub single_scale: bool,
}

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Dataset root holding sequences/NN/voxels/.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Run directory (checkpoints, metrics.jsonl, curve.png).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this directory from its last completed epoch.
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    #[arg(long, default_value_t = 80)]
    pub epochs: usize,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Train on random x-y crops of this many voxels (multiple of 8); validation stays full size.
    #[arg(long)]
    pub crop: Option<usize>,
    /// Random crops drawn per sample; the one with the most labelled voxels is kept (1 = plain random).
    #[arg(long, default_value_t = 1)]
    pub crop_candidates: usize,
    /// Rotate each training sample by a yaw drawn from +-DEG about the sensor (0 = off).
    #[arg(long, value_name = "DEG", default_value_t = 0.0)]
    pub yaw: f32,
    /// Chance per training sample of dropping every other beam, as a 32-beam sensor sees (0 = off).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub beam_drop: f32,
    /// Per-class loss weights: the reference's nearly flat ones, or ENet's from the training frames.
    #[arg(long, value_enum, default_value_t = crate::train::loss::ClassWeighting::Reference)]
    pub class_weights: crate::train::loss::ClassWeighting,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0.98)]
    pub lr_decay: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Train LMSCNet-SS (the 1:1 head only).
    #[arg(long)]
    pub single_scale: bool,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// SemanticKITTI release of the voxel files (v1.0 files sit one voxel higher).
    #[arg(long, default_value = "v1.1")]
    pub release: String,
    /// Comma-separated training sequences.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "00,01,02,03,04,05,06,07,09,10"
    )]
    pub train_sequences: Vec<String>,
    #[arg(long, value_delimiter = ',', default_value = "08")]
    pub val_sequences: Vec<String>,
    #[arg(long)]
    pub no_flips: bool,
    /// Data loader threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// At most this many training samples per epoch.
    #[arg(long)]
    pub max_train: Option<usize>,
    /// At most this many validation frames.
    #[arg(long)]
    pub max_val: Option<usize>,
    /// libtorch intra-op threads (a --resume may change them; the other options stay the run's).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Fine-tune: start from this checkpoint's weights (fresh optimizer) instead of a random init.
    #[arg(long, value_name = "CHECKPOINT")]
    pub init: Option<PathBuf>,
    /// Validation dataset root, when it is not --data.
    #[arg(long, value_name = "ROOT")]
    pub val_data: Option<PathBuf>,
    /// Each training frame of --data appears this many times per epoch (own crop and flip each time).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// A second training dataset mixed into every epoch (e.g. simulated frames beside real ones).
    #[arg(long, value_name = "ROOT")]
    pub mix_data: Option<PathBuf>,
    /// Sequences of --mix-data.
    #[arg(long, value_delimiter = ',', default_value = "00")]
    pub mix_sequences: Vec<String>,
    /// Frames of --mix-data per epoch (a new random subset each epoch).
    #[arg(long, default_value_t = 40)]
    pub mix_per_epoch: usize,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_delimiter = ',', default_value = "08")]
    pub sequences: Vec<String>,
    #[arg(long, default_value = "v1.1")]
    pub release: String,
    #[arg(long)]
    pub max_frames: Option<usize>,
    #[arg(long, default_value = "auto")]
    pub device: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct BenchForwardArgs {
    /// Checkpoint to time (default: a freshly initialized LMSCNet).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Scales to time (default: all the model has).
    #[arg(long, value_delimiter = ',')]
    pub scale: Vec<String>,
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// One JSON line per scale.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct BenchTrainArgs {
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    pub batch: Vec<usize>,
    #[arg(long, default_value_t = 2)]
    pub iters: usize,
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    #[arg(long)]
    pub threads: Option<usize>,
}

impl TrainArgs {
    pub fn variant(&self) -> Variant {
        if self.single_scale {
            Variant::SingleScale
        } else {
            Variant::Multiscale
        }
    }
}
