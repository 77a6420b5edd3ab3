//! Recorded bags through the CLI (`--input FILE.bag|FILE.mcap`). The bags are written by an independent
//! writer, PyPI's `rosbags` (make_bags.py, through the venv of scripts/setup.sh), from the repository's
//! two real scans, each bag in another cloud layout and container (ROS 1 lz4 and bz2 chunks, ROS 2
//! MCAP/CDR with float64 x, y, z). Every bag's labels and PNGs equal, byte for byte, those of the same
//! scans run as `.bin` files; `--eval`, `--shard`, reruns and `--topic` behave as for a tree; bags
//! that cannot be used (no cloud topic, cut short, never closed, clouds without x) end with one error
//! line and leave no output.

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::shard::Shard;
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The header stamps make_bags.py gives its clouds: T0_NS + STEP_NS * i.
const TIMES: &str = "1317643200.123456789\n1317643200.227192689\n";
/// The fixture scans, in bag order.
const SCANS: [&str; 2] = ["000000", "000005"];
/// The bags holding both scans on one topic, and the sequence name (stem) each writes.
const GOOD: [(&str, &str); 3] = [
    ("scans_lz4.bag", "scans_lz4"),
    ("scans_bz2.bag", "scans_bz2"),
    ("scans/scans.mcap", "scans"),
];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    let p = std::env::var_os("LMSC_PYTHON")
        .map(PathBuf::from)
        .map(|p| if p.is_absolute() { p } else { root().join(p) })
        .unwrap_or_else(|| root().join(".lmsc/venv/bin/python"));
    assert!(
        p.exists(),
        "{} is missing: run `bash scripts/setup.sh` (its venv has rosbags, which writes the test bags)",
        p.display()
    );
    p
}

/// A test's scratch folder, removed when the test ends.
fn scratch() -> tempfile::TempDir {
    tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap()
}

/// The bags of make_bags.py, written once per test binary.
fn bags() -> &'static Path {
    static BAGS: OnceLock<PathBuf> = OnceLock::new();
    BAGS.get_or_init(|| {
        // Made anew by every run of this binary, in one place, so runs do not pile up copies.
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli_bag-bags");
        let _ = fs::remove_dir_all(&dir);
        let scans: Vec<PathBuf> = SCANS
            .iter()
            .map(|s| common::fixture_dir().join(format!("{s}.bin.gz")))
            .collect();
        let out = Command::new(python())
            .arg(root().join("cli/tests/make_bags.py"))
            .arg(&dir)
            .args(&scans)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "make_bags.py failed:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        dir
    })
}

fn lmsc(args: &[&str]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"));
    for k in [
        "JOB_COMPLETION_INDEX",
        "LMSC_SHARDS",
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_COUNT",
    ] {
        cmd.env_remove(k);
    }
    let models = root().join("models");
    cmd.args(["--models", models.to_str().unwrap(), "--scale", "1_8"])
        .args(["--threads", "2", "--quiet"])
        .args(args)
        .output()
        .unwrap()
}

/// Runs and requires success; returns stdout.
fn ok(args: &[&str]) -> String {
    let o = lmsc(args);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "lmsc-runtime {args:?} failed:\n{text}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    text
}

/// Runs and requires failure with one error line on stderr, which it returns.
fn refused(args: &[&str]) -> String {
    let o = lmsc(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "lmsc-runtime {args:?} succeeded");
    assert_eq!(err.lines().count(), 1, "{args:?}: not one line:\n{err}");
    assert!(err.starts_with("error: "), "{err}");
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file under `dir`, by path relative to it, with its bytes.
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    common::walk(dir)
        .into_iter()
        .map(|p| {
            let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
            (rel, fs::read(&p).unwrap())
        })
        .collect()
}

/// The scans as a SemanticKITTI tree `ROOT/sequences/<seq>/velodyne/00000{0,1}.bin` (bag order), so
/// its outputs have the names a bag's have.
fn scan_tree(root: &Path, seq: &str) {
    let dir = root.join("sequences").join(seq).join("velodyne");
    fs::create_dir_all(&dir).unwrap();
    for (i, scan) in SCANS.iter().enumerate() {
        let bytes = common::fixture_bytes(&format!("{scan}.bin"));
        fs::write(dir.join(format!("{i:06}.bin")), bytes).unwrap();
    }
}

/// `out/sequences/<seq>/predictions/`, as file name -> bytes.
fn predictions(out: &Path, seq: &str) -> BTreeMap<String, Vec<u8>> {
    tree(&out.join("sequences").join(seq).join("predictions"))
}

