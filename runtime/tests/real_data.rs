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
