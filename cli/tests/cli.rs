//! End-to-end tests of the `lmsc-runtime` binary on tiny synthetic data and the real fixture.

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::velodyne::{write_point_labels, write_scan};
use lmsc_runtime::formats::voxel::{read_packed, write_labels_raw, write_packed};
use lmsc_runtime::grid::GridDims;
use std::path::Path;
use std::process::{Command, Output};

const TINY: GridDims = GridDims::new(16, 16, 8);

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args(args)
        .output()
        .expect("run lmsc-runtime")
}

fn ok(args: &[&str]) -> String {
    let out = run(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn voxelize_tiny_scan_with_and_without_labels() {
    let dir = tempfile::tempdir().unwrap();
    // The 16x16x8 grid from GRID_ORIGIN spans x 0..3.2, y -25.6..-22.4, z -2..-0.4.
    let pts = [
        [0.1f32, -25.5, -1.9, 0.0], // voxel (0, 0, 0), label 0 -> empty with labels
        [3.1, -22.5, -0.5, 0.0],    // voxel (15, 15, 7), car
        [30.0, 0.0, 0.0, 0.0],      // outside the grid
    ];
    let scan = dir.path().join("s.bin");
    let labels = dir.path().join("s.label");
    write_scan(&scan, &pts).unwrap();
    write_point_labels(&labels, &[0, 10, 10]).unwrap();
    let g1 = dir.path().join("l.bin");
    let g2 = dir.path().join("p.bin");
    let out = ok(&[
        "voxelize",
        "--input",
        s(&scan),
        "--out",
        s(&g1),
        "--labels",
        s(&labels),
        "--grid",
        "16x16x8",
    ]);
    assert!(out.contains("1 occupied"), "{out}");
    ok(&[
        "voxelize",
        "--input",
        s(&scan),
        "--out",
        s(&g2),
        "--grid",
        "16x16x8",
    ]);
    let (l, p) = (
        read_packed(&g1, TINY).unwrap(),
        read_packed(&g2, TINY).unwrap(),
    );
    assert_eq!((l[0], l[TINY.len() - 1]), (0, 1));
    assert_eq!((p[0], p[TINY.len() - 1]), (1, 1));
    assert_eq!(p.iter().map(|&v| v as usize).sum::<usize>(), 2);
    // Label count must match the scan.
    write_point_labels(&labels, &[0, 10]).unwrap();
    let bad = run(&[
        "voxelize",
        "--input",
        s(&scan),
        "--out",
        s(&g1),
        "--labels",
        s(&labels),
        "--grid",
        "16x16x8",
    ]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.starts_with("error: ") && err.contains("s.label"),
        "{err}"
    );
}

#[test]
fn voxelize_real_scan_reproduces_the_v10_file_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let scan = common::fixture_file(dir.path(), "000000.bin");
    let labels = common::fixture_file(dir.path(), "000000.label");
    let official = common::fixture_bytes("000000.voxels.bin");
    let out = dir.path().join("out.bin");
    ok(&[
        "voxelize",
        "--input",
        s(&scan),
        "--labels",
        s(&labels),
        "--out",
        s(&out),
        "--release",
        "v1.0",
    ]);
    assert!(
        std::fs::read(&out).unwrap() == official,
        "CLI output differs from the official v1.0 file"
    );
}

/// Writes one frame: raw 1:1 truth, its invalid mask, and a prediction file under `pred_name`.
fn write_frame(
    root: &Path,
    stem: &str,
    gt: &[u16],
    invalid: &[u8],
    pred: Option<(&str, &[u16], GridDims)>,
) {
    let vox = root.join("data/sequences/08/voxels");
    let preds = root.join("pred/sequences/08/predictions");
    std::fs::create_dir_all(&vox).unwrap();
    std::fs::create_dir_all(&preds).unwrap();
    write_labels_raw(&vox.join(format!("{stem}.label")), gt, TINY).unwrap();
    write_packed(&vox.join(format!("{stem}.invalid")), invalid, TINY).unwrap();
    if let Some((name, p, dims)) = pred {
        write_labels_raw(&preds.join(name), p, dims).unwrap();
    }
}

fn eval_json(root: &Path, extra: &[&str]) -> serde_json::Value {
    let data = root.join("data");
    let pred = root.join("pred");
    let mut args = vec![
        "eval",
        "--data",
        s(&data),
        "--predictions",
        s(&pred),
        "--json",
        "--grid",
        "16x16x8",
    ];
    args.extend_from_slice(extra);
    let out = ok(&args);
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

fn near(v: &serde_json::Value, want: f64) {
    let got = v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"));
    assert!((got - want).abs() < 1e-6, "got {got}, want {want}");
}

#[test]
fn eval_json_matches_hand_computed_scores() {
    let dir = tempfile::tempdir().unwrap();
    let n = TINY.len();
    let mut gt = vec![0u16; n];
    let mut invalid = vec![0u8; n];
    let mut pred = vec![0u16; n];
    gt[0..10].fill(10); // car
    gt[10..20].fill(40); // road
    gt[20] = 52; // other-structure -> ignore
    invalid[30..40].fill(1);
    invalid[5] = 1; // one car voxel invalid
    pred[0..8].fill(10);
    pred[8..10].fill(40); // car predicted as road
    pred[10..20].fill(40);
    pred[20] = 10; // on an ignored voxel: not scored
    pred[30..35].fill(10); // on invalid voxels: not scored
    pred[100..104].fill(40); // false positives
    write_frame(
        dir.path(),
        "000000",
        &gt,
        &invalid,
        Some(("000000.label", &pred, TINY)),
    );
    // A second, all-empty frame only adds true negatives.
    let zeros16 = vec![0u16; n];
    write_frame(
        dir.path(),
        "000005",
        &zeros16,
        &vec![0u8; n],
        Some(("000005.label", &zeros16, TINY)),
    );

    let j = eval_json(dir.path(), &[]);
    // car: tp 7, fn 2 (voxels 8, 9), fp 0. road: tp 10, fp 2 + 4.
    near(&j["per_class"]["car"], 7.0 / 9.0);
    near(&j["per_class"]["road"], 10.0 / 16.0);
    near(&j["per_class"]["traffic-sign"], 0.0);
    near(&j["miou"], (7.0 / 9.0 + 10.0 / 16.0) / 19.0);
    // Completion: tp 19 (class mismatches count), fp 4, fn 0.
    near(&j["iou_completion"], 19.0 / 23.0);
    near(&j["precision"], 19.0 / 23.0);
    near(&j["recall"], 1.0);
    assert_eq!(j["per_class"].as_object().unwrap().len(), 19);
    assert!(j.get("per_class").unwrap().get("empty").is_none());

    // The table mode prints the same scores.
    let data = dir.path().join("data");
    let pred_root = dir.path().join("pred");
    let table = ok(&[
        "eval",
        "--data",
        s(&data),
        "--predictions",
        s(&pred_root),
        "--grid",
        "16x16x8",
    ]);
    assert!(
        table.contains("2 frames") && table.contains("road") && table.contains("62.50"),
        "{table}"
    );
}

#[test]
fn eval_lower_scale_pools_or_uses_precomputed_files() {
    let dir = tempfile::tempdir().unwrap();
    let n = TINY.len();
    let coarse = GridDims::new(8, 8, 4);
    let mut gt = vec![0u16; n];
    let mut invalid = vec![0u8; n];
    gt[TINY.index(0, 0, 0)] = 10; // block (0,0,0): car and road tie -> car
    gt[TINY.index(1, 1, 1)] = 40;
    gt[TINY.index(2, 0, 0)] = 40; // block (1,0,0): road
    for x in 0..2 {
        for y in 2..4 {
            for z in 0..2 {
                invalid[TINY.index(x, y, z)] = 1; // block (0,1,0) all invalid -> ignore
            }
        }
    }
    let mut pred = vec![0u16; coarse.len()];
    pred[coarse.index(0, 0, 0)] = 10;
    pred[coarse.index(1, 0, 0)] = 10; // road predicted as car
    pred[coarse.index(0, 1, 0)] = 40; // ignored block
    write_frame(
        dir.path(),
        "000000",
        &gt,
        &invalid,
        Some(("000000.label_1_2", &pred, coarse)),
    );
    let j = eval_json(dir.path(), &["--scale", "1_2"]);
    near(&j["per_class"]["car"], 0.5);
    near(&j["per_class"]["road"], 0.0);
    near(&j["iou_completion"], 1.0);
    near(&j["miou"], 0.5 / 19.0);

    // Precomputed LMSCNet coarse truth takes precedence: mark block (1,0,0) as car there.
    let vox = dir.path().join("data/sequences/08/voxels");
    let mut coarse_gt = vec![0u16; coarse.len()];
    coarse_gt[coarse.index(0, 0, 0)] = 1;
    coarse_gt[coarse.index(1, 0, 0)] = 1;
    coarse_gt[coarse.index(0, 1, 0)] = 255;
    write_labels_raw(&vox.join("000000.label_1_2"), &coarse_gt, coarse).unwrap();
    let j = eval_json(dir.path(), &["--scale", "1_2"]);
    near(&j["per_class"]["car"], 1.0);
    // A raw-id file posing as a coarse label file is rejected.
    coarse_gt[3] = 40;
    write_labels_raw(&vox.join("000000.label_1_2"), &coarse_gt, coarse).unwrap();
    let data = dir.path().join("data");
    let pred_root = dir.path().join("pred");
    let out = run(&[
        "eval",
        "--data",
        s(&data),
        "--predictions",
        s(&pred_root),
        "--grid",
        "16x16x8",
        "--scale",
        "1_2",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("000000.label_1_2"));
}

#[test]
fn eval_bad_inputs_fail_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let n = TINY.len();
    let gt = vec![0u16; n];
    write_frame(dir.path(), "000000", &gt, &vec![0u8; n], None);
    let data = dir.path().join("data");
    let pred = dir.path().join("pred");
    let args = [
        "eval",
        "--data",
        s(&data),
        "--predictions",
        s(&pred),
        "--grid",
        "16x16x8",
    ];
    let out = run(&args);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("error: missing prediction") && err.contains("predictions/000000.label"),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");

    // A predicted raw id that maps to ignore (52) on a scored voxel is an error naming the file.
    let mut p = vec![0u16; n];
    p[7] = 52;
    write_labels_raw(
        &pred.join("sequences/08/predictions/000000.label"),
        &p,
        TINY,
    )
    .unwrap();
    let out = run(&args);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("000000.label") && err.contains("raw ids"),
        "{err}"
    );

    // Wrong-size prediction: names the file and the sizes.
    write_labels_raw(
        &pred.join("sequences/08/predictions/000000.label"),
        &[0u16; 512],
        GridDims::new(8, 8, 8),
    )
    .unwrap();
    let err = String::from_utf8_lossy(&run(&args).stderr).to_string();
    assert!(
        err.contains("expected 4096 bytes for a 16x16x8 grid, found 1024"),
        "{err}"
    );
}
