//! The `.pcd` reader fed arbitrary bytes and mutated valid files (ASCII, binary, binary_compressed):
//! `Ok` with points that agree with the header, or an explained `Err`; never a panic or an allocation
//! above the guard's limit (`pcd-rs` alone sizes buffers from the header).

#[path = "common/hostile.rs"]
mod hostile;

use hostile::{cases, hostile_bytes, runner, Tally};
use lmsc_runtime::formats::pcd::read_pcd;
use pcd_rs::{DataKind, DynRecord, Field, Schema, ValueKind, WriterInit};

fn header(n: usize, data: &str) -> String {
    format!(
        "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\n\
         HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )
}

#[test]
fn hostile_pcd_files() {
    let pts: Vec<[f32; 4]> = (0..12)
        .map(|i| [i as f32 * 1.5, 2.0 - i as f32, 0.25, 0.5])
        .collect();
    let mut ascii = header(pts.len(), "ascii");
    for p in &pts {
        ascii += &format!("{} {} {} {}\n", p[0], p[1], p[2], p[3]);
    }
    let mut binary = header(pts.len(), "binary").into_bytes();
    for p in &pts {
        for v in p {
            binary.extend_from_slice(&v.to_le_bytes());
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let comp_path = dir.path().join("c.pcd");
    let schema = Schema::from_iter(["x", "y", "z", "intensity"].map(|n| (n, ValueKind::F32, 1u64)));
    let mut w = WriterInit {
        width: pts.len() as u64,
        height: 1,
        viewpoint: Default::default(),
        data_kind: DataKind::BinaryCompressed,
        schema: Some(schema),
        version: None,
    }
    .create(&comp_path)
    .unwrap();
    for p in &pts {
        w.push(&DynRecord(p.iter().map(|&v| Field::F32(vec![v])).collect()))
            .unwrap();
    }
    w.finish().unwrap();
    let valid = vec![
        ascii.into_bytes(),
        binary,
        std::fs::read(&comp_path).unwrap(),
    ];
    for v in &valid {
        std::fs::write(dir.path().join("v.pcd"), v).unwrap();
        assert_eq!(read_pcd(&dir.path().join("v.pcd")).unwrap(), pts);
    }

    let path = dir.path().join("case.pcd");
    let n = cases(3000);
    let tally = Tally::default();
    runner(n)
        .run(&hostile_bytes(valid, 400), |bytes| {
            hostile::write_case(&path, &bytes);
            let r = read_pcd(&path);
            tally.record(&r)?;
            if let Ok(points) = &r {
                proptest::prop_assert!(points.len() <= bytes.len(), "more points than bytes");
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("pcd: {e}"));
    tally.report("pcd (read_pcd)", n);
}
