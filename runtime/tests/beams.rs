//! Rings recovered from real KITTI scan order (`lmsc_runtime::beams`): 64 rings of plausible sizes
//! whose elevation falls ring by ring, on the fixture scans and on every shared sequence.

mod common;

use lmsc_runtime::beams::{keep_layers, Rings};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::voxelize;
use std::path::Path;

/// Median elevation (degrees) of each ring.
fn ring_elevations(points: &[[f32; 4]], rings: &Rings) -> Vec<f32> {
    let mut per: Vec<Vec<f32>> = vec![Vec::new(); rings.count()];
    for (p, &r) in points.iter().zip(rings.ring_of_points()) {
        per[r as usize].push(p[2].atan2(p[0].hypot(p[1])).to_degrees());
    }
    per.into_iter()
        .map(|mut e| {
            e.sort_by(f32::total_cmp);
            e[e.len() / 2]
        })
        .collect()
}

/// The checks every real HDL-64E scan must pass; returns the ring sizes.
fn check_scan(name: &str, points: &[[f32; 4]]) -> Vec<usize> {
    let rings = Rings::from_scan_order(points).unwrap();
    assert_eq!(rings.count(), 64, "{name}");
    let sizes = rings.sizes();
    // 2,083 firings per turn at 10 Hz; the top rings lose returns to the sky.
    assert!(
        sizes.iter().all(|&s| (900..=2400).contains(&s)),
        "{name}: ring sizes {sizes:?}"
    );
    let el = ring_elevations(points, &rings);
    assert!(
        el.windows(2).all(|w| w[1] < w[0]),
        "{name}: elevation must fall ring by ring (top ring first): {el:?}"
    );
    // The HDL-64E's field of view: about +2 to -24.9 degrees.
    assert!(
        el[0] > 0.5 && el[0] < 3.5 && el[63] < -22.0 && el[63] > -26.0,
        "{name}: {el:?}"
    );
    sizes
}

#[test]
fn fixture_scans_have_64_rings() {
    let dir = tempfile::tempdir().unwrap();
    for frame in ["000000", "000005"] {
        let scan = read_scan(&common::fixture_file(dir.path(), &format!("{frame}.bin"))).unwrap();
        let sizes = check_scan(frame, &scan);
        println!("{frame}: {} points, ring sizes {sizes:?}", scan.len());
        // Fewer layers, fewer occupied voxels; all 64 the same grid.
        let dims = GridDims::SEMANTIC_KITTI;
        let full = voxelize(&scan, None, dims).unwrap();
        let mut last = usize::MAX;
        for layers in [64, 32, 16, 8] {
            let s = keep_layers(&scan, None, None, layers).unwrap();
            let v = voxelize(&s.points, None, dims).unwrap();
            if layers == 64 {
                assert_eq!(v.grid, full.grid);
            }
            assert!(v.stats.occupied < last, "{frame}: {layers} layers");
            last = v.stats.occupied;
        }
    }
}

#[test]
#[ignore = "shared-data group: needs ../shared/data/semantickitti-mini (scripts/test.sh runs it when present)"]
fn every_shared_scan_has_64_rings() {
    let shared = std::env::var("LMSC_SHARED").unwrap_or_else(|_| "../shared".into());
    let mini = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(shared)
        .join("data/semantickitti-mini");
    assert!(
        mini.join("unpack.sh").is_file(),
        "missing {}",
        mini.display()
    );
    let dest = tempfile::tempdir().unwrap();
    let status = std::process::Command::new("bash")
        .arg(mini.join("unpack.sh"))
        .arg(dest.path())
        .status()
        .unwrap();
    assert!(status.success(), "unpack.sh failed (it needs xz-utils)");
    let mut scans = 0;
    for seq in ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"] {
        let dir = dest.path().join("sequences").join(seq).join("velodyne");
        let mut files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        assert_eq!(files.len(), 10, "{}", dir.display());
        for f in files {
            let name = format!("{seq}/{}", f.file_name().unwrap().to_string_lossy());
            check_scan(&name, &read_scan(&f).unwrap());
            scans += 1;
        }
    }
    assert_eq!(scans, 100);
}
