//! Command-line front ends for the `trainer` binary's `ssc-labels`, `synth` and `synth-stats`
//! subcommands: clap argument structs plus `run_*` functions, so the binary only adds enum variants.

use crate::ssc_labels::{build_sequence, InputRule, SscOptions};
use crate::stats::dataset_stats;
use crate::synth::{generate, SynthOptions};
use anyhow::{Context, Result};
use clap::Args;
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::shard::Shard;
use std::path::PathBuf;

/// `ssc-labels`: SemanticKITTI SSC voxel files for a labelled KITTI-odometry sequence.
#[derive(Args, Debug, Clone)]
pub struct SscLabelsArgs {
    /// Sequence directory with velodyne/, labels/, poses.txt and calib.txt.
    #[arg(long)]
    pub sequence: PathBuf,
    /// v1.1 (the fixed grid) or v1.0 (the original release's one-voxel z shift).
    #[arg(long, default_value = "v1.1", value_parser = lmsc_cli::choice::choice::<Release>())]
    pub release: Release,
    /// Output directory (default: SEQUENCE/voxels).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Later scans aggregated into each target.
    #[arg(long, default_value_t = 70)]
    pub future_scans: usize,
    /// Earlier scans aggregated too (0 = SemanticKITTI's future-only window; more gives denser
    /// training targets, and with --stride 1 every scan becomes a training frame).
    #[arg(long, default_value_t = 0)]
    pub past_scans: usize,
    /// Scans between labelled frames.
    #[arg(long, default_value_t = 5)]
    pub stride: usize,
    /// Input occupancy from any point instead of the reference's majority-labelled rule.
    #[arg(long)]
    pub any_point: bool,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Grid size in voxels (x, y, z).
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// Build only shard I of N (0-based) of the frames [default: from JOB_COMPLETION_INDEX +
    /// LMSC_SHARDS or SLURM_ARRAY_TASK_ID/COUNT when set, else all].
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
}

pub fn run_ssc_labels(a: &SscLabelsArgs) -> Result<()> {
    let opts = SscOptions {
        grid: a.grid,
        future_scans: a.future_scans,
        past_scans: a.past_scans,
        stride: a.stride,
        input_rule: if a.any_point {
            InputRule::AnyPoint
        } else {
            InputRule::MajorityLabelled
        },
        release: a.release,
        threads: a.threads,
        out_dir: a.out.clone(),
        shard: Shard::resolve(a.shard)?,
        tr: None,
        max_frames: None,
    };
    let s = build_sequence(&a.sequence, &opts, true)?;
    println!(
        "{}: wrote {} frames ({} skipped, no labelled point in their window) to {} in {:.1} s \
         ({} threads, {:.2} s per frame per thread)",
        a.sequence.display(),
        s.frames.len(),
        s.skipped.len(),
        s.out_dir.display(),
        s.seconds,
        s.threads,
        s.seconds_per_frame
    );
    Ok(())
}

/// `synth`: simulated LiDAR sequences in SemanticKITTI layout, with SSC labels.
#[derive(Args, Debug, Clone)]
pub struct SynthArgs {
    /// Dataset root; sequences go to ROOT/sequences/NN.
    #[arg(long)]
    pub out: PathBuf,
    /// How many sequences to simulate (00, 01, ...).
    #[arg(long, alias = "sequences", default_value_t = 1)]
    pub num_sequences: usize,
    /// Scans per sequence (every 5th gets SSC labels).
    #[arg(long, alias = "frames", default_value_t = 100)]
    pub scans: usize,
    /// LiDAR beams: 64 (HDL-64E), or 32, 16, 8 (every k-th beam kept).
    #[arg(long, default_value_t = 64)]
    pub beams: usize,
    /// Seed of the simulated world and sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Skip the SSC label builder (scans, labels and poses only).
    #[arg(long)]
    pub no_labels: bool,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Grid size in voxels (x, y, z).
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// Simulate only shard I of N (0-based) of the scans (needs --no-labels; build labels after with
    /// `ssc-labels --shard`) [default: from the scheduler's variables when set, else all].
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
}

pub fn run_synth(a: &SynthArgs) -> Result<()> {
    let opts = SynthOptions {
        sequences: a.num_sequences,
        frames_per_sequence: a.scans,
        beams: a.beams,
        seed: a.seed,
        grid: a.grid,
        ssc_labels: !a.no_labels,
        threads: a.threads,
        shard: Shard::resolve(a.shard)?,
        ..Default::default()
    };
    let s = generate(&a.out, &opts, true)?;
    for q in &s.sequences {
        let labelled = q.ssc.as_ref().map_or(0, |l| l.frames.len());
        println!(
            "{}: {} scans ({:.0} points each), {} labelled frames",
            q.dir.display(),
            q.frames,
            q.mean_points,
            labelled
        );
    }
    println!(
        "{} sequences in {:.1} s, {:.1} scans/s simulated",
        s.sequences.len(),
        s.seconds,
        s.scans_per_second
    );
    Ok(())
}

/// `synth-stats`: input density, known fraction and class histogram against SemanticKITTI.
#[derive(Args, Debug, Clone)]
pub struct SynthStatsArgs {
    /// Dataset root holding sequences/NN/voxels/.
    pub root: PathBuf,
    /// Grid size in voxels (x, y, z).
    #[arg(long, default_value = "256x256x32")]
    pub grid: GridDims,
    /// Also write the statistics as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run_synth_stats(a: &SynthStatsArgs) -> Result<()> {
    let s = dataset_stats(&a.root, a.grid)?;
    print!("{}", s.table());
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&s).context("serializing the statistics")?;
        write_atomic(p, text.as_bytes())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(subcommand)]
        cmd: Cmd,
    }

    #[derive(clap::Subcommand)]
    enum Cmd {
        SscLabels(SscLabelsArgs),
        Synth(SynthArgs),
        SynthStats(SynthStatsArgs),
    }

    #[test]
    fn arguments_parse() {
        let c = Cli::parse_from(["t", "ssc-labels", "--sequence", "s/00", "--release", "v1.0"]);
        match c.cmd {
            Cmd::SscLabels(a) => {
                assert_eq!(a.release, Release::V1_0);
                assert_eq!(a.future_scans, 70);
            }
            _ => unreachable!(),
        }
        let c = Cli::parse_from(["t", "synth", "--out", "d", "--beams", "16", "--scans", "7"]);
        match c.cmd {
            Cmd::Synth(a) => assert_eq!((a.beams, a.scans, a.num_sequences), (16, 7, 1)),
            _ => unreachable!(),
        }
        // The old spellings stay as hidden aliases for one release.
        let c = Cli::parse_from([
            "t",
            "synth",
            "--out",
            "d",
            "--sequences",
            "3",
            "--frames",
            "9",
        ]);
        match c.cmd {
            Cmd::Synth(a) => assert_eq!((a.scans, a.num_sequences), (9, 3)),
            _ => unreachable!(),
        }
        let c = Cli::parse_from(["t", "synth-stats", "root", "--grid", "64x64x16"]);
        match c.cmd {
            Cmd::SynthStats(a) => assert_eq!(a.grid, GridDims::new(64, 64, 16)),
            _ => unreachable!(),
        }
        assert!(
            Cli::try_parse_from(["t", "ssc-labels", "--sequence", "x", "--release", "v2"]).is_err()
        );
    }
}
