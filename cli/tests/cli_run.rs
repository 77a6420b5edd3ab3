//! End-to-end tests of the `lmsc-runtime` run mode on the tiny contract graphs (16x16x8 grid).

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use common::{contract, packed_grid, walk};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const GRID_LEN: usize = 16 * 16 * 8;
/// Raw ids the contract graphs can write (their inverse learning map).
const RAW_IDS: [u16; 20] = [
    0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81,
];

fn lmsc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args(args)
        .output()
        .expect("run lmsc-runtime")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failed run: non-zero exit, exactly one `error:` line on stderr, no panic.
fn assert_clean_failure(o: &Output, needle: &str) {
    let err = stderr(o);
    assert!(
        !o.status.success(),
        "expected failure, stdout: {}",
        stdout(o)
    );
    assert!(!err.contains("panicked"), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "want one line, got: {err}");
    assert!(
        lines[0].starts_with("error: ") && lines[0].contains(needle),
        "{err}"
    );
}

/// ROOT/sequences/{00,01}/voxels/{000000,000005}.bin
fn dataset(root: &Path) -> Vec<PathBuf> {
    let mut files = Vec::new();
    for (i, seq) in ["00", "01"].iter().enumerate() {
        let dir = root.join("sequences").join(seq).join("voxels");
        fs::create_dir_all(&dir).unwrap();
        for (j, frame) in ["000000", "000005"].iter().enumerate() {
            let p = dir.join(format!("{frame}.bin"));
            fs::write(&p, packed_grid((i * 2 + j) as u32 + 1)).unwrap();
            files.push(p);
        }
    }
    files
}

fn read_u16(p: &Path) -> Vec<u16> {
    fs::read(p)
        .unwrap()
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect()
}

#[test]
fn directory_run_writes_whole_outputs_with_valid_raw_ids() {
    let t = tempfile::tempdir().unwrap();
    dataset(&t.path().join("ds"));
    let out = t.path().join("out");
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--scale",
        "1_2",
        "--input",
        s(&t.path().join("ds")),
        "--out",
        s(&out),
        "--png",
        "--ply",
        "--npy",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("frames: 4 (4 processed, 0 skipped"), "{text}");
    assert!(
        text.contains("p50") && text.contains("p95") && text.contains("FPS"),
        "{text}"
    );
    let mut any_semantic = false;
    for seq in ["00", "01"] {
        for frame in ["000000", "000005"] {
            let dir = out.join("sequences").join(seq).join("predictions");
            let label = dir.join(format!("{frame}_1_2.label"));
            let raw = read_u16(&label);
            assert_eq!(raw.len(), 8 * 8 * 4, "{}", label.display());
            assert!(
                raw.iter().all(|r| RAW_IDS.contains(r)),
                "invalid raw id in {}",
                label.display()
            );
            any_semantic |= raw.iter().any(|&r| r != 0);
            let png = fs::read(dir.join(format!("{frame}_1_2.png"))).unwrap();
            assert_eq!(&png[1..4], b"PNG");
            let ply = fs::read(dir.join(format!("{frame}_1_2.ply"))).unwrap();
            assert!(ply.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
            let npy = fs::read(dir.join(format!("{frame}_1_2.npy"))).unwrap();
            assert!(npy.starts_with(b"\x93NUMPY"));
        }
    }
    assert!(
        any_semantic,
        "the fixture graphs should predict some non-empty voxels"
    );
    // No temporary files anywhere.
    for e in walk(&out) {
        assert!(
            !e.file_name().unwrap().to_string_lossy().starts_with('.'),
            "{}",
            e.display()
        );
    }
}

