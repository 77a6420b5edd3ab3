//! The voxelizer on scans no sensor should produce: points 1e30 m away, NaN and infinite coordinates,
//! empty scans, points on every filter boundary, and a 10-million-point scan, in both modes (plain and
//! labelled). Each drop must land in the right counter and the grid must hold exactly the expected voxels.

use lmsc_runtime::grid::{GridDims, GRID_ORIGIN, VOXEL_SIZE};
use lmsc_runtime::voxelize::{voxelize, VoxelizeStats};
use std::collections::HashSet;
use std::time::Instant;

const DIMS: GridDims = GridDims::SEMANTIC_KITTI;

/// The centre of voxel (i, j, k): far from every voxel boundary, so its index is unambiguous.
fn centre(i: usize, j: usize, k: usize) -> [f32; 4] {
    let c = |n: usize, o: f32| o + (n as f32 + 0.5) * VOXEL_SIZE;
    [
        c(i, GRID_ORIGIN[0]),
        c(j, GRID_ORIGIN[1]),
        c(k, GRID_ORIGIN[2]),
        0.5,
    ]
}

/// Voxels whose centres pass every filter: x 3.6..51 m (beyond the ego box), |y| <= 20 m, within 70 m.
fn kept_voxel(n: usize) -> (usize, usize, usize) {
    (18 + n % 230, 28 + (n / 230) % 200, (n / 46_000) % 32)
}

fn occupied(grid: &[u8]) -> HashSet<usize> {
    grid.iter()
        .enumerate()
        .filter(|(_, &v)| v != 0)
        .map(|(i, _)| i)
        .collect()
}

fn both_modes(points: &[[f32; 4]]) -> [lmsc_runtime::voxelize::Voxelized; 2] {
    // Labels 10 (car) everywhere, so in labelled mode every voxel with points is occupied too.
    let labels = vec![10u32; points.len()];
    [
        voxelize(points, None, DIMS).unwrap(),
        voxelize(points, Some(&labels), DIMS).unwrap(),
    ]
}

#[test]
fn empty_scan_gives_an_empty_grid() {
    for v in both_modes(&[]) {
        assert_eq!(v.grid.len(), DIMS.len());
        assert!(v.grid.iter().all(|&x| x == 0));
        assert_eq!(v.stats, VoxelizeStats::default());
    }
}

#[test]
fn far_and_non_finite_points_are_dropped_by_reason() {
    let good = centre(100, 128, 10);
    let far = [
        [1e30, 0.0, 0.0, 0.0],
        [-1e30, 1e30, -1e30, 0.0],
        [f32::MAX, f32::MAX, f32::MAX, 0.0],
        [0.0, 0.0, f32::MIN, 0.0],
        // Finite, in range of f32 squares, still beyond 70 m.
        [1e19, 0.0, 0.0, 0.0],
        [70.001, 0.0, 0.0, 0.0],
    ];
    let non_finite = [
        [f32::NAN, 10.0, 0.0, 0.0],
        [10.0, f32::NAN, 0.0, 0.0],
        [10.0, 0.0, f32::NAN, 0.0],
        [f32::INFINITY, 0.0, 0.0, 0.0],
        [10.0, f32::NEG_INFINITY, 0.0, 0.0],
        [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::NAN],
    ];
    // Only the coordinates matter: a NaN or infinite intensity keeps its point.
    let odd_intensity = [
        [good[0], good[1], good[2], f32::NAN],
        [good[0], good[1], good[2], f32::INFINITY],
    ];
    let near = [
        [0.0, 0.0, 0.0, 0.0],
        [1e-40, -1e-40, 0.0, 0.0],
        [-0.0, 2.4, 0.0, 0.0],
    ];
    let mut points = vec![good];
    points.extend(far);
    points.extend(non_finite);
    points.extend(odd_intensity);
    points.extend(near);
    for v in both_modes(&points) {
        let s = v.stats;
        assert_eq!(s.points, points.len());
        assert_eq!(s.dropped_non_finite, non_finite.len(), "{s:?}");
        assert_eq!(s.dropped_range, far.len() + near.len(), "{s:?}");
        assert_eq!(s.kept, 3, "{s:?}");
        assert_eq!(s.dropped_ego_car + s.dropped_outside_grid, 0, "{s:?}");
        assert_eq!(occupied(&v.grid), HashSet::from([DIMS.index(100, 128, 10)]));
        assert_eq!(s.occupied, 1);
    }
}

