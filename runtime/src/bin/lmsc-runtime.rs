//! `lmsc-runtime`: command-line front end of the LMSC runtime. Each subcommand is a variant of [`Command`]
//! with its own argument struct and `run_*` function; the logic lives in the library.

use anyhow::{Context, Result};
use clap::{CommandFactory, Parser, Subcommand};
use lmsc_runtime::eval::{evaluate, merge, EvalOptions, Partial};
use lmsc_runtime::formats::velodyne::{read_point_labels, read_scan};
use lmsc_runtime::formats::voxel::{write_packed, Release};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::shard::Shard;
use lmsc_runtime::voxelize::voxelize;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "lmsc-runtime",
    version,
    about = "LMSCNet semantic scene completion runtime",
    long_about = "LMSCNet semantic scene completion runtime.\n\nWithout a subcommand it completes frames: \
                  lmsc-runtime --model models/lmsc_1_4.onnx --input PATH --output DIR",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// The default mode: complete frames (see lmsc_runtime::run).
    #[command(flatten)]
    run: lmsc_runtime::run::RunArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Turn a LiDAR scan (KITTI velodyne .bin) into a bit-packed SemanticKITTI input grid.
    Voxelize(VoxelizeArgs),
    /// Score predictions against SemanticKITTI ground truth, like evaluate_completion.py.
    Eval(EvalArgs),
    /// Print per-scale latency, FPS and peak memory of the ONNX graphs (and libtorch, when available).
    Bench(lmsc_runtime::bench::BenchArgs),
}

#[derive(clap::Args, Debug)]
struct VoxelizeArgs {
    /// Scan: f32 little-endian (x, y, z, intensity) per point.
    #[arg(long)]
    input: PathBuf,
    /// Output grid, bit-packed MSB first, file layout (x, y, z).
    #[arg(long)]
    output: PathBuf,
    /// Per-point SemanticKITTI labels (u32); with them a voxel is occupied only if its majority label is
    /// non-zero, which reproduces the official inputs. Without them any point occupies its voxel.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// Release convention of the written file (v1.1 unless a v1.0 tool must read it).
    #[arg(long, default_value = "v1.1")]
    release: Release,
    /// Grid size in voxels (for tests and experiments; the network expects 256x256x32).
    #[arg(long, default_value = "256x256x32", hide = true)]
    grid: GridDims,
}

#[derive(clap::Args, Debug)]
struct EvalArgs {
    /// SemanticKITTI root with sequences/NN/voxels/*.label and *.invalid.
    #[arg(long, required_unless_present = "merge")]
    dataset: Option<PathBuf>,
    /// Root with sequences/NN/predictions/*.label (raw label ids); defaults to --dataset.
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Sequences to score, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "08")]
    sequences: Vec<String>,
    /// Output scale to score: 1_1, 1_2, 1_4 or 1_8.
    #[arg(long, default_value = "1_1")]
    scale: Scale,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Release of the dataset's voxel files (v1.0 files are shifted back to v1.1 on reading).
    #[arg(long, default_value = "v1.1")]
    release: Release,
    /// Full-resolution grid size in voxels.
    #[arg(long, default_value = "256x256x32", hide = true)]
    grid: GridDims,
    /// Score only shard I of N (0-based) of the frames [default: from JOB_COMPLETION_INDEX +
    /// LMSC_SHARDS or SLURM_ARRAY_TASK_ID/COUNT when set, else all].
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
    /// Also write the confusion matrix to FILE (JSON), for `--merge` to combine the shards.
    #[arg(long, value_name = "FILE")]
    confusion: Option<PathBuf>,
    /// Combine the shards' --confusion files into the whole dataset's scores (no scoring).
    #[arg(long, value_name = "FILES", num_args = 1.., conflicts_with_all = ["dataset", "predictions", "shard"])]
    merge: Vec<PathBuf>,
}

fn run_voxelize(a: &VoxelizeArgs) -> Result<()> {
    a.grid.validate()?;
    let points = if a.input.extension().is_some_and(|e| e == "pcd") {
        lmsc_runtime::formats::pcd::read_pcd(&a.input)?
    } else {
        read_scan(&a.input)?
    };
    let labels = match &a.labels {
        Some(p) => Some(read_point_labels(p, points.len())?),
        None => None,
    };
    let mut v = voxelize(&points, labels.as_deref(), a.grid)
        .with_context(|| format!("voxelizing {}", a.input.display()))?;
    a.release.from_v11(&mut v.grid);
    write_packed(&a.output, &v.grid, a.grid)?;
    let s = v.stats;
    println!(
        "{}: {} points, {} in the grid; dropped: {} non-finite, {} out of range, {} ego car, {} outside grid",
        a.input.display(),
        s.points,
        s.kept,
        s.dropped_non_finite,
        s.dropped_range,
        s.dropped_ego_car,
        s.dropped_outside_grid
    );
    let rule = if labels.is_some() {
        format!(
            "majority label non-zero; {} voxels with an unlabeled majority left empty",
            s.majority_unlabeled
        )
    } else {
        "any point".to_string()
    };
    println!(
        "wrote {} ({} grid, {}): {} occupied voxels ({:.2}%), rule: {rule}",
        a.output.display(),
        a.grid,
        a.release,
        s.occupied,
        100.0 * s.occupied as f64 / a.grid.len() as f64
    );
    Ok(())
}

fn run_eval(a: &EvalArgs) -> Result<()> {
    if !a.merge.is_empty() {
        let (result, merged) = merge(&a.merge)?;
        if let Some(path) = &a.confusion {
            merged.write(path)?;
        }
        if a.json {
            println!("{}", serde_json::to_string(&result.report)?);
        } else {
            println!(
                "{} frames from {} shards, sequences {}, scale {}",
                result.frames,
                a.merge.len(),
                merged.sequences.join(","),
                merged.scale
            );
            println!("{}", result.report);
        }
        return Ok(());
    }
    let dataset = a.dataset.clone().context("--dataset is required")?;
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
    if a.json {
        println!("{}", serde_json::to_string(&result.report)?);
    } else {
        println!(
            "{} frames, sequences {}, scale {}",
            result.frames,
            a.sequences.join(","),
            a.scale
        );
        println!("{}", result.report);
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Some(Command::Voxelize(a)) => run_voxelize(a),
        Some(Command::Eval(a)) => run_eval(a),
        Some(Command::Bench(a)) => lmsc_runtime::bench::bench(a),
        None if cli.run.input.is_none() && cli.run.model.is_none() && cli.run.models.is_none() => {
            let _ = Cli::command().print_help();
            return ExitCode::from(2);
        }
        None => lmsc_runtime::run::run_command(&cli.run),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
