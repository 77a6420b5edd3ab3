//! `lmsc-runtime eval`: scores a predictions tree against SemanticKITTI ground truth, or merges the
//! shards' confusion files, through [`lmsc_runtime::eval`].

use crate::choice::choice;
use anyhow::{Context, Result};
use lmsc_runtime::eval::{evaluate, merge, EvalOptions, Partial};
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::shard::Shard;
use std::path::PathBuf;

/// Options of `lmsc-runtime eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// SemanticKITTI root with sequences/NN/voxels/*.label and *.invalid.
    #[arg(
        long = "data",
        alias = "dataset",
        value_name = "ROOT",
        required_unless_present = "merge"
    )]
    pub dataset: Option<PathBuf>,
    /// Root with sequences/NN/predictions/*.label (raw label ids); defaults to --data.
    #[arg(long)]
    pub predictions: Option<PathBuf>,
    /// Sequences to score, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "08")]
    pub sequences: Vec<String>,
    /// Output scale to score.
    #[arg(long, default_value = "1_1", value_parser = choice::<Scale>())]
    pub scale: Scale,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Release of the dataset's voxel files (v1.0 files are shifted back to v1.1 on reading).
    #[arg(long, default_value = "v1.1", value_parser = choice::<Release>())]
    pub release: Release,
    /// Full-resolution grid size in voxels.
    #[arg(long, default_value = "256x256x32", hide = true)]
    pub grid: GridDims,
    /// Score only shard I of N (0-based) of the frames [default: from JOB_COMPLETION_INDEX +
    /// LMSC_SHARDS or SLURM_ARRAY_TASK_ID/COUNT when set, else all].
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
    /// Also write the confusion matrix to FILE (JSON), for `--merge` to combine the shards.
    #[arg(long, value_name = "FILE")]
    pub confusion: Option<PathBuf>,
    /// Combine the shards' --confusion files into the whole dataset's scores (no scoring).
    #[arg(long, value_name = "FILES", num_args = 1.., conflicts_with_all = ["dataset", "predictions", "shard"])]
    pub merge: Vec<PathBuf>,
}

/// `lmsc-runtime eval`: scores a predictions tree (or merges shards' scores) and prints a table or
/// one JSON object.
pub fn eval_command(a: &EvalArgs) -> Result<()> {
    let (result, heading) = if a.merge.is_empty() {
        let dataset = a.dataset.clone().context("--data is required")?;
        let opts = EvalOptions {
            predictions: a.predictions.clone().unwrap_or_else(|| dataset.clone()),
            dataset,
            sequences: a.sequences.clone(),
            scale: a.scale,
            release: a.release,
            dims: a.grid,
            shard: Shard::resolve(a.shard)?,
        };
        let result = evaluate(&opts)?;
        if let Some(n) = &result.notice {
            eprintln!("{n}");
        }
        if let Some(path) = &a.confusion {
            Partial::new(&opts, &result).write(path)?;
        }
        let heading = format!(
            "{} frames, sequences {}, scale {}",
            result.frames,
            a.sequences.join(","),
            a.scale
        );
        (result, heading)
    } else {
        let (result, merged) = merge(&a.merge)?;
        if let Some(path) = &a.confusion {
            merged.write(path)?;
        }
        let heading = format!(
            "{} frames from {} shards, sequences {}, scale {}",
            result.frames,
            a.merge.len(),
            merged.sequences.join(","),
            merged.scale
        );
        (result, heading)
    };
    if a.json {
        println!("{}", serde_json::to_string(&result.report)?);
    } else {
        println!("{heading}\n{}", result.report);
    }
    Ok(())
}
