//! `.pcd` input through the CLI: `voxelize` and the run mode give for a real scan's `.pcd` what they
//! give for its `.bin`.

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::velodyne::read_scan;
use std::path::Path;
use std::process::Command;

fn lmsc(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args(args)
        .output()
        .expect("run lmsc-runtime");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "lmsc-runtime {args:?} failed:\n{text}");
    text
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_pcd_scan_runs_like_its_bin() {
    let dir = tempfile::tempdir().unwrap();
    let bin = common::fixture_file(dir.path(), "000005.bin");
    let scan = read_scan(&bin).unwrap();
    let mut pcd = format!(
        "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\n\
         HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n",
        n = scan.len()
    )
    .into_bytes();
    pcd.extend_from_slice(&std::fs::read(&bin).unwrap());
    let pcd_path = dir.path().join("000005.pcd");
    std::fs::write(&pcd_path, pcd).unwrap();

    let (a, b) = (dir.path().join("a.bin"), dir.path().join("b.bin"));
    lmsc(&["voxelize", "--input", s(&bin), "--output", s(&a)]);
    let said = lmsc(&["voxelize", "--input", s(&pcd_path), "--output", s(&b)]);
    assert!(said.contains(&format!("{} points", scan.len())), "{said}");
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());

    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let (out_bin, out_pcd) = (dir.path().join("ob"), dir.path().join("op"));
    for (input, out) in [(&bin, &out_bin), (&pcd_path, &out_pcd)] {
        lmsc(&[
            "--models",
            s(&models),
            "--scale",
            "1_8",
            "--threads",
            "2",
            "--input",
            s(input),
            "--output",
            s(out),
            "--quiet",
        ]);
    }
    let labels = |d: &Path| std::fs::read(d.join("000005_1_8.label")).unwrap();
    let got = labels(&out_pcd);
    assert_eq!(got.len(), 32 * 32 * 4 * 2);
    assert_eq!(got, labels(&out_bin));
}
