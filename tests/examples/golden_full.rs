//! Full-size golden comparison (256x256x32): exported ONNX graphs through `lmsc_runtime::engine` against
//! the tch eval-mode forward, per scale, for a random-init and a briefly trained LMSCNet, with both Conv3d
//! lowerings. Prints max |logit diff| and arg-max agreement; exits non-zero if any scale misses the
//! golden tolerance.
//!
//! `cargo run --release -p lmsc-tests --example golden_full [-- KEEP_DIR]`: with KEEP_DIR the exported
//! graphs stay in KEEP_DIR/{random,trained}-{native,as-conv2d}/ (e.g. for scripts/bench_onnx.py).

use anyhow::{Context, Result};
use lmsc_runtime::engine::{Engine, EngineOptions, Kernels, Want};
use lmsc_runtime::grid::GridDims;
use lmsc_tests::{briefly_train, occupancy, random_net, tch_logits, Agreement};
use lmsc_trainer::export::{export_net, Conv3dLowering, ExportOptions, LowerOptions, Provenance};
use lmsc_trainer::model::{Net, Variant};
use std::path::PathBuf;
use std::time::Instant;

fn main() -> Result<()> {
    let keep: Option<PathBuf> = std::env::args().nth(1).map(PathBuf::from);
    let tmp = tempfile::tempdir()?;
    let root = keep.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    tch::set_num_threads(2);
    let grid = GridDims::SEMANTIC_KITTI;

    let random = random_net(grid, Variant::Multiscale, 1)?;
    // Train on 64x64 crops (the net is fully convolutional in x, y), then copy the weights and running
    // statistics into a full-size net.
    let t = Instant::now();
    let small = random_net(GridDims::new(64, 64, 32), Variant::Multiscale, 2)?;
    briefly_train(&small, 5, 2, 40)?;
    let mut trained = random_net(grid, Variant::Multiscale, 2)?;
    trained
        .vs
        .copy(&small.vs)
        .context("copying trained weights")?;
    println!(
        "trained 5 Adam steps on 64x64x32 crops in {:.1} s",
        t.elapsed().as_secs_f64()
    );

    let (x, occ) = occupancy(1, grid, 0.01, 7)?;
    let mut all_pass = true;
    for (name, net) in [("random", &random), ("trained", &trained)] {
        let expected: Vec<_> = net
            .graph
            .scales()
            .into_iter()
            .map(|s| Ok((s, tch_logits(net, &x, s)?)))
            .collect::<Result<_>>()?;
        // The runtime's own kernels (the head lowering is then unused), and ORT alone on both lowerings.
        for (kernels, conv3d) in [
            (Kernels::Native, Conv3dLowering::AsConv2d),
            (Kernels::Onnx, Conv3dLowering::Native),
            (Kernels::Onnx, Conv3dLowering::AsConv2d),
        ] {
            let dir = root.join(format!("{name}-{kernels}-{conv3d}"));
            all_pass &= compare(net, conv3d, kernels, &dir, &occ, &expected, name)?;
        }
    }
    if !all_pass {
        anyhow::bail!("some scale missed the golden tolerance");
    }
    Ok(())
}

fn compare(
    net: &Net,
    conv3d: Conv3dLowering,
    kernels: Kernels,
    dir: &std::path::Path,
    occ: &ndarray::Array4<u8>,
    expected: &[(lmsc_runtime::grid::Scale, ndarray::Array5<f32>)],
    name: &str,
) -> Result<bool> {
    let opts = ExportOptions {
        lower: LowerOptions {
            conv3d,
            z_group: None,
        },
        ..Default::default()
    };
    export_net(net, &Provenance::default(), dir, &opts)?;
    let engine = Engine::open_with(
        dir,
        &EngineOptions {
            threads: Some(2),
            kernels,
            ..Default::default()
        },
    )?;
    let mut pass = true;
    for (scale, want) in expected {
        let c = engine.complete(occ.view(), *scale, Want::LOGITS)?;
        let got = c.logits.context("no logits")?;
        let a = Agreement::of(want.view(), got.view())?;
        pass &= a.passes();
        println!(
            "{name:<8} {kernels:<7} {conv3d:<10} {scale}: {a} {}",
            if a.passes() { "ok" } else { "FAIL" }
        );
    }
    Ok(pass)
}
