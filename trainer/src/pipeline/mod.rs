//! The default job (`cargo run -p trainer` with no arguments): simulated data -> pre-train -> (when real
//! labelled scans are at hand) real training frames -> the by-sequence real-data protocol -> real
//! fine-tuning -> export -> run the runtime on a frame -> model card. Each stage is skipped when its
//! output is complete, so an interrupted job picks up where it stopped.
//!
//! The graphs go to `RUN/models`; the committed `models/` is replaced only with `--install`, so a
//! sim-only rerun on a machine without the real data never overwrites a better model.

mod card;
mod int8;

use crate::data::real::{self, RealData, RealOptions};
use crate::export::{calibrate, export_net, ExportOptions, Provenance};
use crate::model::Variant;
use crate::train::checkpoint;
use crate::train::evaluate::evaluate;
use crate::train::fit::{MixData, TrainOptions};
use crate::train::protocol::{self, FineTune, ProtocolReport};
use crate::train::run_log::{self, RunPaths};
use crate::train::{fusion_choice, logit_adjust, parallel};
use anyhow::{Context, Result};
use clap::Args;
use lmsc_cli::run::{run, Extras, ModelSource, RunConfig};
use lmsc_datagen::synth::{generate, SynthOptions};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, Scale};
use std::path::{Path, PathBuf};
use std::time::Instant;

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

/// Wall time per stage, printed at the end and written into the card. `RUN/stages.json` keeps each
/// stage's first complete run, so a resumed job (whose finished stages take no time) still reports what
/// the work cost.
#[derive(Default)]
pub struct Stages {
    done: Vec<(String, f64)>,
    current: Option<(String, Instant)>,
    first: std::collections::BTreeMap<String, f64>,
    path: Option<PathBuf>,
}

impl Stages {
    fn new(run: &Path) -> Self {
        let path = run.join("stages.json");
        let first = std::fs::read(&path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        Stages {
            first,
            path: Some(path),
            ..Default::default()
        }
    }

    fn start(&mut self, what: &str) {
        self.finish();
        eprintln!("\n== {what}");
        self.current = Some((what.to_string(), Instant::now()));
    }

    fn finish(&mut self) {
        if let Some((w, t)) = self.current.take() {
            let secs = t.elapsed().as_secs_f64();
            self.first.entry(w.clone()).or_insert(secs);
            self.done.push((w, secs));
            if let (Some(p), Ok(json)) = (&self.path, serde_json::to_vec_pretty(&self.first)) {
                if p.parent().is_some_and(|d| d.is_dir()) {
                    // Best effort: losing the record only loses the "first run" column.
                    let _ = write_atomic(p, &json);
                }
            }
        }
    }

    pub fn table(&self) -> String {
        let mut s = String::from("| stage | this run | first run |\n|---|---|---|\n");
        let (mut now, mut first) = (0.0, 0.0);
        for (w, t) in &self.done {
            let f = self.first.get(w).copied().unwrap_or(*t);
            (now, first) = (now + t, first + f);
            s += &format!("| {w} | {:.1} min | {:.1} min |\n", t / 60.0, f / 60.0);
        }
        s += &format!(
            "| all | {:.1} min | {:.1} min |\n",
            now / 60.0,
            first / 60.0
        );
        s
    }
}

/// The simulated pre-training the default job fine-tunes from when real scans are there (relative to the
/// project root, where `cargo run` starts).
pub const COMMITTED_PRETRAINED: &str = "models/pretrained/sim.safetensors";

/// The shared mini set beside the project, shown relative to it (as the docs name it).
fn default_real() -> Option<PathBuf> {
    let shared = std::env::var_os("LMSC_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared"));
    let shared = std::env::current_dir()
        .ok()
        .and_then(|d| shared.strip_prefix(d).ok().map(PathBuf::from))
        .unwrap_or(shared);
    let root = shared.join("data/semantickitti-mini");
    root.join("sequences").is_dir().then_some(root)
}

