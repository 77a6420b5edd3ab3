//! Every exported graph passes `onnx.checker.check_model(full_check=True)` and the graph-contract checks
//! of scripts/check_onnx.py (which also runs it in Python onnxruntime), for both Conv3d lowerings and
//! both variants; and the script does fail on a directory whose manifest does not match its graphs.

use lmsc_runtime::grid::GridDims;
use lmsc_tests::random_net;
use lmsc_trainer::export::{export_net, Conv3dLowering, ExportOptions, LowerOptions, Provenance};
use lmsc_trainer::model::Variant;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn check_onnx(dirs: &[&Path]) -> Output {
    let python = std::env::var_os("LMSC_PYTHON").expect(
        "LMSC_PYTHON is not set: run through cargo (.cargo/config.toml sets it) after scripts/setup.sh",
    );
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/check_onnx.py");
    Command::new(python)
        .arg(script)
        .args(dirs)
        .args(["--threads", "1"])
        .output()
        .expect("running scripts/check_onnx.py")
}

#[test]
fn exported_graphs_pass_the_onnx_checker_and_the_contract() {
    let grid = GridDims::new(32, 16, 8);
    let root = tempfile::tempdir().unwrap();
    let mut dirs = Vec::new();
    let mut expected_ok = 0;
    for variant in [Variant::Multiscale, Variant::SingleScale] {
        let net = random_net(grid, variant, 9).unwrap();
        for conv3d in [Conv3dLowering::Native, Conv3dLowering::AsConv2d] {
            let dir = root.path().join(format!("{variant:?}-{conv3d}"));
            let opts = ExportOptions {
                lower: LowerOptions {
                    conv3d,
                    z_group: None,
                },
                ..Default::default()
            };
            let m = export_net(&net, &Provenance::default(), &dir, &opts).unwrap();
            expected_ok += m.graphs.len() + 1;
            dirs.push(dir);
        }
    }
    let paths: Vec<&Path> = dirs.iter().map(PathBuf::as_path).collect();
    let o = check_onnx(&paths);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(out.matches("ok   ").count(), expected_ok, "{out}");
}

#[test]
fn the_checker_fails_on_a_stale_manifest() {
    let net = random_net(GridDims::new(16, 16, 8), Variant::SingleScale, 4).unwrap();
    let dir = tempfile::tempdir().unwrap();
    export_net(
        &net,
        &Provenance::default(),
        dir.path(),
        &ExportOptions::default(),
    )
    .unwrap();
    let path = dir.path().join("manifest.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut m: serde_json::Value = serde_json::from_str(&text).unwrap();
    m["graphs"][0]["sha256"] = "0".repeat(64).into();
    std::fs::write(&path, m.to_string()).unwrap();
    let o = check_onnx(&[dir.path()]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(!o.status.success() && out.contains("sha256"), "{out}");
}
