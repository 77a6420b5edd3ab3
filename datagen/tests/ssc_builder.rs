//! The label builder on hand-made sequences: a wall in front of the sensor, and bad inputs.

use lmsc_datagen::ssc_labels::{build_sequence, SscOptions};
use lmsc_runtime::formats::poses::{write_calib, write_poses, Calib, Mat4};
use lmsc_runtime::formats::velodyne::{write_point_labels, write_scan};
use lmsc_runtime::formats::voxel::{read_labels_raw, read_packed};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti;
use std::path::Path;

const DIMS: GridDims = GridDims::new(64, 64, 16);
const IDENTITY: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// A 5 m x 3 m wall 6 m ahead (building, 50) and a patch of road below the sensor (40), seen by
/// `scans` identical scans from the same place (the sequence's poses are all identity).
fn wall_sequence(dir: &Path, scans: usize) -> kitti::Sequence {
    let tree = kitti::Sequence::at(dir);
    std::fs::create_dir_all(tree.velodyne()).unwrap();
    std::fs::create_dir_all(tree.labels()).unwrap();
    let mut pts = Vec::new();
    let mut labels = Vec::new();
    for iy in 0..50 {
        for iz in 0..30 {
            pts.push([6.05, -2.5 + iy as f32 * 0.1, -1.5 + iz as f32 * 0.1, 0.5]);
            labels.push(50u32 | 7 << 16);
        }
    }
    for ix in 0..40 {
        for iy in 0..20 {
            pts.push([3.05 + ix as f32 * 0.07, -1.0 + iy as f32 * 0.1, -1.73, 0.2]);
            labels.push(40);
        }
    }
    for t in 0..scans {
        let frame = kitti::frame_name(t);
        write_scan(&tree.scan(&frame), &pts).unwrap();
        write_point_labels(&tree.point_labels(&frame), &labels).unwrap();
    }
    write_poses(&tree.poses(), &vec![IDENTITY; scans]).unwrap();
    write_calib(&tree.calib(), &Calib { tr: IDENTITY }).unwrap();
    tree
}

fn opts() -> SscOptions {
    SscOptions {
        grid: DIMS,
        threads: 1,
        ..Default::default()
    }
}

#[test]
fn wall_occludes_what_is_behind_it() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("00");
    let tree = wall_sequence(&seq, 2);
    let s = build_sequence(&seq, &opts(), false).unwrap();
    assert_eq!(s.frames, vec![0]);
    let file = |ext| tree.voxel_file("000000", ext);
    let bin = read_packed(&file("bin"), DIMS).unwrap();
    let label = read_labels_raw(&file("label"), DIMS).unwrap();
    let occ = read_packed(&file("occluded"), DIMS).unwrap();
    let inv = read_packed(&file("invalid"), DIMS).unwrap();
    // Grid: x from 0, y from -6.4, z from -2; 0.2 m voxels. The wall is at x index 30.
    let at = |x: f32, y: f32, z: f32| {
        DIMS.index(
            (x / 0.2) as usize,
            ((y + 6.4) / 0.2) as usize,
            ((z + 2.0) / 0.2) as usize,
        )
    };
    let wall = at(6.05, 0.05, 0.05);
    assert_eq!(
        (bin[wall], label[wall], occ[wall], inv[wall]),
        (1, 50, 1, 0)
    );
    let road = at(4.0, 0.05, -1.73);
    assert_eq!((bin[road], label[road]), (1, 40));
    // Straight behind the wall: hidden from the only view point, so occluded and invalid.
    for x in [7.0, 9.0, 12.0] {
        let v = at(x, 0.05, 0.05);
        assert_eq!(
            (bin[v], occ[v], inv[v]),
            (0, 1, 1),
            "behind the wall at x = {x}"
        );
    }
    // Between the sensor and the wall: seen free.
    let front = at(4.0, 0.05, 0.05);
    assert_eq!((occ[front], inv[front]), (0, 0));
    // Beside the wall's shadow, at sensor height: seen free.
    let side = at(9.0, 5.0, 0.05);
    assert_eq!((occ[side], inv[side]), (0, 0));
    // Under the road patch: unobserved.
    let under = at(4.0, 0.05, -1.95);
    assert_eq!(inv[under], 1);
    assert!(
        inv.iter().zip(&bin).all(|(&i, &b)| !(i == 1 && b == 1)),
        "invalid and occupied overlap"
    );
}

fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = walk(dir).into_iter().collect();
    v.sort();
    v
}

fn walk(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p.to_string_lossy().into_owned());
        }
    }
    out
}

#[test]
fn missing_poses_is_a_clear_error_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("00");
    let tree = wall_sequence(&seq, 2);
    std::fs::remove_file(tree.poses()).unwrap();
    let before = listing(&seq);
    let e = format!("{:#}", build_sequence(&seq, &opts(), false).unwrap_err());
    assert!(
        e.contains("poses.txt") && e.contains("does not exist"),
        "{e}"
    );
    assert_eq!(listing(&seq), before);
    assert!(!tree.voxels().exists());
}

#[test]
fn label_count_mismatch_names_the_file_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("00");
    let tree = wall_sequence(&seq, 7);
    // The last scan's labels lose a point: found before any frame is written.
    let bad = tree.point_labels("000006");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() - 4]).unwrap();
    let e = format!("{:#}", build_sequence(&seq, &opts(), false).unwrap_err());
    assert!(e.contains("000006.label") && e.contains("points"), "{e}");
    assert!(!tree.voxels().exists(), "no output may be written");

    // Fewer poses than scans.
    std::fs::write(&bad, &bytes).unwrap();
    write_poses(&tree.poses(), &vec![IDENTITY; 6]).unwrap();
    let e = format!("{:#}", build_sequence(&seq, &opts(), false).unwrap_err());
    assert!(e.contains("6 poses") && e.contains("7 scans"), "{e}");
    assert!(!tree.voxels().exists());

    // More poses than scans is a partial copy (the first scans, numbered from 000000) and is accepted;
    // with the numbering broken it is an error again.
    write_poses(&tree.poses(), &vec![IDENTITY; 8]).unwrap();
    assert_eq!(
        build_sequence(&seq, &opts(), false).unwrap().frames,
        vec![0, 5]
    );
    std::fs::remove_dir_all(tree.voxels()).unwrap();
    std::fs::rename(tree.scan("000006"), tree.scan("000009")).unwrap();
    std::fs::rename(&bad, tree.point_labels("000009")).unwrap();
    let e = format!("{:#}", build_sequence(&seq, &opts(), false).unwrap_err());
    assert!(e.contains("8 poses") && e.contains("7 scans"), "{e}");
    assert!(!tree.voxels().exists());
}

/// A post (pole, 80) 3 m ahead that only the first of three scans sees (it was removed, or the later
/// scans lost it to occlusion): with `past_scans` the last frame's target holds it, without it does not.
#[test]
fn a_voxel_seen_only_in_a_past_scan_is_labelled() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("00");
    let tree = wall_sequence(&seq, 3);
    let post = [3.05f32, 3.05, 0.05];
    let first = tree.scan("000000");
    let mut pts = lmsc_runtime::formats::velodyne::read_scan(&first).unwrap();
    let mut labels = std::fs::read(tree.point_labels("000000")).unwrap();
    for k in 0..5 {
        pts.push([post[0], post[1], post[2] + 0.01 * k as f32, 0.3]);
        labels.extend_from_slice(&80u32.to_le_bytes());
    }
    write_scan(&first, &pts).unwrap();
    std::fs::write(tree.point_labels("000000"), labels).unwrap();
    let v = DIMS.index(
        (post[0] / 0.2) as usize,
        ((post[1] + 6.4) / 0.2) as usize,
        ((post[2] + 2.0) / 0.2) as usize,
    );
    let label_of = |past: usize, out: &str| {
        let o = SscOptions {
            stride: 1,
            past_scans: past,
            out_dir: Some(tmp.path().join(out)),
            ..opts()
        };
        let s = build_sequence(&seq, &o, false).unwrap();
        assert_eq!(s.frames, vec![0, 1, 2]);
        let dir = tmp.path().join(out);
        let l = |f: &str| read_labels_raw(&kitti::frame_file(&dir, f, "label"), DIMS).unwrap()[v];
        let bin = read_packed(&kitti::frame_file(&dir, "000002", "bin"), DIMS).unwrap()[v];
        (l("000000"), l("000002"), bin)
    };
    // Future only (SemanticKITTI): frame 0 sees its own post, frame 2 (anchor-only window) does not.
    assert_eq!(label_of(0, "future"), (80, 0, 0));
    // Past and future: frame 2 takes the post from scan 0; its input (scan 2 alone) stays empty there.
    assert_eq!(label_of(2, "both"), (80, 80, 0));
}
