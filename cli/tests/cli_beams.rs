//! `lmsc-runtime voxelize --layers`: the real fixture scan (SemanticKITTI 00/000000) cut to fewer
//! layers the LMSCNet paper's way (issue 42).

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args(args)
        .output()
        .expect("run lmsc-runtime")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Voxelizes the fixture scan with its labels at `layers` (all without); returns the grid's bytes and
/// stdout.
fn voxelize(dir: &Path, layers: Option<&str>) -> (Vec<u8>, String) {
    let scan = dir.join("000000.bin");
    if !scan.is_file() {
        common::fixture_file(dir, "000000.bin");
        common::fixture_file(dir, "000000.label");
    }
    let out = dir.join(format!("out_{}.bin", layers.unwrap_or("all")));
    let mut args = vec![
        "voxelize",
        "--input",
        s(&scan),
        "--out",
        s(&out),
        "--release",
        "v1.0",
    ];
    let labels = dir.join("000000.label");
    args.extend(["--labels", s(&labels)]);
    if let Some(l) = layers {
        args.extend(["--layers", l]);
    }
    let o = run(&args);
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    (
        std::fs::read(&out).unwrap(),
        String::from_utf8(o.stdout).unwrap(),
    )
}

fn occupied(stdout: &str) -> usize {
    let at = stdout.find(" occupied voxels").expect(stdout);
    let head = &stdout[..at];
    head[head.rfind(' ').unwrap() + 1..].parse().unwrap()
}

#[test]
fn fewer_layers_fewer_voxels_and_64_is_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let (all, all_out) = voxelize(dir.path(), None);
    // All 64 layers: the very bytes of the official input file, as without --layers.
    assert!(all == common::fixture_bytes("000000.voxels.bin"));
    let (same, out64) = voxelize(dir.path(), Some("64"));
    assert!(same == all, "--layers 64 changed the grid");
    assert!(out64.contains("kept 64 of 64 layers"), "{out64}");
    let mut last = occupied(&all_out);
    for (layers, stride) in [("32", 2), ("16", 4), ("8", 8)] {
        let (grid, out) = voxelize(dir.path(), Some(layers));
        let n = occupied(&out);
        println!("{layers} layers: {n} occupied voxels; {}", out.trim());
        assert!(
            n < last,
            "{layers} layers: {n} voxels, not fewer than {last}"
        );
        assert!(
            out.contains(&format!("kept {layers} of 64 layers (rings 0, {stride}, ")),
            "{out}"
        );
        // A subset of the full grid's voxels (fewer points never add one; majority votes may drop).
        let extra = grid
            .iter()
            .zip(&all)
            .map(|(&g, &a)| (g & !a).count_ones())
            .sum::<u32>();
        assert!(
            extra < 50,
            "{layers} layers: {extra} voxels the full scan leaves empty"
        );
        last = n;
    }
}

#[test]
fn layer_counts_that_do_not_divide_64_fail_clearly() {
    let dir = tempfile::tempdir().unwrap();
    common::fixture_file(dir.path(), "000000.bin");
    for bad in ["12", "0", "128"] {
        let o = run(&[
            "voxelize",
            "--input",
            s(&dir.path().join("000000.bin")),
            "--out",
            s(&dir.path().join("x.bin")),
            "--layers",
            bad,
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "--layers {bad} succeeded");
        assert!(
            err.contains("64-ring scan") && err.contains("must divide"),
            "--layers {bad}: {err}"
        );
        assert!(!dir.path().join("x.bin").exists());
    }
}