/// What the card needs to know about the run.
pub struct Outcome {
    pub sim_records: Vec<run_log::EpochRecord>,
    pub sim_best_epoch: usize,
    pub sim_val: Option<Vec<run_log::ScaleMetrics>>,
    /// The shipped weights on the same frames, when the logit adjustment changed them.
    pub shipped_sim_val: Option<Vec<run_log::ScaleMetrics>>,
    pub pretrained: Option<PathBuf>,
    /// How the pre-trained checkpoint was made, from the run options it records.
    pub pretrained_run: serde_json::Value,
    pub real: Option<RealOutcome>,
    pub manifest: crate::export::manifest::Manifest,
    pub stages: String,
    /// The int8 agreement table's rows and the frames it ran on, or why it could not be measured.
    pub int8: std::result::Result<Vec<int8::Agreement>, String>,
    pub int8_input: PathBuf,
}

pub struct RealOutcome {
    pub data: RealData,
    pub source_shown: PathBuf,
    /// The pre-trained (simulated-only) weights scored on the same held-out frames.
    pub baseline: Option<ProtocolReport>,
    pub protocol: Option<ProtocolReport>,
    pub schedule: FineTune,
    /// The final fine-tuning's log (validation on the simulated validation sequence).
    pub final_records: Vec<run_log::EpochRecord>,
    /// Class mix and densities of the simulated and the real training frames.
    pub sim_vs_real: String,
    /// Logit adjustment chosen on the protocol's folds (None without the protocol).
    pub adjust: Option<logit_adjust::Adjustment>,
    /// The shift the shipped model's heads got, per scale (empty without the protocol).
    pub shipped_bias: Vec<(Scale, [f32; lmsc_runtime::grid::NUM_CLASSES])>,
    /// The coarse heads' fusion into 1:1, chosen on the folds after the adjustment (None without the
    /// protocol or with `--no-fusion`).
    pub fusion: Option<fusion_choice::FusionChoice>,
}