#[test]
fn bags_label_like_their_scans() {
    let tmp = scratch();
    let dir = tmp.path();
    scan_tree(&dir.join("data"), "ref");
    let want = dir.join("want");
    ok(&["--input", s(&dir.join("data")), "--out", s(&want), "--png"]);
    let want = predictions(&want, "ref");
    let names: Vec<&str> = want.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        [
            "000000_1_8.label",
            "000000_1_8.png",
            "000001_1_8.label",
            "000001_1_8.png"
        ]
    );
    for (bag, seq) in GOOD {
        let out = dir.join(seq);
        let said = ok(&["--input", s(&bags().join(bag)), "--out", s(&out), "--png"]);
        assert!(said.contains("frames: 2 (2 processed"), "{bag}: {said}");
        let got = tree(&out);
        let files: Vec<&str> = got.keys().map(String::as_str).collect();
        let p = |f: &str| format!("sequences/{seq}/predictions/{f}");
        let mut expected = vec![format!("sequences/{seq}/times.txt")];
        expected.extend(want.keys().map(|f| p(f)));
        expected.sort();
        assert_eq!(files, expected, "{bag}");
        for (name, bytes) in &want {
            assert!(
                got[&p(name)] == *bytes,
                "{bag}: {name} differs from the scan's"
            );
        }
        assert_eq!(
            String::from_utf8_lossy(&got[&format!("sequences/{seq}/times.txt")]),
            TIMES,
            "{bag}"
        );
    }
}

/// Ground truth for the fixture scans that is not the model's output: road (40) on every voxel a
/// scan hits, building (50) on a lattice of the rest, every 7th voxel in x invalid.
fn write_truth(voxels: &Path) {
    fs::create_dir_all(voxels).unwrap();
    let dims = GridDims::SEMANTIC_KITTI;
    for (i, scan) in SCANS.iter().enumerate() {
        let bin = common::fixture_file(voxels, &format!("{scan}.bin"));
        let points = read_scan(&bin).unwrap();
        fs::remove_file(&bin).unwrap();
        let occ = lmsc_runtime::voxelize::voxelize(&points, None, dims)
            .unwrap()
            .grid;
        let label: Vec<u8> = occ
            .iter()
            .enumerate()
            .flat_map(|(v, &o)| {
                let id: u16 = if o != 0 {
                    40
                } else if v % 13 == 0 {
                    50
                } else {
                    0
                };
                id.to_le_bytes()
            })
            .collect();
        let invalid: Vec<u8> = (0..dims.len() / 8)
            .map(|b| {
                if (b / (dims.y * dims.z / 8)).is_multiple_of(7) {
                    0xff
                } else {
                    0
                }
            })
            .collect();
        fs::write(voxels.join(format!("{i:06}.label")), label).unwrap();
        fs::write(voxels.join(format!("{i:06}.invalid")), invalid).unwrap();
    }
}

/// The evaluation lines a run prints after its timing lines.
fn evaluation(stdout: &str) -> String {
    let at = stdout
        .find("evaluation at scale")
        .unwrap_or_else(|| panic!("no evaluation in:\n{stdout}"));
    stdout[at..].to_string()
}

#[test]
fn eval_scores_a_bag_like_its_tree() {
    let tmp = scratch();
    let dir = tmp.path();
    let data = dir.join("data");
    scan_tree(&data, "ref");
    write_truth(&data.join("sequences/ref/voxels"));
    let tree_said = ok(&["--input", s(&data), "--out", s(&dir.join("t")), "--eval"]);
    // The bag lies at a dataset root whose sequence is named like the bag.
    let bag = data.join("scans_lz4.bag");
    fs::copy(bags().join("scans_lz4.bag"), &bag).unwrap();
    write_truth(&data.join("sequences/scans_lz4/voxels"));
    let bag_said = ok(&["--input", s(&bag), "--out", s(&dir.join("b")), "--eval"]);
    let report = evaluation(&bag_said);
    assert!(
        report.contains("over 2 frames (0 without ground truth)"),
        "{report}"
    );
    assert_eq!(report, evaluation(&tree_said));

    // Without ground truth beside it, --eval says where it looked.
    let err = refused(&[
        "--input",
        s(&bags().join("scans_bz2.bag")),
        "--out",
        s(&dir.join("none")),
        "--eval",
    ]);
    assert!(err.contains("sequences/scans_bz2/voxels"), "{err}");
}

