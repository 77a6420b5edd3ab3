//! The shared-data group: real scans of every sequence in ../shared/data/semantickitti-mini (never 08)
//! through lmsc_ros2_node from a Cyclone DDS publisher, each output checked against the Rust engine.
//! `scripts/test.sh` runs it with `-- --ignored` when ../shared is there; then a missing file fails.

mod common;

use common::*;
use lmsc_runtime::grid::Scale;
use serde_json::json;
use std::path::PathBuf;
use std::process::Command;

fn shared() -> PathBuf {
    let base = std::env::var_os("LMSC_SHARED")
        .map(PathBuf::from)
        .map(|p| if p.is_absolute() { p } else { root().join(p) })
        .unwrap_or_else(|| root().join("../shared"));
    base.join("data/semantickitti-mini/sequences")
}

/// A scan of the mini set: plain in sequence 00, xz elsewhere (read with Python's lzma).
fn scan(seq: &str, frame: &str) -> Vec<u8> {
    let dir = shared().join(seq).join("velodyne");
    let plain = dir.join(format!("{frame}.bin"));
    if plain.exists() {
        return std::fs::read(&plain).unwrap();
    }
    let xz = dir.join(format!("{frame}.bin.xz"));
    assert!(
        xz.exists(),
        "{} and {} are both missing",
        plain.display(),
        xz.display()
    );
    let out = Command::new(python())
        .args([
            "-c",
            "import lzma, sys; sys.stdout.buffer.write(lzma.open(sys.argv[1]).read())",
        ])
        .arg(&xz)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}: {}",
        xz.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

#[test]
#[ignore = "shared-data group: real SemanticKITTI scans of ten sequences through the node over Cyclone DDS"]
fn real_scans_of_every_shared_sequence_come_back_as_the_engines_voxels() {
    let _one = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mut steps = Vec::new();
    let frames = [
        ("00", "000003"),
        ("00", "000009"),
        ("01", "000000"),
        ("02", "000004"),
        ("03", "000000"),
        ("04", "000007"),
        ("05", "000000"),
        ("06", "000002"),
        ("07", "000000"),
        ("09", "000005"),
        ("10", "000000"),
    ];
    for (k, (seq, frame)) in frames.iter().enumerate() {
        let s = scan(seq, frame);
        let r = reference(&s, Scale::S1_8, None);
        let name = format!("{seq}_{frame}");
        steps.push(json!({
            "op": "scan", "name": format!("sequence {seq} scan {frame}"),
            "scan": write(d, &format!("{name}.bin"), &s),
            "layout": if k % 2 == 0 { "organized_f32" } else { "f64" },
            "reliable": k % 3 == 0, "stamp": [1000 + k as i64, 0],
            "expect": write(d, &format!("{name}.ref"), &r), "voxel_size": 1.6,
            "status": {"scale": 8, "pose": "kitti", "seq": k + 1},
        }));
    }
    steps.push(json!({"op": "sigint", "within_s": 1.0}));
    let plan = json!({
        "node": [node_bin(), "--ros-args", "-p", format!("models_dir:={}", root().join("models").display()),
                 "-p", "scale:=8"],
        "node_log": d.join("node.log"),
        "input": "rt/input",
        "node_fqn": "/lmsc_node",
        "steps": steps,
    });
    let out = run_peer(d, &plan);
    assert_eq!(out.matches("== reference").count(), frames.len(), "{out}");
}