pub fn run_pipeline(a: &PipelineArgs) -> Result<()> {
    let t0 = Instant::now();
    anyhow::ensure!(
        a.sequences >= 2,
        "--num-sequences {}: need at least one training and one validation sequence",
        a.sequences
    );
    anyhow::ensure!(
        a.real_head_window <= a.real_crop,
        "--real-head-window {}: must be at most --real-crop {} (0: no window)",
        a.real_head_window,
        a.real_crop
    );
    let (real_epochs, real_coarse_epochs, _) = a.real_schedule();
    anyhow::ensure!(
        real_coarse_epochs == 0 || real_coarse_epochs < real_epochs,
        "--real-coarse-epochs {real_coarse_epochs} must be below --real-epochs {real_epochs}: the 1:1 \
         head trains only in the epochs after them (--real-coarse-epochs 0 trains full epochs only)"
    );
    let seqs: Vec<String> = (0..a.sequences).map(|i| format!("{i:02}")).collect();
    let (train_seqs, val_seqs) = (
        seqs[..seqs.len() - 1].to_vec(),
        seqs[seqs.len() - 1..].to_vec(),
    );
    let real_source = if a.no_real {
        None
    } else if a.grid != GridDims::SEMANTIC_KITTI {
        eprintln!("real scans need the 256x256x32 grid; simulation only");
        None
    } else {
        a.real.clone().or_else(default_real)
    };
    let mut st = Stages::new(&a.run);

    st.start(&format!("simulated dataset in {}", a.data.display()));
    let marker = a.data.join(".complete");
    if marker.is_file() {
        eprintln!("reusing it ({} exists)", marker.display());
    } else {
        let opts = SynthOptions {
            sequences: a.sequences,
            frames_per_sequence: a.scans,
            seed: a.seed,
            grid: a.grid,
            ..SynthOptions::default()
        };
        let s = generate(&a.data, &opts, true).context("generating the simulated dataset")?;
        eprintln!(
            "{} sequences in {:.0} s ({:.1} scans/s)",
            s.sequences.len(),
            s.seconds,
            s.scans_per_second
        );
        write_atomic(&marker, b"complete\n")?;
    }

    let paths = RunPaths::new(&a.run);
    let committed = PathBuf::from(COMMITTED_PRETRAINED);
    let pretrained = a.pretrained.clone().or_else(|| {
        (real_source.is_some() && !a.pretrain_sim && committed.is_file()).then_some(committed)
    });
    let sim_ckpt = match &pretrained {
        Some(p) => {
            st.start(&format!("pre-trained weights {}", p.display()));
            checkpoint::read_meta(p).with_context(|| format!("--pretrained {}", p.display()))?;
            p.clone()
        }
        None => {
            st.start(&format!(
                "pre-training LMSCNet on simulation in {}",
                a.run.display()
            ));
            let opts = TrainOptions {
                data: a.data.clone(),
                out: a.run.clone(),
                epochs: a.epochs,
                batch: a.batch,
                crop: Some(a.crop),
                crop_candidates: 1,
                crop_focus: Default::default(),
                sensor: Default::default(),
                class_weights: Default::default(),
                lr: 1e-3,
                lr_decay: 0.98,
                seed: a.seed,
                variant: Variant::Multiscale,
                grid: a.grid,
                release: "v1.1".into(),
                train_sequences: train_seqs.clone(),
                val_sequences: val_seqs.clone(),
                flips: true,
                workers: 2,
                max_train: None,
                max_val: Some(a.val_frames),
                threads: None,
                device: "auto".into(),
                init: None,
                val_data: None,
                repeat: 1,
                mix: None,
                coarse_epochs: 0,
                observed_loss: false,
                head_window: None,
                val_every: 1,
                progress: true,
            };
            protocol::train_or_reuse(opts)?;
            paths.best.clone()
        }
    };
    let sim_records = run_log::read_log(&paths.log).unwrap_or_default();
    let sim_meta = checkpoint::read_meta(&sim_ckpt)?;
    let sim_best_epoch = sim_meta.best_epoch;
    // Simulated validation of the pre-trained weights: this run's log, or, for weights trained
    // elsewhere, scored here on this run's validation frames (their own record may be of another
    // simulator version, and the card sets it beside the shipped weights' score on these frames).
    let sim_val = match sim_records.iter().find(|r| r.epoch == sim_best_epoch) {
        Some(r) => Some(r.val.clone()),
        None => Some(score_on_sim_val(a, &sim_ckpt, &val_seqs)?),
    };

    let real = match &real_source {
        Some(src) => Some(real_stages(a, src, &sim_ckpt, &val_seqs, &mut st)?),
        None => {
            eprintln!("\nno real labelled scans (pass --real ROOT, or put ../shared beside the project); simulation only");
            None
        }
    };
    let ship = match &real {
        Some(_) => RunPaths::new(&a.run.join("real/final")).last,
        None => sim_ckpt.clone(),
    };

    let models = a.run.join("models");
    st.start(&format!("exporting ONNX graphs to {}", models.display()));
    let fusion = real
        .as_ref()
        .and_then(|r| r.fusion.as_ref())
        .map(|f| f.fusion())
        .unwrap_or_default();
    let manifest = export_models(
        &ship,
        real.as_ref().map_or(&[][..], |r| &r.shipped_bias),
        &fusion,
        &models,
        &calibration_dir(a, real.as_ref(), &train_seqs),
    )?;

    // The adjustment and the fusion change the shipped network after its last validation: score it
    // again.
    let changed =
        real.as_ref().is_some_and(|r| !r.shipped_bias.is_empty()) || !fusion.is_identity();
    let shipped_sim_val = match changed {
        true => Some(score_on_sim_val(
            a,
            &models.join("checkpoint.safetensors"),
            &val_seqs,
        )?),
        false => None,
    };

    st.start("lmsc-runtime on a held-out frame");
    let frame = match &real {
        Some(r) => first_frame(&r.data.eval_root, &r.data.sequences[0])?,
        None => first_frame(&a.data, &val_seqs[0])?,
    };
    let out = a.run.join("prediction");
    let cfg = RunConfig {
        scale: Some(Scale::S1_1),
        extras: Extras {
            png: true,
            ..Extras::default()
        },
        overwrite: true,
        progress: false,
        ..RunConfig::new(ModelSource::Directory(models.clone()), &frame, &out)
    };
    run(&cfg).context("running the exported 1:1 graph")?;

    st.start("int8 agreement (--kernels native-int8 against native)");
    let int8_input = match &real {
        Some(r) => r.data.eval_root.clone(),
        None => a.data.join("sequences").join(&val_seqs[0]),
    };
    let int8 =
        int8::measure(&models, &int8_input, &a.run.join("int8")).map_err(|e| format!("{e:#}"));
    match &int8 {
        Ok(rows) => eprint!("{}", int8::table(rows)),
        Err(e) => eprintln!("warning: int8 agreement not measured: {e}"),
    }
    st.finish();

    let outcome = Outcome {
        sim_records,
        sim_best_epoch,
        pretrained_run: sim_meta.run.clone(),
        sim_val,
        shipped_sim_val,
        pretrained: pretrained.clone(),
        real,
        manifest,
        stages: st.table(),
        int8,
        int8_input,
    };
    card::write(a, &outcome, &models.join("MODEL_CARD.md"))?;
    if a.install {
        install(&models, &a.models)?;
    }
    println!("{}", summary(a, &outcome, &models, &out, t0));
    Ok(())
}

