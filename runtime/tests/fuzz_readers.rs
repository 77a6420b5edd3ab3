//! Every reader of outside data, fed arbitrary bytes and mutated valid files through real temp files: each
//! input must give `Ok` with a result that agrees with the file, or an explained `Err`; never a panic (the
//! runner catches and shrinks one) and never one allocation above the guard's limit (the binary aborts).
//!
//! `cargo test -p lmsc-runtime --test fuzz_readers -- --nocapture` prints the figures per target;
//! `LMSC_FUZZ_CASES=50000 LMSC_FUZZ_SEED=7` runs longer or elsewhere.

#[path = "common/hostile.rs"]
mod hostile;

use hostile::{cases, hostile_bytes, hostile_text, runner, Tally};
use lmsc_runtime::engine::Manifest;
use lmsc_runtime::formats::npy::{read_npy, read_npy_vec, write_npy, NpyElem};
use lmsc_runtime::formats::poses::{read_calib, read_poses, write_calib, write_poses, Calib};
use lmsc_runtime::formats::velodyne::{
    read_point_labels, read_scan, write_point_labels, write_scan,
};
use lmsc_runtime::formats::voxel::{
    pack_bits, read_labels_raw, read_labels_remapped, read_occupancy, read_packed,
    write_labels_raw, Release,
};
use lmsc_runtime::grid::{GridDims, IGNORE_LABEL, NUM_CLASSES};
use lmsc_runtime::voxelize::voxelize;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use std::path::{Path, PathBuf};

const DIMS: GridDims = GridDims::new(8, 8, 8);

