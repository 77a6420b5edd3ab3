//! The OctoMap writer against the real liboctomap (Debian's liboctomap-dev): `tests/cpp/octomap_check.cpp`
//! built with `$CXX` (default g++) reads each `.bt` with `OcTree::readBinary`; its occupied leaves,
//! expanded to cells, are exactly the completion's occupied voxels, centre for centre. And liboctomap's
//! own `writeBinary`, fed the same cells, writes the same bytes.
//!
//! The octomap group: `#[ignore]`d, as it needs liboctomap; scripts/test.sh runs it where
//! /usr/include/octomap/OcTree.h exists and says "octomap group: NOT RUN" where it does not. Once run,
//! a missing compiler or library fails.

mod common;

use lmsc_runtime::embed::{complete_grid, SceneCompletion};
use lmsc_runtime::engine::{Engine, EngineOptions};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::nav::octomap::{write_octomap, OctomapOptions, OctomapStats};
use lmsc_runtime::voxelize::voxelize;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

/// The checker, built once per test binary.
fn checker() -> &'static Path {
    static BIN: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &BIN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("octomap_check");
        let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cpp/octomap_check.cpp");
        let cxx = std::env::var("CXX").unwrap_or_else(|_| "g++".into());
        let out = Command::new(&cxx)
            .args(["-O1", "-Wall", "-Werror", "-o"])
            .arg(&bin)
            .arg(&src)
            .args(["-loctomap", "-loctomath"])
            .output()
            .unwrap_or_else(|e| panic!("cannot run {cxx}: {e}; install g++ and liboctomap-dev"));
        assert!(
            out.status.success(),
            "building {} failed (is liboctomap-dev installed?):\n{}",
            src.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        (dir, bin)
    })
    .1
}

/// What liboctomap read: its resolution, node count, occupied leaves and their (centre, size).
struct Read {
    res: f64,
    nodes: usize,
    leaves: Vec<([f64; 3], f64)>,
}

fn read_with_liboctomap(bt: &Path) -> Read {
    let out = Command::new(checker())
        .arg("read")
        .arg(bt)
        .output()
        .unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        out.status.success(),
        "liboctomap could not read {}: {}",
        bt.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let mut lines = text.lines();
    let mut head = |key: &str| -> f64 {
        let l = lines.next().unwrap();
        l.strip_prefix(key)
            .unwrap_or_else(|| panic!("{l:?}"))
            .trim()
            .parse()
            .unwrap()
    };
    let (res, nodes, n) = (head("res"), head("nodes") as usize, head("leaves") as usize);
    let leaves: Vec<([f64; 3], f64)> = lines
        .map(|l| {
            let v: Vec<f64> = l.split(' ').map(|x| x.parse().unwrap()).collect();
            ([v[0], v[1], v[2]], v[3])
        })
        .collect();
    assert_eq!(leaves.len(), n);
    Read { res, nodes, leaves }
}

/// The voxels (x, y, z indices) liboctomap's leaves cover, with the number of cells of each, checking
/// that every cell's centre sits where the voxel's sub-cell centres are.
fn voxels_of(read: &Read, c: &SceneCompletion, split: usize) -> BTreeMap<[usize; 3], usize> {
    let mut out = BTreeMap::new();
    let vs = c.voxel_size as f64;
    for &(centre, size) in &read.leaves {
        let per_axis = (size / read.res).round() as usize;
        assert!(per_axis.is_power_of_two(), "leaf size {size}");
        for n in 0..per_axis.pow(3) {
            let sub = [
                n % per_axis,
                (n / per_axis) % per_axis,
                n / (per_axis * per_axis),
            ];
            let cell: [f64; 3] =
                std::array::from_fn(|a| centre[a] - size / 2.0 + (sub[a] as f64 + 0.5) * read.res);
            let idx: [usize; 3] = std::array::from_fn(|a| {
                let f = (cell[a] - c.origin[a] as f64) / vs;
                assert!(f >= 0.0, "cell {cell:?} below the grid");
                f.floor() as usize
            });
            // The cell is one of the voxel's split^3 cells, centre for centre.
            for a in 0..3 {
                let local = (cell[a] - c.origin[a] as f64 - idx[a] as f64 * vs) / read.res - 0.5;
                assert!(
                    (local - local.round()).abs() < 1e-3 && (local.round() as usize) < split,
                    "cell {cell:?} is not a cell centre of voxel {idx:?}"
                );
            }
            *out.entry(idx).or_insert(0) += 1;
        }
    }
    out
}

fn completion(scale: Scale) -> SceneCompletion {
    let dir = tempfile::tempdir().unwrap();
    let scan = read_scan(&common::fixture_file(dir.path(), "000000.bin")).unwrap();
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let opts = EngineOptions {
        threads: Some(2),
        scales: Some(vec![scale]),
        ..EngineOptions::default()
    };
    let engine = Engine::open_with(&models, &opts).unwrap();
    let input = voxelize(&scan, None, engine.grid()).unwrap();
    complete_grid(&engine, &input.grid, scale).unwrap()
}