#[test]
fn filter_boundaries() {
    let points = [
        // Range: 2.5 m and 70 m are kept (inclusive), just inside the grid in y and z.
        [2.5, 0.0, 0.0, 0.0],
        [70.0, 0.0, 0.0, 0.0],
        // Ego box is open: x = 3 and |y| = 2 are outside it (and in range, in the grid).
        [3.0, 0.1, 0.0, 0.0],
        [2.9, 2.0, 0.0, 0.0],
        [2.9, 1.99, 0.0, 0.0],
        // Grid: x < 0 and y >= 25.6 m fall outside; x = 0 and y = -25.6 are the first voxel.
        [-5.0, 0.0, 0.0, 0.0],
        [10.0, 25.6, 0.0, 0.0],
        [0.0, -25.6, 0.0, 0.0],
        [10.0, 0.0, -2.0, 0.0],
        [10.0, 0.0, 4.4, 0.0],
    ];
    for v in both_modes(&points) {
        let s = v.stats;
        // 2.5 m lies in the ego box (x in (-2, 3), y = 0); 70 m lies beyond the grid's 51.2 m in x.
        assert_eq!(s.dropped_range, 0, "{s:?}");
        assert_eq!(s.dropped_ego_car, 2, "{s:?}");
        assert_eq!(s.dropped_outside_grid, 4, "{s:?}");
        assert_eq!(s.kept, 4, "{s:?}");
        let expect = HashSet::from([
            DIMS.index(15, 128, 10),
            DIMS.index(14, 138, 10),
            DIMS.index(0, 0, 10),
            DIMS.index(50, 128, 0),
        ]);
        assert_eq!(occupied(&v.grid), expect);
    }
}

#[test]
fn labels_of_another_length_are_an_error() {
    let points = vec![centre(100, 100, 3); 4];
    let e = voxelize(&points, Some(&[10, 10, 10]), DIMS).unwrap_err();
    assert!(
        format!("{e:#}").contains("3 point labels for 4 points"),
        "{e:#}"
    );
}

/// A 10M-point scan (a real HDL-64E scan has ~120k): 7M points in 1.47M distinct voxels, the rest spread
/// over every drop reason. Counts must be exact; the time is printed (see --nocapture), not asserted.
#[test]
fn ten_million_points() {
    const N: usize = 10_000_000;
    let t0 = Instant::now();
    let mut expect = VoxelizeStats {
        points: N,
        ..Default::default()
    };
    let mut voxels = vec![0u8; DIMS.len()];
    let points: Vec<[f32; 4]> = (0..N)
        .map(|n| match n % 20 {
            0..14 => {
                let (i, j, k) = kept_voxel(n / 20 * 14 + n % 20);
                voxels[DIMS.index(i, j, k)] = 1;
                expect.kept += 1;
                centre(i, j, k)
            }
            14 | 15 => {
                expect.dropped_range += 1;
                if n % 40 < 20 {
                    [80.0 + (n % 1000) as f32, 0.0, 0.0, 0.0]
                } else {
                    [1e30, -1e30, 0.0, 0.0]
                }
            }
            16 => {
                expect.dropped_ego_car += 1;
                [2.8, (n % 300) as f32 / 100.0 - 1.5, 1.5, 0.0]
            }
            17 => {
                expect.dropped_outside_grid += 1;
                [-10.0 - (n % 50) as f32, 0.0, 0.0, 0.0]
            }
            18 => {
                expect.dropped_non_finite += 1;
                [f32::NAN, 1.0, 1.0, 0.0]
            }
            _ => {
                expect.dropped_non_finite += 1;
                [10.0, f32::INFINITY, f32::NEG_INFINITY, 0.0]
            }
        })
        .collect();
    expect.occupied = voxels.iter().filter(|&&v| v == 1).count();
    let built = t0.elapsed();
    let labels = vec![10u32; N];
    let t1 = Instant::now();
    let plain = voxelize(&points, None, DIMS).unwrap();
    let t_plain = t1.elapsed();
    let t2 = Instant::now();
    let labelled = voxelize(&points, Some(&labels), DIMS).unwrap();
    let t_labelled = t2.elapsed();
    eprintln!(
        "10M points: built in {built:.2?}; voxelize {t_plain:.2?} plain, {t_labelled:.2?} labelled \
         ({} voxels occupied)",
        expect.occupied
    );
    for v in [plain, labelled] {
        assert_eq!(v.stats, expect);
        assert!(
            v.grid == voxels,
            "the grid differs from the voxels the points were put in"
        );
    }
}