/// Runs `cases` hostile inputs from `strategy` through `read` (on a file at `name` in a fresh temp dir),
/// counting outcomes; `check` validates every accepted result against the bytes it came from.
fn fuzz_file<T>(
    target: &str,
    cases: u32,
    name: &str,
    strategy: &impl Strategy<Value = Vec<u8>>,
    read: impl Fn(&Path) -> lmsc_runtime::Result<T>,
    check: impl Fn(&[u8], &T) -> Result<(), TestCaseError>,
) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    let tally = Tally::default();
    runner(cases)
        .run(strategy, |bytes| {
            hostile::write_case(&path, &bytes);
            let r = read(&path);
            tally.record(&r)?;
            if let Ok(v) = &r {
                check(&bytes, v)?;
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{target}: {e}"));
    tally.report(target, cases);
}

fn written(f: impl FnOnce(&Path)) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("valid");
    f(&p);
    std::fs::read(&p).unwrap()
}

fn le_u16(bytes: &[u8]) -> Vec<u16> {
    bytes
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect()
}

#[test]
fn packed_grids() {
    let n = DIMS.len() / 8;
    let valid = vec![vec![0u8; n], vec![0xff; n], (0..n as u8).collect()];
    let strategy = hostile_bytes(valid, 3 * n);
    let cases = cases(4000);
    fuzz_file(
        "voxel .bin/.invalid (read_packed)",
        cases,
        "000000.bin",
        &strategy,
        |p| read_packed(p, DIMS),
        |bytes, grid| {
            prop_assert_eq!(bytes.len(), n);
            prop_assert_eq!(pack_bits(grid), bytes.to_vec());
            Ok(())
        },
    );
    for release in [Release::V1_0, Release::V1_1] {
        fuzz_file(
            &format!("voxel occupancy {release} (read_occupancy)"),
            cases / 2,
            "000000.bin",
            &strategy,
            |p| read_occupancy(p, DIMS, release),
            |bytes, grid| {
                prop_assert_eq!(bytes.len(), n);
                prop_assert_eq!(grid.len(), DIMS.len());
                prop_assert!(grid.iter().all(|&v| v <= 1));
                Ok(())
            },
        );
    }
}

#[test]
fn label_grids() {
    let dims = DIMS;
    let raw: Vec<u16> = (0..dims.len())
        .map(|i| [0, 10, 40, 252, 0xffff][i % 5])
        .collect();
    let remapped: Vec<u16> = (0..dims.len())
        .map(|i| if i % 7 == 0 { 255 } else { (i % 20) as u16 })
        .collect();
    let valid = vec![
        written(|p| write_labels_raw(p, &raw, dims).unwrap()),
        written(|p| write_labels_raw(p, &remapped, dims).unwrap()),
    ];
    let strategy = hostile_bytes(valid, 3 * dims.len());
    fuzz_file(
        "voxel .label (read_labels_raw)",
        cases(4000),
        "000000.label",
        &strategy,
        |p| read_labels_raw(p, dims),
        |bytes, labels| {
            prop_assert_eq!(bytes.len(), 2 * dims.len());
            prop_assert_eq!(labels, &le_u16(bytes));
            Ok(())
        },
    );
    fuzz_file(
        "voxel .label_1_X (read_labels_remapped)",
        cases(4000),
        "000000.label_1_2",
        &strategy,
        |p| read_labels_remapped(p, dims),
        |bytes, labels| {
            prop_assert_eq!(bytes.len(), 2 * dims.len());
            prop_assert!(labels
                .iter()
                .all(|&l| (l as usize) < NUM_CLASSES || l == IGNORE_LABEL));
            Ok(())
        },
    );
}

#[test]
fn velodyne_scans_then_voxelized() {
    let pts: Vec<[f32; 4]> = vec![
        [10.0, 1.0, -1.0, 0.5],
        [5.0, -3.0, 0.2, 0.1],
        [30.0, 20.0, 1.0, 0.9],
        [1.0, 0.0, 0.0, 0.0],
        [69.0, 0.0, 0.0, 0.3],
    ];
    let valid = vec![written(|p| write_scan(p, &pts).unwrap())];
    let dims = GridDims::SEMANTIC_KITTI;
    fuzz_file(
        "velodyne .bin (read_scan + voxelize)",
        cases(4000),
        "000000.bin",
        &hostile_bytes(valid, 400),
        |p| {
            let scan = read_scan(p)?;
            let labels: Vec<u32> = (0..scan.len() as u32)
                .map(|i| i.wrapping_mul(40503))
                .collect();
            let plain = voxelize(&scan, None, dims)?;
            let labelled = voxelize(&scan, Some(&labels), dims)?;
            Ok((scan, plain, labelled))
        },
        |bytes, (scan, plain, labelled)| {
            prop_assert_eq!(bytes.len() % 16, 0);
            prop_assert_eq!(scan.len(), bytes.len() / 16);
            for v in [plain, labelled] {
                let s = v.stats;
                prop_assert_eq!(s.points, scan.len());
                prop_assert_eq!(
                    s.kept
                        + s.dropped_non_finite
                        + s.dropped_range
                        + s.dropped_ego_car
                        + s.dropped_outside_grid,
                    s.points
                );
                prop_assert_eq!(v.grid.len(), dims.len());
                let ones = v.grid.iter().filter(|&&x| x == 1).count();
                prop_assert_eq!(
                    ones + v.grid.iter().filter(|&&x| x == 0).count(),
                    dims.len()
                );
                prop_assert_eq!(ones, s.occupied);
                prop_assert!(s.occupied <= s.kept);
            }
            Ok(())
        },
    );
}

#[test]
fn per_point_labels() {
    let labels: Vec<u32> = (0..12).map(|i| (i << 16) | (i * 10)).collect();
    let valid = vec![written(|p| write_point_labels(p, &labels).unwrap())];
    let strategy = (hostile_bytes(valid, 200), 0usize..40);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("000000.label");
    let tally = Tally::default();
    let cases = cases(4000);
    runner(cases)
        .run(&strategy, |(bytes, points)| {
            hostile::write_case(&path, &bytes);
            let r = read_point_labels(&path, points);
            tally.record(&r)?;
            if let Ok(l) = r {
                prop_assert_eq!(bytes.len(), 4 * points);
                prop_assert_eq!(l.len(), points);
            }
            Ok(())
        })
        .unwrap();
    tally.report("velodyne labels (read_point_labels)", cases);
}

fn identity_line(t: [f64; 3]) -> String {
    format!("1 0 0 {} 0 1 0 {} 0 0 1 {}", t[0], t[1], t[2])
}

#[test]
fn poses_text() {
    let valid = vec![
        identity_line([0.0, 0.0, 0.0]),
        format!(
            "{}\n{}\n",
            identity_line([1.5, -2.0, 0.25]),
            identity_line([3.0, 1e-7, -4e3])
        ),
        written(|p| {
            write_poses(
                p,
                &[[
                    [0.1, 1.0 / 3.0, -7e-12, 4.0],
                    [0.0; 4],
                    [1.0; 4],
                    [0.0, 0.0, 0.0, 1.0],
                ]],
            )
            .unwrap()
        })
        .into_iter()
        .map(char::from)
        .collect(),
    ];
    let text = hostile_text(valid).prop_map(String::into_bytes);
    let strategy = prop_oneof![4 => text, 1 => prop::collection::vec(any::<u8>(), 0..300)];
    fuzz_file(
        "poses.txt (read_poses)",
        cases(4000),
        "poses.txt",
        &strategy,
        read_poses,
        |bytes, poses| {
            let text = std::str::from_utf8(bytes).unwrap();
            let lines = text.lines().filter(|l| !l.trim().is_empty()).count();
            prop_assert_eq!(poses.len(), lines);
            for m in poses {
                prop_assert!(m.iter().flatten().all(|v| v.is_finite()));
                prop_assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
            }
            Ok(())
        },
    );
}

#[test]
fn calib_text() {
    let tr = "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 \
              -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 \
              9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01";
    let valid = vec![
        format!("P0: 7.18e+02 0 6.07e+02 0 0 7.18e+02 1.85e+02 0 0 0 1 0\n{tr}\n"),
        tr.to_string(),
        written(|p| {
            let mut m = [[0.0; 4]; 4];
            for (i, row) in m.iter_mut().enumerate() {
                row[i] = 1.0;
            }
            write_calib(p, &Calib { tr: m }).unwrap()
        })
        .into_iter()
        .map(char::from)
        .collect(),
    ];
    let text = hostile_text(valid).prop_map(String::into_bytes);
    let strategy = prop_oneof![4 => text, 1 => prop::collection::vec(any::<u8>(), 0..300)];
    fuzz_file(
        "calib.txt (read_calib)",
        cases(4000),
        "calib.txt",
        &strategy,
        read_calib,
        |_, c| {
            prop_assert!(c.tr.iter().flatten().all(|v| v.is_finite()));
            prop_assert_eq!(c.tr[3], [0.0, 0.0, 0.0, 1.0]);
            Ok(())
        },
    );
}

/// A `.npy` file with a hand-made header: any version, any declared header length, any dict text.
fn npy_with_header(version: (u8, u8), declared: Option<u32>, header: &str, data: &[u8]) -> Vec<u8> {
    let mut text = header.to_string();
    let pre = if version.0 == 1 { 10 } else { 12 };
    while !(pre + text.len() + 1).is_multiple_of(64) {
        text.push(' ');
    }
    text.push('\n');
    let mut out = b"\x93NUMPY".to_vec();
    out.extend_from_slice(&[version.0, version.1]);
    let len = declared.unwrap_or(text.len() as u32);
    if version.0 == 1 {
        out.extend_from_slice(&(len as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&len.to_le_bytes());
    }
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(data);
    out
}

fn npy_headers() -> impl Strategy<Value = Vec<u8>> {
    let dim = prop_oneof![
        4 => (0u64..5).prop_map(|d| d.to_string()),
        1 => Just((1u64 << 32).to_string()),
        1 => Just((1u64 << 62).to_string()),
        1 => Just(u64::MAX.to_string()),
        1 => Just("18446744073709551616".to_string()),
        1 => Just("-1".to_string()),
        1 => Just("3L".to_string()),
        1 => Just("(1, 2)".to_string()),
        1 => "\\PC{0,4}",
    ];
    let descr = prop_oneof![
        Just("|u1"),
        Just("<u1"),
        Just("<u2"),
        Just(">u2"),
        Just("<f4"),
        Just(">f4"),
        Just("<f8"),
        Just("|b1"),
        Just("O"),
        Just("<U4"),
        Just("V0"),
        Just("|S0"),
        Just("<i8"),
        Just("<u1 "),
    ];
    let fortran = prop_oneof![Just("False"), Just("True"), Just("0"), Just("'no'")];
    let version = prop_oneof![
        4 => Just((1u8, 0u8)),
        1 => Just((2, 0)),
        1 => Just((3, 0)),
        1 => any::<(u8, u8)>(),
    ];
    let declared = prop_oneof![
        6 => Just(None),
        1 => Just(Some(u32::MAX)),
        1 => Just(Some(u16::MAX as u32)),
        1 => any::<u32>().prop_map(Some),
    ];
    (
        version,
        declared,
        descr,
        fortran,
        prop::collection::vec(dim, 0..7),
        any::<bool>(),
        prop::collection::vec(any::<u8>(), 0..160),
    )
        .prop_map(|(v, declared, descr, fortran, shape, comma, data)| {
            let shape = match (shape.len(), comma) {
                (1, _) => format!("({},)", shape[0]),
                _ => format!("({})", shape.join(", ")),
            };
            let header = format!(
                "{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {shape}{}}}",
                if comma { ", " } else { "" }
            );
            npy_with_header(v, declared, &header, &data)
        })
}

fn fuzz_npy<T: NpyElem + PartialEq + std::fmt::Debug>(valid: Vec<Vec<u8>>, name: &str) {
    let strategy = prop_oneof![
        2 => hostile_bytes(valid, 300),
        1 => npy_headers(),
    ];
    fuzz_file(
        &format!("npy {name} (read_npy_vec)"),
        cases(3000),
        "grid.npy",
        &strategy,
        read_npy_vec::<T>,
        |bytes, (data, shape)| {
            prop_assert_eq!(data.len(), shape.iter().product::<usize>());
            prop_assert!(data.len() * std::mem::size_of::<T>() <= bytes.len());
            Ok(())
        },
    );
    fuzz_file(
        &format!("npy {name} (read_npy)"),
        cases(1000),
        "grid.npy",
        &strategy,
        read_npy::<T>,
        |bytes, a| {
            prop_assert!(a.len() * std::mem::size_of::<T>() <= bytes.len());
            Ok(())
        },
    );
}

#[test]
fn npy_u8() {
    let valid = vec![
        written(|p| write_npy::<u8>(p, &[0, 1, 1, 0, 1, 0, 0, 1], &[2, 2, 2]).unwrap()),
        written(|p| write_npy::<u8>(p, &[1; 6], &[1, 6]).unwrap()),
        written(|p| write_npy::<u8>(p, &[], &[0]).unwrap()),
    ];
    fuzz_npy::<u8>(valid, "uint8");
}

#[test]
fn npy_u16_and_f32() {
    let u16s = vec![written(|p| {
        write_npy::<u16>(p, &(0..24).collect::<Vec<_>>(), &[2, 3, 4]).unwrap()
    })];
    fuzz_npy::<u16>(u16s, "uint16");
    let f32s = vec![
        written(|p| write_npy::<f32>(p, &[0.5, f32::NAN, -1.0, f32::INFINITY], &[4]).unwrap()),
        written(|p| write_npy::<f32>(p, &[1.0; 6], &[3, 2]).unwrap()),
    ];
    fuzz_npy::<f32>(f32s, "float32");
}

fn contract_manifest() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/contract/manifest.json")
}

/// JSON values a hostile manifest may hold where a number, string or list is expected.
fn json_value() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("null".to_string()),
        Just("-1".to_string()),
        Just("1e400".to_string()),
        Just("18446744073709551616".to_string()),
        Just("[]".to_string()),
        Just("{}".to_string()),
        Just("[16, 16]".to_string()),
        Just("[4294967296, 4294967296, 4294967296]".to_string()),
        Just("\"1_9\"".to_string()),
        Just("\"../../etc/passwd\"".to_string()),
        Just("[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[".to_string()),
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        "\"\\PC{0,10}\"",
    ]
}

