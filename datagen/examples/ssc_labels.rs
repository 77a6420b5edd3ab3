//! `trainer ssc-labels` without libtorch: the same flags and code (`lmsc_datagen::cli`), for scripts
//! that need SemanticKITTI-style ground truth but not the trainer, such as `scripts/beams_study.sh`.
//!
//! `cargo run --release -p lmsc-datagen --example ssc_labels -- --sequence ROOT/sequences/00 --out DIR`

use clap::Parser;
use lmsc_datagen::cli::{run_ssc_labels, SscLabelsArgs};

#[derive(Parser)]
#[command(about = "SemanticKITTI SSC voxel files for a labelled KITTI-odometry sequence")]
struct Cli {
    #[command(flatten)]
    args: SscLabelsArgs,
}

fn main() -> anyhow::Result<()> {
    run_ssc_labels(&Cli::parse().args)
}
