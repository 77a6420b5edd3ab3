//! The voxelizer against official SemanticKITTI inputs (sequence 00, frames 0 and 5; v1.0 files).

mod common;

use lmsc_runtime::formats::velodyne::{read_point_labels, read_scan};
use lmsc_runtime::formats::voxel::{read_occupancy, Release};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::voxelize;

fn iou(a: &[u8], b: &[u8]) -> (f64, usize) {
    let (mut inter, mut union, mut diff) = (0usize, 0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        inter += (x != 0 && y != 0) as usize;
        union += (x != 0 || y != 0) as usize;
        diff += ((x != 0) != (y != 0)) as usize;
    }
    (inter as f64 / union as f64, diff)
}

#[test]
fn voxelizer_reproduces_official_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let dims = GridDims::SEMANTIC_KITTI;
    // voxelizer.md §8/§12: labelled rule 0 differing voxels; "any point" adds 33 (frame 0) and 20 (frame 5).
    for (frame, any_point_extra) in [("000000", 33), ("000005", 20)] {
        let scan = read_scan(&common::fixture_file(dir.path(), &format!("{frame}.bin"))).unwrap();
        let labels = read_point_labels(
            &common::fixture_file(dir.path(), &format!("{frame}.label")),
            scan.len(),
        )
        .unwrap();
        let official_path = common::fixture_file(dir.path(), &format!("{frame}.voxels.bin"));
        let official = read_occupancy(&official_path, dims, Release::V1_0).unwrap();
        let as_is = read_occupancy(&official_path, dims, Release::V1_1).unwrap();

        let labelled = voxelize(&scan, Some(&labels), dims).unwrap();
        let plain = voxelize(&scan, None, dims).unwrap();
        let (iou_l, diff_l) = iou(&labelled.grid, &official);
        let (iou_p, diff_p) = iou(&plain.grid, &official);
        let (iou_unshifted, _) = iou(&labelled.grid, &as_is);
        println!(
            "frame {frame}: {} points, labelled IoU {iou_l:.5} ({diff_l} voxels differ), \
             any-point IoU {iou_p:.5} ({diff_p} differ), without the v1.0 shift {iou_unshifted:.3}; {:?}",
            scan.len(),
            labelled.stats
        );
        assert!(iou_l >= 0.98, "frame {frame}: labelled IoU {iou_l}");
        assert_eq!(
            diff_l, 0,
            "frame {frame}: the labelled rule should reproduce the file exactly"
        );
        assert_eq!(
            diff_p, any_point_extra,
            "frame {frame}: any-point extra voxels"
        );
        assert!(iou_p >= 0.98, "frame {frame}: any-point IoU {iou_p}");
        // The shift matters: unshifted files barely overlap (voxelizer.md §11).
        assert!(
            iou_unshifted < 0.5,
            "frame {frame}: unshifted IoU {iou_unshifted}"
        );
        // Any-point occupancy is the labelled one plus exactly the voxels whose majority was label 0.
        assert!(labelled.grid.iter().zip(&plain.grid).all(|(&l, &p)| l <= p));
        assert_eq!(
            plain.stats.occupied,
            labelled.stats.occupied + labelled.stats.majority_unlabeled
        );
        assert_eq!(labelled.stats.kept, plain.stats.kept);
    }
}

/// A real v1.0 frame read as v1.1 draws one notice naming `--release v1.0` from `eval`; the same frame
/// shifted to v1.1, or read with `--release v1.0`, draws none.
#[test]
fn v1_0_files_read_as_v1_1_are_named_once() {
    use lmsc_runtime::formats::voxel::{read_packed, write_packed};
    let dir = tempfile::tempdir().unwrap();
    let dims = GridDims::SEMANTIC_KITTI;
    let official = common::fixture_file(dir.path(), "000000.voxels.bin");
    let shifted = read_occupancy(&official, dims, Release::V1_0).unwrap();
    let as_stored = read_packed(&official, dims).unwrap();
    let make = |root: &std::path::Path, bin: &[u8]| {
        let vox = root.join("sequences/00/voxels");
        let pred = root.join("sequences/00/predictions");
        std::fs::create_dir_all(&vox).unwrap();
        std::fs::create_dir_all(&pred).unwrap();
        for stem in ["000000", "000005"] {
            write_packed(&vox.join(format!("{stem}.bin")), bin, dims).unwrap();
            // Nothing invalid in layer 0 either way: the .bin alone must decide here.
            write_packed(
                &vox.join(format!("{stem}.invalid")),
                &vec![0u8; dims.len()],
                dims,
            )
            .unwrap();
            std::fs::write(vox.join(format!("{stem}.label")), vec![0u8; 2 * dims.len()]).unwrap();
            std::fs::write(
                pred.join(format!("{stem}.label")),
                vec![0u8; 2 * dims.len()],
            )
            .unwrap();
        }
    };
    let eval = |root: &std::path::Path, release: &str| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
            .args(["eval", "--data"])
            .arg(root)
            .args(["--sequences", "00", "--release", release])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let (old, new) = (dir.path().join("v10"), dir.path().join("v11"));
    make(&old, &as_stored);
    make(&new, &shifted);
    let err = eval(&old, "v1.1");
    assert_eq!(err.matches("--release v1.0").count(), 1, "{err}");
    assert!(err.contains("all 2 ground-truth frames"), "{err}");
    assert_eq!(eval(&old, "v1.0"), "");
    assert_eq!(
        eval(&new, "v1.1"),
        "",
        "a v1.1 real frame has voxels in layer 0"
    );
}