#[test]
fn submission_layout_is_what_the_benchmark_expects() {
    let t = tempfile::tempdir().unwrap();
    dataset(&t.path().join("ds"));
    let out = t.path().join("sub");
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--scale",
        "1_1",
        "--submission",
        "--input",
        s(&t.path().join("ds")),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut files: Vec<String> = walk(&out)
        .iter()
        .map(|p| p.strip_prefix(&out).unwrap().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert_eq!(
        files,
        [
            "sequences/00/predictions/000000.label",
            "sequences/00/predictions/000005.label",
            "sequences/01/predictions/000000.label",
            "sequences/01/predictions/000005.label",
        ]
    );
    for f in &files {
        assert_eq!(
            fs::metadata(out.join(f)).unwrap().len(),
            2 * GRID_LEN as u64
        );
    }
    // The benchmark takes 1:1 only, and no extra files.
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--scale",
        "1_4",
        "--submission",
        "--input",
        s(&t.path().join("ds")),
        "--out",
        s(&t.path().join("sub2")),
    ]);
    assert_clean_failure(&o, "use --scale 1_1");
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--submission",
        "--png",
        "--input",
        s(&t.path().join("ds")),
        "--out",
        s(&t.path().join("sub3")),
    ]);
    assert_clean_failure(&o, "--submission writes only the .label files");
}

#[test]
fn rerun_after_a_killed_run_redoes_only_missing_frames() {
    let t = tempfile::tempdir().unwrap();
    dataset(&t.path().join("ds"));
    let out = t.path().join("out");
    let (models, ds) = (contract(), t.path().join("ds"));
    let args = [
        "--models",
        s(&models),
        "--scale",
        "1_4",
        "--input",
        s(&ds),
        "--out",
        s(&out),
        "--png",
    ];
    assert!(lmsc(&args).status.success());
    let dir = out.join("sequences/00/predictions");
    // A kill mid-frame leaves that frame without some outputs and maybe a temporary file.
    fs::remove_file(dir.join("000005_1_4.png")).unwrap();
    fs::write(dir.join(".000005_1_4.png.tmp.999.0"), b"partial").unwrap();
    let kept = dir.join("000000_1_4.label");
    let before = fs::metadata(&kept).unwrap().modified().unwrap();
    let o = lmsc(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("1 processed, 3 skipped"),
        "{}",
        stdout(&o)
    );
    assert!(dir.join("000005_1_4.png").is_file());
    assert_eq!(fs::metadata(&kept).unwrap().modified().unwrap(), before);
    // A truncated .label is not complete either.
    fs::write(dir.join("000000_1_4.label"), b"xx").unwrap();
    let o = lmsc(&args);
    assert!(
        stdout(&o).contains("1 processed, 3 skipped"),
        "{}",
        stdout(&o)
    );
    assert_eq!(
        fs::metadata(dir.join("000000_1_4.label")).unwrap().len(),
        4 * 4 * 2 * 2
    );
    let mut forced = args.to_vec();
    forced.push("--overwrite");
    assert!(stdout(&lmsc(&forced)).contains("4 processed, 0 skipped"));
}