/// The checkpoint's metrics on the simulated validation frames the pre-training would have used.
fn score_on_sim_val(
    a: &PipelineArgs,
    ckpt: &Path,
    val_seqs: &[String],
) -> Result<Vec<run_log::ScaleMetrics>> {
    let (net, _) = checkpoint::load(ckpt, tch::Device::cuda_if_available())
        .with_context(|| format!("loading {}", ckpt.display()))?;
    let ds = crate::data::dataset::Dataset::open(&a.data, val_seqs, a.grid, "v1.1".parse()?)?;
    Ok(evaluate(&net, &ds, Some(a.val_frames), 1, false)?.metrics())
}

/// Real training and evaluation frames, the protocol (with the pre-trained baseline on the same
/// frames) and the final fine-tuning on every real sequence.
fn real_stages(
    a: &PipelineArgs,
    src: &Path,
    sim_ckpt: &Path,
    sim_val: &[String],
    st: &mut Stages,
) -> Result<RealOutcome> {
    let work = a.data.with_file_name("real");
    st.start(&format!(
        "real training and evaluation frames from {}",
        src.display()
    ));
    let data = real::prepare(src, &work, &RealOptions::default(), true)?;
    eprint!("{}", real::density_table(&data.density));
    let sim_vs_real = real::sim_real_table(&a.data, &data.train_root, a.grid)?;
    eprint!("{sim_vs_real}");
    let (epochs, coarse_epochs, lr_decay) = a.real_schedule();
    let schedule = FineTune {
        init: sim_ckpt.to_path_buf(),
        epochs,
        coarse_epochs,
        batch: a.batch,
        crop: a.real_crop,
        crop_candidates: a.real_crop_candidates,
        crop_focus: a.real_crop_focus,
        sensor: crate::data::sensor::SensorAugment {
            yaw_deg: a.real_yaw,
            beam_drop: a.real_beam_drop,
            pitch_deg: a.real_pitch,
        },
        class_weights: a.real_class_weights,
        lr: a.real_lr,
        lr_decay,
        observed_loss: a.real_observed_loss,
        head_window: (a.real_head_window > 0).then_some(a.real_head_window),
        repeat: a.real_repeat,
        mix: (a.mix_sim > 0).then(|| MixData {
            data: a.data.clone(),
            sequences: (0..a.sequences - 1).map(|i| format!("{i:02}")).collect(),
            per_epoch: a.mix_sim,
        }),
        seed: a.seed,
        threads: None,
        progress: true,
    };
    let dir = a.run.join("real");
    // Every fine-tuning run at once (the shipped model's first: it has the most frames), side by side
    // where that pays (train/parallel.rs); the protocol then scores the folds it finds trained.
    let mut fin = schedule.options(
        &data,
        &dir.join("final"),
        &data.sequences,
        &a.data,
        sim_val,
        Some(a.val_frames),
    );
    // Only the last epoch's simulated score reaches the card; validating every full epoch cost ~4 min.
    fin.val_every = epochs;
    let mut runs = vec![fin];
    if a.folds > 0 {
        let folds = protocol::folds(&data.sequences, a.folds)?;
        runs.extend(protocol::fold_options(&data, &folds, &schedule, &dir));
    }
    let workers = parallel::Workers::detect(a.jobs, runs.len());
    st.start(&match &workers {
        Some(w) => format!(
            "fine-tuning: the shipped model and {} folds, {} at a time",
            runs.len() - 1,
            w.jobs
        ),
        None => format!(
            "fine-tuning: the shipped model and {} folds, one after another",
            runs.len() - 1
        ),
    });
    parallel::train_all(&runs, workers.as_ref())?;
    let (mut baseline, mut proto, mut adjust, mut fusion) = (None, None, None, None);
    if a.folds > 0 {
        st.start("the pre-trained weights on the held-out real frames (baseline)");
        let base = ProtocolReport {
            folds: protocol::folds(&data.sequences, a.folds)?
                .into_iter()
                .map(|f| {
                    let d = dir.join("baseline").join(format!("fold_{}", f.index));
                    protocol::score_fold(&data, f, sim_ckpt, &d)
                })
                .collect::<Result<_>>()?,
            schedule: schedule.clone(),
        };
        base.write(&dir.join("baseline"))?;
        eprint!("{}", base.markdown());
        baseline = Some(base);
        st.start(&format!(
            "real-data protocol: scoring {} folds by sequence",
            a.folds
        ));
        let p = protocol::run_protocol(&data, a.folds, &schedule, &dir)?;
        p.write(&dir)?;
        eprint!("{}", p.markdown());
        st.start(
            "logit adjustment: tau, share floor and empty shift per scale, nested over the folds",
        );
        let adj = logit_adjust::run(&data, &p, &dir)?;
        eprint!("{}", adj.markdown());
        if !a.no_fusion && p.folds.len() >= 2 {
            st.start("fusing the 1:2 and 1:4 heads into 1:1: weights nested over the folds");
            let fc = fusion_choice::run(&data, &p, &adj, &dir)?;
            eprint!("{}", fc.markdown());
            fusion = Some(fc);
        }
        adjust = Some(adj);
        proto = Some(p);
    }
    let final_records = run_log::read_log(&RunPaths::new(&dir.join("final")).log)?;
    let counts = logit_adjust::training_counts(&data, &data.sequences)?;
    let mut shipped_bias = match &adjust {
        Some(adj) => adj.shipped_biases(&counts)?,
        None => Vec::new(),
    };
    // With the fusion the 1:1 head's adjustment is the one chosen on the fused scores.
    if let Some(fc) = fusion.as_ref().filter(|f| !f.fusion().is_identity()) {
        let q = logit_adjust::occupied_shares(&counts);
        for (scale, b) in shipped_bias.iter_mut() {
            if *scale == Scale::S1_1 {
                *b = fc.chosen.fine.bias(&q);
            }
        }
    }
    Ok(RealOutcome {
        adjust,
        fusion,
        shipped_bias,
        data,
        source_shown: src.to_path_buf(),
        baseline,
        protocol: proto,
        schedule,
        final_records,
        sim_vs_real,
    })
}

