//! Command-line arguments of the `trainer` binary (parsed in main.rs, run by the library modules).

use crate::model::Variant;
use crate::train::loss::LovaszClasses;
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Args, Parser, Subcommand};
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::grid::{GridDims, Scale};
use std::path::PathBuf;

/// `--device` keeps a string (the run's options.json stores it); this lists the choices in `--help`.
fn device_parser() -> PossibleValuesParser {
    PossibleValuesParser::new(["auto", "cpu", "cuda"])
}

/// `--release` as a string for the same reason, parsed (and listed) as a [`Release`].
fn release_parser() -> impl TypedValueParser<Value = String> {
    lmsc_cli::choice::choice::<Release>().map(|r| r.to_string())
}

/// `--threads 0` means "automatic" in every command (`ssc-labels` and `synth`: all cores; libtorch and
/// ONNX Runtime: their own default, one thread per physical core), the same as leaving it out.
pub fn threads(t: Option<usize>) -> Option<usize> {
    t.filter(|&t| t > 0)
}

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
    /// A finished job's real-data protocol with the scans cut to 32, 16 and 8 layers (the LMSCNet
    /// paper's ablation): nested IoU / mIoU per scale and layer count.
    Beams(crate::pipeline::beams::BeamsArgs),
    /// A finished job's folds, each exported with its nested choices, labelled by the runtime with the
    /// gated and the ungated 1:1 head: the gate's cost on the real-data protocol.
    GateCheck(crate::pipeline::gate_check::GateCheckArgs),
    /// A finished job's folds, each exported with its nested choices, labelled by the runtime in one
    /// pass and flip-averaged (`lmsc-runtime --tta`): the average's gain on the real-data protocol.
    TtaCheck(crate::pipeline::tta_check::TtaCheckArgs),
    /// Print a shell completion script (e.g. `trainer completions zsh > _trainer`).
    #[command(hide = true)]
    Completions(lmsc_cli::args::CompletionsArgs),
    /// Print the man page (roff), e.g. `trainer man > trainer.1`.
    #[command(hide = true)]
    Man,
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    /// One JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Input grid (x, y, z); z is the network's channel count.
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// Count LMSCNet-SS (the 1:1 head only) instead of the multiscale network.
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
    /// Epochs to train (with --resume: the new total).
    #[arg(long, default_value_t = 80)]
    pub epochs: usize,
    /// Samples per optimizer step.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Train on random x-y crops of this many voxels (multiple of 8); validation stays full size.
    #[arg(long)]
    pub crop: Option<usize>,
    /// Random crops drawn per sample; the one with the most labelled voxels is kept (1 = plain random).
    #[arg(long, default_value_t = 1)]
    pub crop_candidates: usize,
    /// Which candidate crop wins: the most labelled voxels, or labelled voxels weighted towards rare
    /// classes (cars, poles, trunks), which leaves the loss as it is.
    #[arg(long, value_enum, default_value_t = crate::data::augment::CropFocus::Labelled)]
    pub crop_focus: crate::data::augment::CropFocus,
    /// Rotate each training sample by a yaw drawn from +-DEG about the sensor (0 = off).
    #[arg(long, value_name = "DEG", default_value_t = 0.0)]
    pub yaw: f32,
    /// Chance per training sample of dropping every other beam, as a 32-beam sensor sees (0 = off).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub beam_drop: f32,
    /// Chance per training sample of reading its input at 32, 16 or 8 LiDAR layers instead, where the
    /// frames have those inputs (`pipeline` prepares them for the real frames) (0 = off).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub layer_drop: f32,
    /// The first epoch that --layer-drop applies in (0: every epoch): the run is the same as without
    /// it until then.
    #[arg(long, value_name = "EPOCH", default_value_t = 0)]
    pub layer_drop_from: usize,
    /// Pitch each training sample by an angle drawn from +-DEG about the sensor's lateral axis, as
    /// when the road climbs or falls (0 = off).
    #[arg(long, value_name = "DEG", default_value_t = 0.0)]
    pub pitch: f32,
    /// Per-class loss weights: the reference's nearly flat ones, or ENet's from the training frames.
    #[arg(long, value_enum, default_value_t = crate::train::loss::ClassWeighting::Reference)]
    pub class_weights: crate::train::loss::ClassWeighting,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Learning-rate factor per epoch.
    #[arg(long, default_value_t = 0.98)]
    pub lr_decay: f64,
    /// The first N epochs train the 1:2-1:8 heads only, skipping the costly 1:1 branch (0 = none).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub coarse_epochs: usize,
    /// Train for the observed-voxel rule the runtime labels with: where the input scan hit a voxel,
    /// the loss leaves empty out (the heads learn its class, never whether it is empty).
    #[arg(long)]
    pub observed_loss: bool,
    /// Weight of a Lovász-softmax term beside each scale's cross-entropy: an IoU surrogate that
    /// weighs every class alike (0 = the reference loss).
    #[arg(long, value_name = "W", default_value_t = 0.0)]
    pub lovasz: f64,
    /// The classes the Lovász term averages over (semantic: without empty, as mIoU).
    #[arg(long, value_enum, default_value_t = LovaszClasses::All)]
    pub lovasz_classes: LovaszClasses,
    /// In full epochs the 1:1 head runs on a random N x N window of each crop only (the rest of the
    /// network sees the whole crop): about (N / crop)^2 of its cost.
    #[arg(long, value_name = "N")]
    pub head_window: Option<usize>,
    /// Validate after every Nth epoch and after the last.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..).map(|n| n as usize))]
    pub val_every: usize,
    /// Seed of the initialization, crops, flips and loader order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Train LMSCNet-SS (the 1:1 head only).
    #[arg(long)]
    pub single_scale: bool,
    /// libtorch device (auto: CUDA when libtorch sees a GPU).
    #[arg(long, default_value = "auto", value_parser = device_parser())]
    pub device: String,
    /// Input grid (x, y, z); z is the network's channel count.
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// SemanticKITTI release of the voxel files (v1.0 files sit one voxel higher).
    #[arg(long, default_value = "v1.1", value_parser = release_parser())]
    pub release: String,
    /// Comma-separated training sequences.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "00,01,02,03,04,05,06,07,09,10"
    )]
    pub train_sequences: Vec<String>,
    /// Comma-separated validation sequences.
    #[arg(long, value_delimiter = ',', default_value = "08")]
    pub val_sequences: Vec<String>,
    /// No random x/y flips of the training samples.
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
    /// libtorch intra-op threads, 0 = automatic (a --resume may change them; the other options stay
    /// the run's) [default: automatic, one per physical core].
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
    /// Trainer checkpoint (`.safetensors` with its `.json` beside it).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset root holding sequences/NN/voxels/.
    #[arg(long, value_name = "ROOT")]
    pub data: PathBuf,
    /// Comma-separated sequences to score.
    #[arg(long, value_delimiter = ',', default_value = "08")]
    pub sequences: Vec<String>,
    /// SemanticKITTI release of the voxel files (v1.0 files sit one voxel higher).
    #[arg(long, default_value = "v1.1", value_parser = release_parser())]
    pub release: String,
    /// At most this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// libtorch device (auto: CUDA when libtorch sees a GPU).
    #[arg(long, default_value = "auto", value_parser = device_parser())]
    pub device: String,
    /// One JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Score the network's own arg-max, without the observed-voxel rule (by default every voxel the
    /// input scan hit takes its best non-empty class, as the runtime does): README, "Observed voxels".
    #[arg(long)]
    pub no_observed: bool,
}

