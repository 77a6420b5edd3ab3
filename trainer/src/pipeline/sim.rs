//! The simulated stages: the dataset (generated once, reused after), the pre-training (or weights made
//! elsewhere), and the pre-trained weights' score on the simulated validation frames.

use super::{PipelineArgs, Stages};
use crate::data::dataset::Dataset;
use crate::train::checkpoint::{self, CheckpointMeta};
use crate::train::evaluate::evaluate;
use crate::train::options::TrainOptions;
use crate::train::protocol;
use crate::train::run_log::{self, EpochRecord, RunPaths, ScaleMetrics};
use anyhow::{Context, Result};
use lmsc_datagen::synth::{generate, SynthOptions};
use lmsc_runtime::fsutil::write_atomic;
use std::path::{Path, PathBuf};

/// Generates the simulated dataset in `--data`, unless a complete one is there.
pub(super) fn dataset(a: &PipelineArgs, st: &mut Stages) -> Result<()> {
    st.start(&format!("simulated dataset in {}", a.data.display()));
    let marker = a.data.join(".complete");
    if marker.is_file() {
        eprintln!("reusing it ({} exists)", marker.display());
        return Ok(());
    }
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
    Ok(())
}

/// The pre-training run on the simulated sequences: the pipeline's knobs over `trainer train`'s
/// defaults.
pub(super) fn pretrain_options(a: &PipelineArgs, train: &[String], val: &[String]) -> TrainOptions {
    TrainOptions {
        epochs: a.epochs,
        batch: a.batch,
        crop: Some(a.crop),
        seed: a.seed,
        grid: a.grid,
        train_sequences: train.to_vec(),
        val_sequences: val.to_vec(),
        max_val: Some(a.val_frames),
        progress: true,
        ..TrainOptions::new(a.data.clone(), a.run.clone())
    }
}

/// The weights the real stages start from: `pretrained` when given (checked to be a checkpoint),
/// else this run's simulated pre-training (trained, resumed or reused). Returns the checkpoint.
pub(super) fn pretrain(
    a: &PipelineArgs,
    pretrained: Option<&Path>,
    train: &[String],
    val: &[String],
    st: &mut Stages,
) -> Result<PathBuf> {
    if let Some(p) = pretrained {
        st.start(&format!("pre-trained weights {}", p.display()));
        checkpoint::read_meta(p).with_context(|| format!("--pretrained {}", p.display()))?;
        return Ok(p.to_path_buf());
    }
    st.start(&format!(
        "pre-training LMSCNet on simulation in {}",
        a.run.display()
    ));
    protocol::train_or_reuse(pretrain_options(a, train, val))?;
    Ok(RunPaths::new(&a.run).best)
}

/// What the card reports of the pre-trained weights.
pub(super) struct Pretrained {
    /// This run's pre-training log (empty for weights made elsewhere).
    pub records: Vec<EpochRecord>,
    pub meta: CheckpointMeta,
    /// Their scores on this run's simulated validation frames.
    pub val: Vec<ScaleMetrics>,
}

/// Reads the pre-training's log and checkpoint. Its validation scores come from this run's log, or, for
/// weights trained elsewhere, are measured here on this run's validation frames (their own record may
/// be of another simulator version, and the card sets it beside the shipped weights' score on these
/// frames).
pub(super) fn pretrained(a: &PipelineArgs, ckpt: &Path, val: &[String]) -> Result<Pretrained> {
    let records = run_log::read_log(&RunPaths::new(&a.run).log).unwrap_or_default();
    let meta = checkpoint::read_meta(ckpt)?;
    let val = match records.iter().find(|r| r.epoch == meta.best_epoch) {
        Some(r) => r.val.clone(),
        None => score_on_sim_val(a, ckpt, val)?,
    };
    Ok(Pretrained { records, meta, val })
}

/// The checkpoint's metrics on the simulated validation frames the pre-training would have used.
pub(super) fn score_on_sim_val(
    a: &PipelineArgs,
    ckpt: &Path,
    val: &[String],
) -> Result<Vec<ScaleMetrics>> {
    let (net, _) = checkpoint::load(ckpt, tch::Device::cuda_if_available())
        .with_context(|| format!("loading {}", ckpt.display()))?;
    let ds = Dataset::open(&a.data, val, a.grid, "v1.1".parse()?)?;
    Ok(evaluate(&net, &ds, Some(a.val_frames), 1, false)?.metrics())
}