fn calibration_dir(a: &PipelineArgs, real: Option<&RealOutcome>, sim_train: &[String]) -> PathBuf {
    match real {
        Some(r) => r
            .data
            .train_root
            .join("sequences")
            .join(&r.data.sequences[0]),
        None => a.data.join("sequences").join(&sim_train[0]),
    }
}

/// Graphs, calibration ranges (measured on 8 training frames) and the weights beside them, so
/// `lmsc-runtime bench` can time libtorch on the same weights. `bias` (the logit adjustment) goes into
/// the heads first, and `fusion` into the 1:1 output, so the checkpoint, the graphs and their golden
/// agreement all carry them.
fn export_models(
    ckpt: &Path,
    bias: &[(Scale, [f32; lmsc_runtime::grid::NUM_CLASSES])],
    fusion: &crate::model::Fusion,
    models: &Path,
    calib_dir: &Path,
) -> Result<crate::export::manifest::Manifest> {
    std::fs::create_dir_all(models).with_context(|| format!("creating {}", models.display()))?;
    // Weights only: a run's `last` checkpoint also carries the Adam moments (3x the size), which
    // nobody loading the shipped model needs.
    let ck = models.join("checkpoint.safetensors");
    let (mut net, mut meta) = checkpoint::load(ckpt, tch::Device::Cpu)
        .with_context(|| format!("loading {}", ckpt.display()))?;
    net.set_fusion(fusion.clone())?;
    meta.fusion = fusion.clone();
    if let (serde_json::Value::Object(m), false) = (&mut meta.run, fusion.is_identity()) {
        m.insert("fusion".into(), serde_json::json!(fusion.describe()));
    }
    for (scale, b) in bias {
        logit_adjust::apply(&net, *scale, b)?;
    }
    if !bias.is_empty() {
        if let serde_json::Value::Object(m) = &mut meta.run {
            m.insert(
                "logit_adjustment".into(),
                serde_json::json!(bias
                    .iter()
                    .map(|(s, b)| (s.name(), b.to_vec()))
                    .collect::<std::collections::BTreeMap<_, _>>()),
            );
        }
    }
    checkpoint::save(&net, &ck, &meta, &[])?;
    let calibration = calibrate(&net, calib_dir, 8)?;
    let opts = ExportOptions {
        calibration: Some(calibration),
        ..ExportOptions::default()
    };
    let manifest = export_net(&net, &Provenance::of_checkpoint(&ck, &meta), models, &opts)?;
    eprintln!("wrote {} graphs", manifest.graphs.len());
    Ok(manifest)
}