#[test]
fn shards_and_reruns_work_as_for_a_tree() {
    let tmp = scratch();
    let dir = tmp.path();
    let bag = bags().join("scans/scans.mcap");
    let whole = dir.join("whole");
    ok(&["--input", s(&bag), "--out", s(&whole)]);
    let sharded = dir.join("sharded");
    let owner = |name: &str| (0..2).find(|&i| Shard::new(i, 2).unwrap().owns("scans", name));
    for i in 0..2 {
        let shard = format!("{i}/2");
        ok(&["--input", s(&bag), "--out", s(&sharded), "--shard", &shard]);
        let written: Vec<String> = predictions(&sharded, "scans").into_keys().collect();
        let due: Vec<String> = ["000000", "000001"]
            .into_iter()
            .filter(|f| owner(f).is_some_and(|o| o <= i))
            .map(|f| format!("{f}_1_8.label"))
            .collect();
        assert_eq!(written, due, "after shard {shard}");
    }
    assert_eq!(tree(&sharded), tree(&whole));

    let again = ok(&["--input", s(&bag), "--out", s(&sharded)]);
    assert!(
        again.contains("0 processed, 2 skipped as complete"),
        "{again}"
    );
    // A tree whose times.txt holds other stamps came from another bag of that name.
    let times = sharded.join("sequences/scans/times.txt");
    fs::write(&times, "0.000000000\n0.100000000\n").unwrap();
    let err = refused(&["--input", s(&bag), "--out", s(&sharded)]);
    assert!(err.contains("other stamps"), "{err}");
    ok(&["--input", s(&bag), "--out", s(&sharded), "--overwrite"]);
    assert_eq!(tree(&sharded), tree(&whole));
}

#[test]
fn topic_picks_the_cloud() {
    let tmp = scratch();
    let dir = tmp.path();
    let bag = bags().join("two_clouds.bag");
    let err = refused(&["--input", s(&bag), "--out", s(&dir.join("none"))]);
    assert!(
        err.contains("--topic") && err.contains("/front") && err.contains("/rear"),
        "{err}"
    );
    assert!(!dir.join("none").exists());
    let err = refused(&[
        "--input",
        s(&bag),
        "--out",
        s(&dir.join("none")),
        "--topic",
        "/chatter",
    ]);
    assert!(err.contains("std_msgs/String"), "{err}");
    let scan = common::fixture_dir().join("000000.bin.gz");
    let err = refused(&[
        "--input",
        s(&scan),
        "--out",
        s(&dir.join("none")),
        "--topic",
        "/rear",
    ]);
    assert!(err.contains("--topic"), "{err}");

    // /rear holds points 2000..4000 of scan 000000: its labels are those of that slice as a .bin.
    let out = dir.join("rear");
    ok(&["--input", s(&bag), "--out", s(&out), "--topic", "/rear"]);
    let slice = dir.join("slice.bin");
    fs::write(
        &slice,
        &common::fixture_bytes("000000.bin")[2000 * 16..4000 * 16],
    )
    .unwrap();
    ok(&["--input", s(&slice), "--out", s(&dir.join("slice"))]);
    let got = predictions(&out, "two_clouds");
    assert_eq!(got.len(), 1);
    assert!(got["000000_1_8.label"] == fs::read(dir.join("slice/slice_1_8.label")).unwrap());
}

#[test]
fn unusable_bags_leave_no_output() {
    let tmp = scratch();
    let dir = tmp.path();
    let cut = |from: &str, to: &str, keep: f64| {
        let bytes = fs::read(bags().join(from)).unwrap();
        let n = (bytes.len() as f64 * keep) as usize;
        fs::write(dir.join(to), &bytes[..n]).unwrap();
        dir.join(to)
    };
    let cases = [
        (
            bags().join("no_cloud.bag"),
            "no sensor_msgs/PointCloud2 topic",
        ),
        (
            bags().join("no_cloud/no_cloud.mcap"),
            "no sensor_msgs/PointCloud2 topic",
        ),
        (bags().join("no_x.bag"), "no field \"x\""),
        (bags().join("no_x/no_x.mcap"), "no field \"x\""),
        (bags().join("unclosed.bag"), "not closed"),
        (cut("scans_lz4.bag", "mid_chunk.bag", 0.6), "cut short"),
        (cut("scans_bz2.bag", "in_index.bag", 0.9999), "cut short"),
        (cut("scans/scans.mcap", "cut.mcap", 0.7), "cut short"),
        (
            cut("scans/scans.mcap", "no_footer.mcap", 0.99999),
            "cut short",
        ),
    ];
    for (i, (bag, says)) in cases.iter().enumerate() {
        let out = dir.join(format!("out{i}"));
        let err = refused(&["--input", s(bag), "--out", s(&out)]);
        assert!(err.contains(says), "{}: {err}", bag.display());
        assert!(!out.exists(), "{}: left {}", bag.display(), out.display());
    }

    // With --keep-going a cloud without x is a failed frame (its stamp is known), not a refused bag.
    let out = dir.join("keep_going");
    let o = lmsc(&[
        "--input",
        s(&bags().join("no_x.bag")),
        "--out",
        s(&out),
        "--keep-going",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("frame 000000") && err.contains("no field \"x\""),
        "{err}"
    );
    assert_eq!(
        tree(&out).keys().collect::<Vec<_>>(),
        ["sequences/no_x/times.txt"]
    );
}