/// Replaces the value after a random `"key":` with a hostile JSON value.
fn manifest_texts() -> impl Strategy<Value = Vec<u8>> {
    let valid = std::fs::read_to_string(contract_manifest()).unwrap();
    let keys: Vec<usize> = valid.match_indices("\":").map(|(i, _)| i + 2).collect();
    let base = valid.clone();
    let edited = prop::collection::vec((prop::sample::select(keys), json_value()), 1..4).prop_map(
        move |edits| {
            let mut text = base.clone();
            // Apply from the back so earlier offsets stay valid.
            let mut edits = edits;
            edits.sort_by_key(|e| std::cmp::Reverse(e.0));
            edits.dedup_by_key(|e| e.0);
            for (at, v) in edits {
                let rest = &text[at..];
                let end = rest
                    .find([',', '\n', '}'])
                    .map(|e| at + e)
                    .unwrap_or(text.len());
                text.replace_range(at..end, &format!(" {v}"));
            }
            text.into_bytes()
        },
    );
    prop_oneof![
        3 => edited,
        2 => hostile_bytes(vec![valid.into_bytes()], 600),
    ]
}

#[test]
fn manifest_json() {
    let dir = tempfile::tempdir().unwrap();
    let tally = Tally::default();
    let cases = cases(4000);
    runner(cases)
        .run(&manifest_texts(), |bytes| {
            hostile::write_case(&dir.path().join("manifest.json"), &bytes);
            let r = Manifest::read(dir.path());
            tally.record(&r)?;
            if let Ok(m) = r {
                prop_assert_eq!(m.format, 1);
                prop_assert!(!m.graphs.is_empty());
            }
            Ok(())
        })
        .unwrap();
    tally.report("manifest.json (Manifest::read)", cases);
}