/// Writes `c` as .bt, reads it with liboctomap, and checks cells, counts and bytes.
fn check(
    c: &SceneCompletion,
    options: &OctomapOptions,
    wanted: impl Fn(u8) -> bool,
) -> OctomapStats {
    let dir = tempfile::tempdir().unwrap();
    let bt = dir.path().join("scan.bt");
    let stats = write_octomap(c, options, &bt).unwrap();
    let read = read_with_liboctomap(&bt);
    assert!(
        (read.res - stats.resolution).abs() < 1e-12,
        "{} vs {stats:?}",
        read.res
    );
    assert_eq!((read.nodes, read.leaves.len()), (stats.nodes, stats.leaves));

    let d = c.dims;
    let want: BTreeMap<[usize; 3], usize> = c
        .labels
        .iter()
        .enumerate()
        .filter(|(_, &l)| wanted(l))
        .map(|(n, _)| {
            (
                [n / (d.y * d.z), (n / d.z) % d.y, n % d.z],
                stats.split.pow(3),
            )
        })
        .collect();
    assert_eq!(want.len(), stats.voxels);
    let got = voxels_of(&read, c, stats.split);
    assert_eq!(
        got.len(),
        want.len(),
        "voxels liboctomap holds vs the completion's"
    );
    assert!(
        got == want,
        "liboctomap's cells differ from the completion's voxels"
    );

    // liboctomap's own writer, fed every cell centre, writes the same file.
    let r = stats.resolution;
    let mut points = String::new();
    for idx in want.keys() {
        for n in 0..stats.split.pow(3) {
            let s = stats.split;
            let sub = [n % s, (n / s) % s, n / (s * s)];
            let p: [f64; 3] = std::array::from_fn(|a| {
                c.origin[a] as f64 + (idx[a] * s + sub[a]) as f64 * r + r / 2.0
            });
            points.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
        }
    }
    let theirs = dir.path().join("theirs.bt");
    let mut child = Command::new(checker())
        .arg("write")
        .arg(format!("{r}"))
        .arg(&theirs)
        .stdin(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(points.as_bytes())
        .unwrap();
    assert!(child.wait().unwrap().success());
    let (ours, theirs) = (std::fs::read(&bt).unwrap(), std::fs::read(&theirs).unwrap());
    assert!(
        ours == theirs,
        "liboctomap writes {} bytes for these cells, LMSC {}",
        theirs.len(),
        ours.len()
    );
    stats
}

#[test]
#[ignore = "octomap group: needs liboctomap-dev and g++ (scripts/test.sh runs it with --ignored)"]
fn a_real_scan_at_1_1_is_its_voxels_in_liboctomap() {
    let c = completion(Scale::S1_1);
    let s = check(&c, &OctomapOptions::default(), |l| l != 0);
    println!("1:1: {s:?}");
    assert_eq!((s.split, s.cells), (1, c.occupied()));
    assert!(s.voxels > 10_000, "{s:?}");
    // Real completions hold solid 2x2x2 blocks: pruning must have happened for the bytes to match.
    assert!(s.leaves < s.cells, "{s:?}");
}

#[test]
#[ignore = "octomap group: needs liboctomap-dev and g++ (scripts/test.sh runs it with --ignored)"]
fn a_real_scan_at_1_8_splits_each_voxel_into_cells_liboctomap_can_place() {
    let c = completion(Scale::S1_8);
    let s = check(&c, &OctomapOptions::default(), |l| l != 0);
    println!("1:8: {s:?}");
    // -2.0 m is five 0.4 m cells from 0: each 1.6 m voxel is 4^3 of them.
    assert_eq!((s.resolution, s.split), (0.4, 4));
    // Obstacles only (the default obstacle classes).
    let classes = lmsc_runtime::nav::DEFAULT_OBSTACLE_CLASSES;
    let only = OctomapOptions {
        classes: Some(classes.to_vec()),
    };
    let s = check(&c, &only, |l| classes.contains(&l));
    assert!(s.voxels > 0 && s.voxels < c.occupied(), "{s:?}");
}

#[test]
#[ignore = "octomap group: needs liboctomap-dev and g++ (scripts/test.sh runs it with --ignored)"]
fn an_empty_and_a_solid_completion_read_back_in_liboctomap() {
    let dims = GridDims::new(8, 8, 8);
    let mut c = SceneCompletion {
        scale: Scale::S1_1,
        dims,
        voxel_size: 0.2,
        origin: [0.0, -0.8, -0.8],
        labels: vec![0; dims.len()],
        input: None,
    };
    let s = check(&c, &OctomapOptions::default(), |l| l != 0);
    assert_eq!((s.nodes, s.leaves), (0, 0));
    // Solid: 512 voxels prune to 8 leaves of 0.8 m (the grid straddles 0 m on y and z).
    c.labels.fill(13);
    let s = check(&c, &OctomapOptions::default(), |l| l != 0);
    assert_eq!((s.cells, s.leaves), (512, 8), "{s:?}");
}
