//! Regenerates tests/fixtures/golden/: a tiny LMSCNet (16x16x8 grid) with briefly trained weights, its
//! exported ONNX graphs (default lowering) and manifest, an input grid and the tch eval-mode logits per
//! scale. `runtime/tests/golden_fixture.rs` checks the runtime against these without libtorch.
//!
//! `cargo run -p lmsc-tests --example make_golden` (deterministic: same bytes on every run on one machine).

use anyhow::{Context, Result};
use lmsc_runtime::formats::npy::write_npy;
use lmsc_runtime::grid::GridDims;
use lmsc_tests::{briefly_train, occupancy, random_net, tch_logits};
use lmsc_trainer::export::{export_net, ExportOptions, Provenance};
use lmsc_trainer::model::Variant;
use std::path::PathBuf;

const GRID: GridDims = GridDims::new(16, 16, 8);
const SEED: i64 = 2024;
const STEPS: usize = 4;

fn main() -> Result<()> {
    tch::set_num_threads(1);
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/golden");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let net = random_net(GRID, Variant::Multiscale, SEED)?;
    briefly_train(&net, STEPS, 2, SEED + 1)?;
    let source = Provenance {
        checkpoint: None,
        training_run: serde_json::json!({
            "fixture": "cargo run -p lmsc-tests --example make_golden",
            "seed": SEED,
            "adam_steps_on_random_labels": STEPS,
        }),
    };
    let manifest = export_net(&net, &source, &dir, &ExportOptions::default())?;
    let (x, occ) = occupancy(1, GRID, 0.05, SEED + 2)?;
    let shape = occ.shape().to_vec();
    let input = occ.as_standard_layout();
    write_npy(
        &dir.join("input.npy"),
        input.as_slice().context("input layout")?,
        &shape,
    )?;
    for g in &manifest.graphs {
        let scale = g.scale.parse()?;
        let logits = tch_logits(&net, &x, scale)?;
        let shape = logits.shape().to_vec();
        let data = logits.as_standard_layout();
        let path = dir.join(format!("expected_logits_{}.npy", g.scale));
        write_npy(&path, data.as_slice().context("logits layout")?, &shape)?;
        println!("{} -> {} and {}", g.scale, g.file.display(), path.display());
    }
    Ok(())
}