/// Regressions found by the targets above, kept as plain tests with the exact input.
mod regressions {
    use super::*;

    /// A 12-byte file whose v2 preamble declares a 4 GiB header: npyz allocated the whole header before
    /// reading it. Under the guard that allocation aborts the binary, so passing means it was never made.
    #[test]
    fn npy_header_length_beyond_the_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("h.npy");
        for version in [2u8, 3] {
            let mut bytes = b"\x93NUMPY".to_vec();
            bytes.extend_from_slice(&[version, 0]);
            bytes.extend_from_slice(&u32::MAX.to_le_bytes());
            std::fs::write(&p, &bytes).unwrap();
            let e = format!("{:#}", read_npy_vec::<u8>(&p).unwrap_err());
            assert!(e.contains("h.npy") && e.contains("header"), "{e}");
        }
    }

    /// A shape whose element count overflows u64: npyz multiplied the dimensions unchecked (a panic in
    /// debug builds, a wrapped count in release).
    #[test]
    fn npy_shape_that_overflows_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("o.npy");
        for shape in [
            "(4294967296, 4294967296, 16)",
            "(0, 18446744073709551615, 18446744073709551615)",
            "(18446744073709551615, 2)",
        ] {
            let header = format!("{{'descr': '|u1', 'fortran_order': False, 'shape': {shape}, }}");
            std::fs::write(&p, npy_with_header((1, 0), None, &header, &[0; 16])).unwrap();
            let e = format!("{:#}", read_npy_vec::<u8>(&p).unwrap_err());
            assert!(e.contains("o.npy") && e.contains("shape"), "{shape}: {e}");
        }
    }

    /// Deeply nested brackets in the header dict (40 KB of them): npyz's parser backtracks on them and
    /// was still busy after 8 minutes of CPU; now they are refused before it runs.
    #[test]
    fn npy_deeply_nested_header_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("n.npy");
        for (open, close) in [("(", ")"), ("[", "]"), ("{'a': ", "}")] {
            let depth = 20_000;
            let deep = format!("{}1{}", open.repeat(depth), close.repeat(depth));
            for header in [
                format!("{{'descr': '|u1', 'fortran_order': False, 'shape': {deep}, }}"),
                format!("{{'descr': {deep}, 'fortran_order': False, 'shape': (1,), }}"),
            ] {
                std::fs::write(&p, npy_with_header((1, 0), None, &header, &[0])).unwrap();
                let e = format!("{:#}", read_npy_vec::<u8>(&p).unwrap_err());
                assert!(e.contains("n.npy"), "{e}");
            }
        }
    }

    /// What real NumPy writes must still read: every supported dtype, 1-D with the trailing comma, 0-D,
    /// and a header padded with spaces.
    #[test]
    fn numpy_headers_still_read() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ok.npy");
        let cases: [(&str, &str, Vec<u8>, usize); 4] = [
            ("|u1", "(3,)", vec![1, 0, 1], 3),
            ("<u2", "(2, 1)", vec![1, 0, 2, 0], 2),
            ("<f4", "()", 1.5f32.to_le_bytes().to_vec(), 1),
            ("|u1", "(0,)", vec![], 0),
        ];
        for (descr, shape, data, n) in cases {
            let header =
                format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
            std::fs::write(&p, npy_with_header((1, 0), None, &header, &data)).unwrap();
            let got = match descr {
                "|u1" => read_npy_vec::<u8>(&p).map(|(v, _)| v.len()),
                "<u2" => read_npy_vec::<u16>(&p).map(|(v, _)| v.len()),
                _ => read_npy_vec::<f32>(&p).map(|(v, _)| v.len()),
            };
            assert_eq!(got.unwrap(), n, "{descr} {shape}");
        }
    }

    /// The guard itself: a test binary that asks for more than the limit dies instead of passing. Runs
    /// this very test in a child process with the probe switched on.
    #[test]
    fn allocation_guard_aborts_an_oversized_request() {
        if std::env::var_os("LMSC_ALLOC_PROBE").is_some() {
            let big: Vec<u8> = Vec::with_capacity(hostile::ALLOCATION_LIMIT + 1);
            std::hint::black_box(&big);
            return;
        }
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "regressions::allocation_guard_aborts_an_oversized_request",
                "--nocapture",
            ])
            .env("LMSC_ALLOC_PROBE", "1")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "the probe passed: {err}");
        assert!(err.contains("memory allocation of"), "{err}");
    }
}
