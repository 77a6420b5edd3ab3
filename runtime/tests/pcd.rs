//! `.pcd` files of a real scan in all three PCL encodings read back to exactly the scan's points, so
//! they voxelize to the `.bin` path's grid.

mod common;

use lmsc_runtime::formats::pcd::read_pcd;
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::voxelize;
use pcd_rs::{DataKind, DynRecord, Field, Schema, ValueKind, WriterInit};
use std::fmt::Write as _;

fn header(n: usize, data: &str, fields: &str, sizes: &str, types: &str, counts: &str) -> String {
    format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\n\
         TYPE {types}\nCOUNT {counts}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )
}

#[test]
fn a_real_scan_in_every_pcd_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let scan = read_scan(&common::fixture_file(dir.path(), "000000.bin")).unwrap();
    let n = scan.len();
    let want = voxelize(&scan, None, GridDims::SEMANTIC_KITTI).unwrap();

    // ASCII, intensity as a float (Rust's shortest round-trip formatting), a ring column after it.
    let mut ascii = header(
        n,
        "ascii",
        "x y z intensity ring",
        "4 4 4 4 2",
        "F F F F U",
        "1 1 1 1 1",
    );
    for (i, p) in scan.iter().enumerate() {
        writeln!(ascii, "{} {} {} {} {}", p[0], p[1], p[2], p[3], i % 64).unwrap();
    }
    // Binary, with a 4-byte padding field "_" and float64 x/y/z.
    let mut binary = header(
        n,
        "binary",
        "x y z _ intensity",
        "8 8 8 1 4",
        "F F F U F",
        "1 1 1 4 1",
    )
    .into_bytes();
    for p in &scan {
        for v in &p[..3] {
            binary.extend_from_slice(&(*v as f64).to_le_bytes());
        }
        binary.extend_from_slice(&[0xAB; 4]);
        binary.extend_from_slice(&p[3].to_le_bytes());
    }
    let ascii_path = dir.path().join("a.pcd");
    let binary_path = dir.path().join("b.pcd");
    let comp_path = dir.path().join("c.pcd");
    std::fs::write(&ascii_path, ascii).unwrap();
    std::fs::write(&binary_path, binary).unwrap();
    // binary_compressed (LZF, column-major) through pcd-rs's writer.
    let schema = Schema::from_iter([
        ("x", ValueKind::F32, 1),
        ("y", ValueKind::F32, 1),
        ("z", ValueKind::F32, 1),
        ("intensity", ValueKind::F32, 1),
    ]);
    let mut w = WriterInit {
        width: n as u64,
        height: 1,
        viewpoint: Default::default(),
        data_kind: DataKind::BinaryCompressed,
        schema: Some(schema),
        version: None,
    }
    .create(&comp_path)
    .unwrap();
    for p in &scan {
        w.push(&DynRecord(p.iter().map(|&v| Field::F32(vec![v])).collect()))
            .unwrap();
    }
    w.finish().unwrap();

    for path in [&ascii_path, &binary_path, &comp_path] {
        let got = read_pcd(path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
        assert_eq!(got.len(), n, "{}", path.display());
        let same = got
            .iter()
            .zip(&scan)
            .all(|(a, b)| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()));
        assert!(same, "{}: points differ from the scan", path.display());
        let v = voxelize(&got, None, GridDims::SEMANTIC_KITTI).unwrap();
        assert_eq!(v.grid, want.grid, "{}", path.display());
    }
    let size = std::fs::metadata(&comp_path).unwrap().len();
    assert!(
        size < (n * 16) as u64,
        "binary_compressed is {size} bytes: not compressed?"
    );
}
