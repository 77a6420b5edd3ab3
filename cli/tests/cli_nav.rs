//! `--occupancy` and `--octomap` on a real fixture scan (00/000000) with the shipped models: the
//! map_server pair decodes back to the library's projection of the run's own predictions (`--npy`),
//! and the `.bt` tree, parsed here from OctoMap's binary format, holds exactly the predicted voxels.

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::npy::read_npy_vec;
use lmsc_runtime::grid::{GridDims, GRID_ORIGIN, VOXEL_SIZE};
use lmsc_runtime::nav::map_server;
use lmsc_runtime::nav::{project, LabelView, OccupancyGrid, OccupancyOptions};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn lmsc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args(args)
        .output()
        .expect("run lmsc-runtime")
}

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs the fixture scan at `scale` into `out` with `extra` flags (and `--npy`); panics on failure.
fn run(scan: &Path, out: &Path, scale: &str, extra: &[&str]) {
    let models = models();
    let mut args = vec![
        "--models",
        s(&models),
        "--scale",
        scale,
        "--input",
        s(scan),
        "--out",
        s(out),
        "--npy",
        "--threads",
        "2",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    let o = lmsc(&args);
    assert!(
        o.status.success(),
        "lmsc-runtime {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The run's predicted classes (its `.npy`) and their grid.
fn predictions(npy: &Path) -> (Vec<u8>, GridDims) {
    let (labels, shape) = read_npy_vec::<u8>(npy).unwrap();
    (labels, GridDims::new(shape[0], shape[1], shape[2]))
}

fn view(labels: &[u8], dims: GridDims, factor: usize) -> LabelView<'_> {
    LabelView {
        dims,
        voxel_size: VOXEL_SIZE * factor as f32,
        origin: GRID_ORIGIN,
        labels,
    }
}

/// map_server's pair read back must be the library's grid of the same labels (the format has no z).
fn assert_map_is(yaml: &Path, want: &OccupancyGrid) {
    let got = map_server::read(yaml).unwrap();
    assert_eq!(
        (got.width, got.height, got.resolution),
        (want.width, want.height, want.resolution)
    );
    assert_eq!(got.origin[..2], want.origin[..2]);
    let diff = got
        .data
        .iter()
        .zip(&want.data)
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(diff, 0, "{diff} cells differ from the library's projection");
}

/// What a `.bt` file holds, parsed from the format: the header's resolution and node count, the nodes
/// the tree has, and every occupied leaf cell as its 16-bit key per axis (pruned leaves expanded).
struct Bt {
    res: f64,
    size: usize,
    nodes: usize,
    cells: BTreeSet<[u32; 3]>,
}

fn read_bt(path: &Path) -> Bt {
    let bytes = std::fs::read(path).unwrap();
    let at = bytes
        .windows(6)
        .position(|w| w == b"\ndata\n")
        .expect("no data line")
        + 6;
    let head = std::str::from_utf8(&bytes[..at]).unwrap();
    assert!(head.starts_with("# Octomap OcTree binary file\n"), "{head}");
    assert!(head.contains("\nid OcTree\n"), "{head}");
    let value = |key: &str| {
        head.lines()
            .find_map(|l| l.strip_prefix(key))
            .unwrap_or_else(|| panic!("no {key} line in {head}"))
            .trim()
            .to_string()
    };
    let mut bt = Bt {
        res: value("res ").parse().unwrap(),
        size: value("size ").parse().unwrap(),
        nodes: 0,
        cells: BTreeSet::new(),
    };
    let mut pos = at;
    if pos < bytes.len() {
        bt.nodes = 1;
        walk(&bytes, &mut pos, 0, [0; 3], &mut bt);
    }
    assert_eq!(pos, bytes.len(), "bytes after the tree");
    bt
}

/// One node at `depth` whose subtree starts at key `base`: two bytes, two bits per child (`01` free
/// leaf, `10` occupied leaf, `11` inner node, whose bytes follow its parent's in child order).
fn walk(bytes: &[u8], pos: &mut usize, depth: u32, base: [u32; 3], bt: &mut Bt) {
    let bits = u16::from_le_bytes([bytes[*pos], bytes[*pos + 1]]);
    *pos += 2;
    let half = 1u32 << (15 - depth);
    let mut inner = Vec::new();
    for i in 0..8 {
        let child: [u32; 3] = std::array::from_fn(|a| base[a] + ((i >> a) & 1) * half);
        match (bits >> (2 * i)) & 3 {
            0 => {}
            2 => {
                bt.nodes += 1;
                for n in 0..half.pow(3) {
                    let off = [n % half, (n / half) % half, n / (half * half)];
                    bt.cells.insert(std::array::from_fn(|a| child[a] + off[a]));
                }
            }
            3 => inner.push(child),
            b => panic!("child bits {b:02b}: a free leaf in a tree of occupied voxels"),
        }
    }
    for child in inner {
        bt.nodes += 1;
        walk(bytes, pos, depth + 1, child, bt);
    }
}

/// The leaf cells `split`^3 per voxel the `.bt` must hold for the voxels whose class `keep` accepts.
fn cells_of(
    labels: &[u8],
    dims: GridDims,
    voxel: f64,
    split: u32,
    keep: impl Fn(u8) -> bool,
) -> BTreeSet<[u32; 3]> {
    let res = voxel / split as f64;
    let offset: [i64; 3] =
        std::array::from_fn(|a| (GRID_ORIGIN[a] as f64 / res).round() as i64 + 32768);
    let mut out = BTreeSet::new();
    for (n, &c) in labels.iter().enumerate() {
        if !keep(c) {
            continue;
        }
        let idx = [n / (dims.y * dims.z), (n / dims.z) % dims.y, n % dims.z];
        for sub in 0..split.pow(3) {
            let s = [sub % split, (sub / split) % split, sub / (split * split)];
            out.insert(std::array::from_fn(|a| {
                (offset[a] + (idx[a] as u32 * split + s[a]) as i64) as u32
            }));
        }
    }
    out
}

#[test]
fn occupancy_and_octomap_at_full_scale_hold_the_predictions() {
    let t = tempfile::tempdir().unwrap();
    let scan = common::fixture_file(t.path(), "000000.bin");
    let out = t.path().join("out");
    run(&scan, &out, "1_1", &["--occupancy", "--octomap"]);
    let (labels, dims) = predictions(&out.join("000000.npy"));
    assert_eq!(dims, GridDims::SEMANTIC_KITTI);

    let want = project(view(&labels, dims, 1), &OccupancyOptions::default()).unwrap();
    let [free, occupied, _] = want.counts();
    assert!(
        free > 1000 && occupied > 1000,
        "a street scene has road and obstacles: {free} free, {occupied} occupied"
    );
    assert_map_is(&out.join("000000.yaml"), &want);
    let yaml = std::fs::read_to_string(out.join("000000.yaml")).unwrap();
    for line in [
        "image: \"000000.pgm\"",
        "resolution: 0.2",
        "negate: 0",
        "occupied_thresh: 0.65",
        "free_thresh: 0.196",
    ] {
        assert!(yaml.lines().any(|l| l == line), "no {line:?} in:\n{yaml}");
    }
    let origin = yaml.lines().find(|l| l.starts_with("origin:")).unwrap();
    assert_eq!(
        origin.replace(' ', ""),
        "origin:[0.0,-25.6,0.0]",
        "{origin}"
    );

    let bt = read_bt(&out.join("000000.bt"));
    assert_eq!(bt.res, 0.2);
    assert_eq!(bt.nodes, bt.size, "the size line counts the tree's nodes");
    let voxels = labels.iter().filter(|&&c| c != 0).count();
    assert!(voxels > 10_000, "{voxels} occupied voxels");
    assert_eq!(bt.cells.len(), voxels, "one leaf cell per occupied voxel");
    assert_eq!(bt.cells, cells_of(&labels, dims, 0.2, 1, |c| c != 0));
}

#[test]
fn options_shape_the_outputs_and_bad_ones_fail_before_writing() {
    let t = tempfile::tempdir().unwrap();
    let scan = common::fixture_file(t.path(), "000000.bin");
    let out = t.path().join("out");
    // 1:4: the grid origin's z (-2.0 m) is no multiple of 0.8 m, so each voxel is 2^3 cells of 0.4 m.
    let band = ["--band-min", "-0.1", "--band-max", "0.5"];
    let flags = [
        &["--occupancy", "--ground-classes", "9,10,11,12,17,15"][..],
        &["--obstacle-classes", "1,2,3,4,5,6,7,8,13,14,16,18,19"],
        &band,
        &["--octomap", "--octomap-classes", "1,13"],
    ]
    .concat();
    run(&scan, &out, "1_4", &flags);
    let (labels, dims) = predictions(&out.join("000000_1_4.npy"));
    assert_eq!(dims, GridDims::new(64, 64, 8));
    let options = OccupancyOptions {
        ground_classes: vec![9, 10, 11, 12, 17, 15],
        obstacle_classes: vec![1, 2, 3, 4, 5, 6, 7, 8, 13, 14, 16, 18, 19],
        band_min: -0.1,
        band_max: 0.5,
        ..OccupancyOptions::default()
    };
    let want = project(view(&labels, dims, 4), &options).unwrap();
    assert_ne!(
        want,
        project(view(&labels, dims, 4), &OccupancyOptions::default()).unwrap(),
        "the options must change this map, or the test shows nothing"
    );
    assert_map_is(&out.join("000000_1_4.yaml"), &want);
    let bt = read_bt(&out.join("000000_1_4.bt"));
    assert_eq!(bt.res, 0.4);
    let cars_and_buildings = cells_of(&labels, dims, 0.8, 2, |c| c == 1 || c == 13);
    assert!(!cars_and_buildings.is_empty());
    assert_eq!(bt.cells, cars_and_buildings);

    // A rerun finds every file and skips the frame; one missing file makes it write the frame again.
    std::fs::remove_file(out.join("000000_1_4.bt")).unwrap();
    run(&scan, &out, "1_4", &flags);
    assert_eq!(
        read_bt(&out.join("000000_1_4.bt")).cells,
        cars_and_buildings
    );

    // The library's refusals come before any output, as one error line.
    let bad = t.path().join("bad");
    let m = models();
    for (extra, needle) in [
        (
            &["--occupancy", "--ground-classes", "1"][..],
            "class 1 is in both",
        ),
        (
            &["--occupancy", "--band-min", "2", "--band-max", "1"][..],
            "band",
        ),
        (&["--octomap", "--octomap-classes", "0,1"][..], "class 0"),
    ] {
        let mut args = vec!["--models", s(&m), "--scale", "1_8"];
        args.extend_from_slice(&["--input", s(&scan), "--out", s(&bad)]);
        args.extend_from_slice(extra);
        let o = lmsc(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{extra:?} succeeded");
        assert!(
            err.lines().count() == 1 && err.starts_with("error: ") && err.contains(needle),
            "{extra:?}: {err}"
        );
        assert!(!bad.exists(), "{extra:?} left {}", bad.display());
    }
    // The projection's flags without the output they shape are a usage error.
    let o = lmsc(&[
        "--models",
        s(&m),
        "--input",
        s(&scan),
        "--out",
        s(&bad),
        "--band-max",
        "1",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--occupancy"));
}
