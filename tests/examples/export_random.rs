//! Exports a seeded random-init LMSCNet at full size (256x256x32), for timing the graphs without a
//! trained checkpoint (speed does not depend on the weight values).
//!
//! `cargo run --release -p lmsc-tests --example export_random -- OUT_DIR [native|as-conv2d] [Z_GROUP]`

use anyhow::{Context, Result};
use lmsc_runtime::grid::GridDims;
use lmsc_tests::random_net;
use lmsc_trainer::export::{export_net, ExportOptions, LowerOptions, Provenance};
use lmsc_trainer::model::Variant;
use std::path::PathBuf;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .context("usage: export_random OUT_DIR [native|as-conv2d] [Z_GROUP]")?,
    );
    let conv3d = args
        .next()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or_default();
    let z_group = args.next().map(|s| s.parse()).transpose()?;
    let net = random_net(GridDims::SEMANTIC_KITTI, Variant::Multiscale, 1)?;
    let opts = ExportOptions {
        lower: LowerOptions { conv3d, z_group },
        ..Default::default()
    };
    let source = Provenance {
        checkpoint: None,
        training_run: serde_json::json!({"weights": "random init, seed 1"}),
    };
    let m = export_net(&net, &source, &out, &opts)?;
    println!(
        "{} graphs ({}) -> {}",
        m.graphs.len(),
        m.conv3d.as_deref().unwrap_or("?"),
        out.display()
    );
    Ok(())
}