#[test]
fn single_files_of_each_kind() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("out");
    // Voxel .bin in a voxels/ folder outside any sequences/ tree.
    let vox = t.path().join("voxels");
    fs::create_dir_all(&vox).unwrap();
    fs::write(vox.join("a.bin"), packed_grid(3)).unwrap();
    let o = lmsc(&[
        "--model",
        s(&contract().join("lmsc_1_8.onnx")),
        "--input",
        s(&vox.join("a.bin")),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        fs::metadata(out.join("a_1_8.label")).unwrap().len(),
        2 * 2 * 2 // 2x2x1 voxels, uint16
    );

    // .npy grid.
    let npy = t.path().join("g.npy");
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    let mut header = "{'descr': '|u1', 'fortran_order': False, 'shape': (16, 16, 8), }".to_string();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    bytes.extend((header.len() as u16).to_le_bytes());
    bytes.extend(header.as_bytes());
    bytes.extend((0..GRID_LEN).map(|i| u8::from(i % 7 == 0)));
    fs::write(&npy, bytes).unwrap();
    let o = lmsc(&[
        "--model",
        s(&contract().join("lmsc_1_1.onnx")),
        "--input",
        s(&npy),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        fs::metadata(out.join("g.label")).unwrap().len(),
        2 * GRID_LEN as u64
    );

    // Velodyne scan with a NaN point: voxelized, the NaN is skipped and counted.
    let velo = t.path().join("velodyne");
    fs::create_dir_all(&velo).unwrap();
    let mut pts: Vec<[f32; 4]> = (0..200)
        .map(|i| {
            [
                0.1 + (i % 16) as f32 * 0.2,
                -25.5 + (i / 16) as f32 * 0.2,
                -1.9 + (i % 5) as f32 * 0.2,
                0.5,
            ]
        })
        .collect();
    pts.push([f32::NAN, 0.0, 0.0, 0.0]);
    let raw: Vec<u8> = pts.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    fs::write(velo.join("s.bin"), raw).unwrap();
    let o = lmsc(&[
        "--model",
        s(&contract().join("lmsc_1_1.onnx")),
        "--input",
        s(&velo.join("s.bin")),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("skipped 1 non-finite points"),
        "{}",
        stdout(&o)
    );
    let labels = read_u16(&out.join("s.label"));
    assert!(
        labels.iter().any(|&l| l != 0),
        "the scan's points should produce non-empty predictions"
    );
}

#[test]
fn eval_scores_against_ground_truth_beside_the_inputs() {
    let t = tempfile::tempdir().unwrap();
    let files = dataset(&t.path().join("ds"));
    for f in &files {
        // Ground truth: road (raw 40) wherever the input is occupied, empty elsewhere; nothing invalid.
        let occ: Vec<u8> = fs::read(f)
            .unwrap()
            .iter()
            .flat_map(|b| (0..8).map(move |j| (b >> (7 - j)) & 1))
            .collect();
        let gt: Vec<u8> = occ
            .iter()
            .flat_map(|&o| (if o == 1 { 40u16 } else { 0 }).to_le_bytes())
            .collect();
        fs::write(f.with_extension("label"), gt).unwrap();
        fs::write(f.with_extension("invalid"), vec![0u8; GRID_LEN / 8]).unwrap();
    }
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--scale",
        "1_2",
        "--eval",
        "--input",
        s(&t.path().join("ds")),
        "--out",
        s(&t.path().join("out")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("evaluation at scale 1_2 over 4 frames (0 without ground truth)"),
        "{text}"
    );
    assert!(text.contains("mIoU") && text.contains("road"), "{text}");

    // At 1:1 the in-run scores must equal the `eval` subcommand's on the written predictions.
    let out11 = t.path().join("out11");
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--scale",
        "1_1",
        "--eval",
        "--input",
        s(&t.path().join("ds")),
        "--out",
        s(&out11),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let in_run = stdout(&o);
    let table = &in_run[in_run.find("---").unwrap()..];
    let o = lmsc(&[
        "eval",
        "--data",
        s(&t.path().join("ds")),
        "--predictions",
        s(&out11),
        "--sequences",
        "00,01",
        "--grid",
        "16x16x8",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains(table.trim_end()),
        "run:\n{in_run}\neval:\n{}",
        stdout(&o)
    );

    // Without any ground truth --eval is an error, not silent zeros.
    let bare = t.path().join("bare");
    dataset(&bare);
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--eval",
        "--input",
        s(&bare),
        "--out",
        s(&t.path().join("o2")),
    ]);
    assert_clean_failure(&o, "no ground truth found");
}

/// `--scale S` writes `FRAME_1_X.label` beside the other scales' files; `eval --scale S` reads exactly those
/// and scores them as the run's own `--eval` did, at every scale, from one directory holding all four.
#[test]
fn eval_reads_what_every_scale_writes_into_one_directory() {
    let t = tempfile::tempdir().unwrap();
    let files = dataset(&t.path().join("ds"));
    for (k, f) in files.iter().enumerate() {
        // Ground truth with two classes and some invalid voxels, so every scale has something to score.
        let gt: Vec<u8> = (0..GRID_LEN)
            .flat_map(|v| {
                (if (v + k) % 7 == 0 {
                    40u16
                } else if v % 11 == 0 {
                    50
                } else {
                    0
                })
                .to_le_bytes()
            })
            .collect();
        fs::write(f.with_extension("label"), gt).unwrap();
        let invalid: Vec<u8> = (0..GRID_LEN / 8)
            .map(|b| if b % 5 == 0 { 0xF0 } else { 0 })
            .collect();
        fs::write(f.with_extension("invalid"), invalid).unwrap();
    }
    let out = t.path().join("all");
    for scale in ["1_1", "1_2", "1_4", "1_8"] {
        let o = lmsc(&[
            "--models",
            s(&contract()),
            "--scale",
            scale,
            "--eval",
            "--input",
            s(&t.path().join("ds")),
            "--out",
            s(&out),
        ]);
        assert!(o.status.success(), "{scale}: {}", stderr(&o));
        let in_run = stdout(&o);
        let table = &in_run[in_run.find("---").unwrap()..];
        let o = lmsc(&[
            "eval",
            "--data",
            s(&t.path().join("ds")),
            "--predictions",
            s(&out),
            "--sequences",
            "00,01",
            "--grid",
            "16x16x8",
            "--scale",
            scale,
        ]);
        assert!(o.status.success(), "eval --scale {scale}: {}", stderr(&o));
        assert!(
            stdout(&o).contains(table.trim_end()),
            "scale {scale}: run:\n{in_run}\neval:\n{}",
            stdout(&o)
        );
    }
    let pred = out.join("sequences/00/predictions");
    for name in [
        "000000.label",
        "000000_1_2.label",
        "000000_1_4.label",
        "000000_1_8.label",
    ] {
        assert!(pred.join(name).is_file(), "missing {name}");
    }
    // A scale that was not written is one clear error naming both accepted file names.
    fs::remove_file(pred.join("000000_1_4.label")).unwrap();
    let o = lmsc(&[
        "eval",
        "--data",
        s(&t.path().join("ds")),
        "--predictions",
        s(&out),
        "--sequences",
        "00",
        "--grid",
        "16x16x8",
        "--scale",
        "1_4",
    ]);
    assert_clean_failure(&o, "000000_1_4.label");
    assert!(stderr(&o).contains("000000.label_1_4"), "{}", stderr(&o));
}

#[test]
fn bad_inputs_fail_cleanly_without_partial_files() {
    let t = tempfile::tempdir().unwrap();
    let ds = t.path().join("ds");
    let files = dataset(&ds);
    let out = t.path().join("out");

    // Wrong file size.
    fs::write(&files[1], vec![0u8; 100]).unwrap();
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--input",
        s(&ds),
        "--out",
        s(&out),
    ]);
    assert_clean_failure(&o, "expected 256 bytes");
    assert!(!out.join("sequences/00/predictions/000005.label").exists());
    for e in walk(&out) {
        assert!(
            !e.file_name().unwrap().to_string_lossy().starts_with('.'),
            "{}",
            e.display()
        );
    }
    // --keep-going finishes the good frames (the first was done before the fail-fast stop) and still fails.
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--input",
        s(&ds),
        "--out",
        s(&out),
        "--keep-going",
    ]);
    assert!(!o.status.success());
    assert!(
        stdout(&o).contains("2 processed, 1 skipped as complete, 1 failed"),
        "{}",
        stdout(&o)
    );
    assert!(stderr(&o).contains("expected 256 bytes") && !stderr(&o).contains("panicked"));
    fs::write(&files[1], packed_grid(9)).unwrap();

    // A graph that is not ours.
    let foreign = contract().parent().unwrap().join("not_lmsc.onnx");
    let o = lmsc(&["--model", s(&foreign), "--input", s(&ds), "--out", s(&out)]);
    assert_clean_failure(&o, "not_lmsc.onnx is not an LMSC graph: metadata key lmsc.");
    // A scale the model lacks.
    let o = lmsc(&[
        "--model",
        s(&contract().join("lmsc_1_4.onnx")),
        "--scale",
        "1_1",
        "--input",
        s(&ds),
        "--out",
        s(&out),
    ]);
    assert_clean_failure(&o, "no graph for scale 1_1; available scales: 1_4");
    // An output directory that cannot be created (its parent is a file).
    let file = t.path().join("plain-file");
    fs::write(&file, b"x").unwrap();
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--input",
        s(&ds),
        "--out",
        s(&file.join("out")),
    ]);
    assert_clean_failure(&o, "cannot create output directory");
    // An input that is neither voxels nor a scan.
    let odd = t.path().join("odd.bin");
    fs::write(&odd, vec![0u8; 17]).unwrap();
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--input",
        s(&odd),
        "--out",
        s(&out),
    ]);
    assert_clean_failure(&o, "pass --input-kind");
    // A missing input and no model at all.
    let o = lmsc(&[
        "--models",
        s(&contract()),
        "--input",
        s(&t.path().join("nope")),
        "--out",
        s(&out),
    ]);
    assert_clean_failure(&o, "no such file or directory");
    let o = lmsc(&["--input", s(&ds), "--out", s(&out)]);
    assert_clean_failure(&o, "no model given");
}