#[derive(Args, Debug)]
pub struct BenchForwardArgs {
    /// Checkpoint to time (default: a freshly initialized LMSCNet).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Scales to time, comma-separated [default: all the model has].
    #[arg(long, alias = "scale", value_delimiter = ',', value_parser = lmsc_cli::choice::choice::<Scale>())]
    pub scales: Vec<Scale>,
    /// Timed forwards per scale (after one warm-up).
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    /// libtorch intra-op threads, 0 = automatic [default: automatic, one per physical core].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Input grid (x, y, z).
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// One JSON line per scale.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct BenchTrainArgs {
    /// Batch sizes to time, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    pub batch: Vec<usize>,
    /// Timed steps per batch size (after one warm-up).
    #[arg(long, default_value_t = 2)]
    pub iters: usize,
    /// Input grid (x, y, z).
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// libtorch intra-op threads, 0 = automatic [default: automatic, one per physical core].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also time the step with a Lovász-softmax term of this weight at every scale (every class,
    /// as `train --lovasz W`), alternating with the plain step round by round (issue 40's cost).
    #[arg(long, default_value_t = 0.0)]
    pub lovasz: f64,
    /// Rounds of the alternation with `--lovasz`.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every flag of every `trainer` subcommand says what it does, and every `--help` renders.
    #[test]
    fn every_flag_has_help() {
        Cli::command().debug_assert();
        let mut cmd = Cli::command();
        cmd.build();
        assert_eq!(
            lmsc_cli::args::undocumented_args(&cmd),
            Vec::<String>::new()
        );
        for sub in cmd.get_subcommands_mut() {
            assert!(!sub.render_long_help().to_string().is_empty());
        }
    }

    /// One name per concept, with the old spellings kept as hidden aliases for one release.
    #[test]
    fn one_vocabulary_old_spellings_still_parse() {
        let parse = |args: &[&str]| Cli::try_parse_from(args).map(|c| c.command);
        match parse(&["trainer", "pipeline", "--out", "r", "--num-sequences", "3"]).unwrap() {
            Some(Command::Pipeline(p)) => assert_eq!(
                (p.run.as_path(), p.sequences),
                (std::path::Path::new("r"), 3)
            ),
            _ => panic!("pipeline did not parse"),
        }
        match parse(&["trainer", "pipeline", "--run", "r", "--sequences", "2"]).unwrap() {
            Some(Command::Pipeline(p)) => assert_eq!(p.sequences, 2),
            _ => panic!("pipeline did not parse"),
        }
        match parse(&["trainer", "bench-forward", "--scale", "1_2,1:8"]).unwrap() {
            Some(Command::BenchForward(b)) => assert_eq!(b.scales, [Scale::S1_2, Scale::S1_8]),
            _ => panic!("bench-forward did not parse"),
        }
        match parse(&[
            "trainer",
            "eval",
            "--checkpoint",
            "c",
            "--data",
            "d",
            "--release",
            "1.0",
        ])
        .unwrap()
        {
            Some(Command::Eval(e)) => {
                assert_eq!((e.release.as_str(), e.device.as_str()), ("v1.0", "auto"))
            }
            _ => panic!("eval did not parse"),
        }
        assert!(parse(&[
            "trainer",
            "eval",
            "--checkpoint",
            "c",
            "--data",
            "d",
            "--device",
            "tpu"
        ])
        .is_err());
        assert_eq!(threads(Some(0)), None);
        assert_eq!(threads(Some(3)), Some(3));
    }
}
