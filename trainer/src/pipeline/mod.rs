//! The default job (`cargo run -p trainer` with no arguments): simulated data -> pre-train -> (when real
//! labelled scans are at hand) real training frames -> the by-sequence real-data protocol -> real
//! fine-tuning -> export -> run the runtime on a frame -> model card. Each stage is skipped when its
//! output is complete, so an interrupted job picks up where it stopped.
//!
//! The graphs go to `RUN/models`; the committed `models/` is replaced only with `--install`, so a
//! sim-only rerun on a machine without the real data never overwrites a better model.
//!
//! This file is the story, in stage order; each stage is in its own module: [`args`] (the knobs),
//! `sim` (simulated data, pre-training), `real` (real frames, fine-tuning), `choices` (protocol,
//! adjustment, fusion), `ship` (the shipped model's export), `checks` (the runtime on the graphs),
//! [`stages`] (stage times), `card` and `summary` (what is written and printed at the end); [`beams`]
//! scores a finished job's folds at fewer LiDAR layers (`trainer beams`), [`gate_check`] with the
//! runtime's gated 1:1 head (`trainer gate-check`), [`tta_check`] with its flip average (`trainer
//! tta-check`); both export the folds through [`fold_graphs`].

pub mod args;
pub mod beams;
mod card;
mod checks;
mod choices;
pub mod fold_graphs;
pub mod gate_check;
mod int8;
mod real;
mod ship;
mod sim;
pub mod stages;
mod summary;
pub mod tta_check;

pub use args::{PipelineArgs, Recipe};
pub use real::RealOutcome;
pub use stages::Stages;

use crate::train::run_log;
use anyhow::Result;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti;
use std::path::PathBuf;
use std::time::Instant;

/// The simulated pre-training the default job fine-tunes from when real scans are there (relative to the
/// project root, where `cargo run` starts).
pub const COMMITTED_PRETRAINED: &str = "models/pretrained/sim.safetensors";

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

/// The whole job, stage by stage (see the module comment).
pub fn run_pipeline(a: &PipelineArgs) -> Result<()> {
    let t0 = Instant::now();
    a.validate()?;
    let (train_seqs, val_seqs) = a.sim_split();
    let real_source = real_source(a);
    let mut st = Stages::new(&a.run);

    sim::dataset(a, &mut st)?;
    let pretrained = pretrained_weights(a, real_source.is_some());
    let sim_ckpt = sim::pretrain(a, pretrained.as_deref(), &train_seqs, &val_seqs, &mut st)?;
    let pre = sim::pretrained(a, &sim_ckpt, &val_seqs)?;

    let real = match &real_source {
        Some(src) => Some(real::stages(a, src, &sim_ckpt, &val_seqs, &mut st)?),
        None => {
            eprintln!("\nno real labelled scans (pass --real ROOT, or put ../shared beside the project); simulation only");
            None
        }
    };

    let models = a.run.join("models");
    let split = (&train_seqs[..], &val_seqs[..]);
    let shipped = ship::export(a, &sim_ckpt, real.as_ref(), split, &models, &mut st)?;
    let out = checks::predict_frame(a, real.as_ref(), &val_seqs, &models, &mut st)?;
    let (int8, int8_input) = checks::int8_agreement(a, real.as_ref(), &val_seqs, &models, &mut st);
    st.finish();

    let outcome = Outcome {
        sim_records: pre.records,
        sim_best_epoch: pre.meta.best_epoch,
        pretrained_run: pre.meta.run,
        sim_val: Some(pre.val),
        shipped_sim_val: shipped.sim_val,
        pretrained,
        real,
        manifest: shipped.manifest,
        stages: st.table(),
        int8,
        int8_input,
    };
    card::write(a, &outcome, &models.join("MODEL_CARD.md"))?;
    if a.install {
        ship::install(&models, &a.models)?;
    }
    println!("{}", summary::summary(a, &outcome, &models, &out, t0));
    Ok(())
}

/// The real labelled scans the job uses: `--real`, else the shared mini set when it is there; none
/// with `--no-real` or on a grid other than SemanticKITTI's.
fn real_source(a: &PipelineArgs) -> Option<PathBuf> {
    if a.no_real {
        None
    } else if a.grid != GridDims::SEMANTIC_KITTI {
        eprintln!("real scans need the 256x256x32 grid; simulation only");
        None
    } else {
        a.real.clone().or_else(default_real)
    }
}

/// The weights the real stages start from instead of a simulated pre-training here: `--pretrained`,
/// or (with real scans and without `--pretrain-sim`) the committed one when it is there.
fn pretrained_weights(a: &PipelineArgs, real: bool) -> Option<PathBuf> {
    let committed = PathBuf::from(COMMITTED_PRETRAINED);
    a.pretrained
        .clone()
        .or_else(|| (real && !a.pretrain_sim && committed.is_file()).then_some(committed))
}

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
    kitti::is_tree(&root).then_some(root)
}