/// The shipped models at 1:8 on the velodyne scan `scan` (its stem `000005`) into `out`, with `extra`
/// flags: the labels it wrote and everything it printed.
fn shipped_1_8(scan: &Path, out: &Path, extra: &[&str]) -> (Vec<u16>, String) {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut args = vec![
        "--models",
        s(&models),
        "--scale",
        "1_8",
        "--input",
        s(scan),
        "--input-kind",
        "velodyne",
        "--threads",
        "2",
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    let o = lmsc(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    (
        read_u16(&out.join("000005_1_8.label")),
        stdout(&o) + &stderr(&o),
    )
}

/// The observed-voxel rule is the default: no voxel the scan hit comes out empty; `--no-observed`
/// gives the graph's own arg-max, which the shipped model at 1:8 on a real scan does leave empty in
/// places (so this test sees the rule missing). The tiny contract graphs never call a hit voxel empty.
#[test]
fn hit_voxels_are_never_empty_unless_no_observed() {
    use lmsc_runtime::grid::{GridDims, Scale};
    let t = tempfile::tempdir().unwrap();
    let scan = common::fixture_file(t.path(), "000005.bin");
    let grid = GridDims::SEMANTIC_KITTI;
    let occ = lmsc_runtime::voxelize::voxelize(
        &lmsc_runtime::formats::velodyne::read_scan(&scan).unwrap(),
        None,
        grid,
    )
    .unwrap()
    .grid;
    let out_dims = grid.at(Scale::S1_8).unwrap();
    let mut hit = Vec::new();
    lmsc_runtime::observed::hit_mask_into(
        ndarray::ArrayView3::from_shape(grid.shape(), &occ).unwrap(),
        [out_dims.x, out_dims.y, out_dims.z],
        &mut hit,
    )
    .unwrap();
    let hit_empty = |extra: &[&str]| {
        let (labels, _) = shipped_1_8(&scan, &t.path().join(format!("out{}", extra.len())), extra);
        assert_eq!(labels.len(), hit.len());
        hit.iter()
            .zip(&labels)
            .filter(|(&h, &l)| h == 1 && l == 0)
            .count()
    };
    assert!(hit.contains(&1), "the scan must hit something");
    assert_eq!(hit_empty(&[]), 0, "a voxel the scan hit came out empty");
    assert!(
        hit_empty(&["--no-observed"]) > 0,
        "without the rule the model calls no hit voxel empty: this test cannot see the rule"
    );
}

/// `--tta` runs each frame flip-averaged: the summary says so, the observed rule still holds, and on a
/// real scan the labels are not the single pass's (the shipped model is not mirror-symmetric).
#[test]
fn tta_averages_with_the_mirror_and_says_so() {
    let t = tempfile::tempdir().unwrap();
    let scan = common::fixture_file(t.path(), "000005.bin");
    let run =
        |extra: &[&str]| shipped_1_8(&scan, &t.path().join(format!("out{}", extra.len())), extra);
    let (plain, said) = run(&[]);
    assert!(!said.contains("--tta"), "{said}");
    let (tta, said) = run(&["--tta"]);
    assert!(said.contains("--tta: two passes"), "{said}");
    assert_eq!(plain.len(), tta.len());
    let differ = plain.iter().zip(&tta).filter(|(a, b)| a != b).count();
    assert!(
        differ > 0 && differ < plain.len() / 10,
        "{differ} of {} voxels differ from the single pass",
        plain.len()
    );
}