/// Copies the run's graphs, manifest, checkpoint and card over `dest` (each file atomically).
fn install(models: &Path, dest: &Path) -> Result<()> {
    std::fs::create_dir_all(dest).with_context(|| format!("creating {}", dest.display()))?;
    for e in std::fs::read_dir(models).with_context(|| format!("listing {}", models.display()))? {
        let p = e?.path();
        if p.is_file() {
            let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            write_atomic(&dest.join(p.file_name().context("file name")?), &bytes)?;
        }
    }
    Ok(())
}

/// The first input frame of a sequence's `voxels/` folder.
fn first_frame(root: &Path, seq: &str) -> Result<PathBuf> {
    let dir = root.join("sequences").join(seq).join("voxels");
    let mut bins: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "bin"))
        .collect();
    bins.sort();
    bins.into_iter()
        .next()
        .with_context(|| format!("no .bin frames in {}", dir.display()))
}

fn summary(a: &PipelineArgs, o: &Outcome, models: &Path, pred: &Path, t0: Instant) -> String {
    let mut s = format!(
        "\nDone in {:.1} min.\n\n",
        t0.elapsed().as_secs_f64() / 60.0
    );
    s += &o.stages;
    if let Some(p) = o.real.as_ref().and_then(|r| r.protocol.as_ref()) {
        let (iou, miou) = p.mean_1_1();
        s += &format!(
            "\nreal-data protocol ({} folds by sequence), 1:1 mean over folds: IoU {:.1}, mIoU {:.1}\n",
            p.folds.len(),
            100.0 * iou,
            100.0 * miou
        );
        if let Some(b) = o.real.as_ref().and_then(|r| r.baseline.as_ref()) {
            let (iou, miou) = b.mean_1_1();
            s += &format!(
                "simulation-only weights on the same frames:             IoU {:.1}, mIoU {:.1}\n",
                100.0 * iou,
                100.0 * miou
            );
        }
    }
    s += &format!(
        "\nmodel card  {0}/MODEL_CARD.md\ngraphs      {0}/lmsc_1_{{1,2,4,8}}.onnx\nrun         {1}\nprediction  {2}\n",
        models.display(),
        a.run.display(),
        pred.display()
    );
    s += &if a.install {
        format!(
            "installed   {} now holds these graphs and card\n",
            a.models.display()
        )
    } else {
        format!(
            "{} is untouched; rerun with --install to replace it with these graphs\n",
            a.models.display()
        )
    };
    s
}
