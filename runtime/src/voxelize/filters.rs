//! The official input filters (3D range 2.5..=70 m, the ego-car box) and the f32 voxel indexing of
//! the reference voxelizer, so points on voxel boundaries land where they did there.

use crate::grid::{GridDims, GRID_ORIGIN, VOXEL_SIZE};

/// Points closer than this (3D range, sensor frame) are dropped.
pub const MIN_RANGE: f32 = 2.5;
/// Points farther than this are dropped.
pub const MAX_RANGE: f32 = 70.0;
/// `MIN_RANGE <= sqrt(r2) <= MAX_RANGE` with f32 rounding is exactly `MIN_RANGE2 <= r2 <= MAX_RANGE2`
/// (checked in the tests), which spares a square root per point.
const MIN_RANGE2: f32 = f32::from_bits(0x40c7_ffff);
const MAX_RANGE2: f32 = f32::from_bits(0x4599_2001);
/// Ego-car box, sensor frame, open bounds: points with `x` in (-2, 3) and `|y| < 2` are the car itself.
pub const EGO_X: (f32, f32) = (-2.0, 3.0);
/// Half-width of the ego-car box in y.
pub const EGO_HALF_Y: f32 = 2.0;

/// Why a point did not vote.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DropReason {
    NonFinite,
    Range,
    EgoCar,
    OutsideGrid,
}

/// The official input filters, applied in the point's own scan frame (before any transform).
#[inline]
pub fn filter_reason(p: [f32; 3]) -> Option<DropReason> {
    let [x, y, z] = p;
    if !(x.is_finite() && y.is_finite() && z.is_finite()) {
        return Some(DropReason::NonFinite);
    }
    let r2 = x * x + y * y + z * z;
    if !(MIN_RANGE2..=MAX_RANGE2).contains(&r2) {
        return Some(DropReason::Range);
    }
    if x > EGO_X.0 && x < EGO_X.1 && y.abs() < EGO_HALF_Y {
        return Some(DropReason::EgoCar);
    }
    None
}

/// Linear file-layout index of the voxel holding `p` (grid frame, metres), or `None` outside the grid.
/// The arithmetic is f32 like the reference, so points on voxel boundaries land where they did there.
#[inline]
pub fn point_to_voxel(p: [f32; 3], dims: GridDims) -> Option<usize> {
    let i = axis_index(p[0], GRID_ORIGIN[0], dims.x)?;
    let j = axis_index(p[1], GRID_ORIGIN[1], dims.y)?;
    let k = axis_index(p[2], GRID_ORIGIN[2], dims.z)?;
    Some(dims.index(i, j, k))
}

/// `floor((v - o) / h)` if it lies in `0..n`. For `t >= 0` truncation equals floor, and
/// `0 <= floor(t) < n` iff `0 <= t < n`, so no (libm) floor call is needed; NaN fails both tests.
#[inline(always)]
fn axis_index(v: f32, o: f32, n: usize) -> Option<usize> {
    let t = (v - o) / VOXEL_SIZE;
    if t >= 0.0 && t < n as f32 {
        Some(t as usize)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filters() {
        assert_eq!(filter_reason([10.0, 0.0, 0.0]), None);
        assert_eq!(filter_reason([2.4, 0.0, 0.0]), Some(DropReason::Range));
        assert_eq!(filter_reason([70.5, 0.0, 0.0]), Some(DropReason::Range));
        // 3D range: 1.5 m horizontal but 2.6 m in 3D is kept by range, then the car box drops it.
        assert_eq!(filter_reason([1.5, 0.0, 2.124]), Some(DropReason::EgoCar));
        assert_eq!(filter_reason([2.9, 1.9, 0.0]), Some(DropReason::EgoCar));
        assert_eq!(filter_reason([3.0, 1.9, 0.0]), None);
        assert_eq!(filter_reason([2.9, 2.0, 0.0]), None);
        assert_eq!(filter_reason([-2.5, 0.0, 0.0]), None);
        assert_eq!(
            filter_reason([f32::NAN, 0.0, 0.0]),
            Some(DropReason::NonFinite)
        );
        assert_eq!(
            filter_reason([5.0, f32::INFINITY, 0.0]),
            Some(DropReason::NonFinite)
        );
    }

    #[test]
    fn squared_range_bounds_equal_sqrt_test() {
        let in_range = |r2: f32| (MIN_RANGE..=MAX_RANGE).contains(&r2.sqrt());
        for bound in [MIN_RANGE2, MAX_RANGE2] {
            let mut v = bound;
            for _ in 0..64 {
                v = v.next_down();
            }
            for _ in 0..128 {
                assert_eq!(
                    (MIN_RANGE2..=MAX_RANGE2).contains(&v),
                    in_range(v),
                    "r2 = {v:e}"
                );
                v = v.next_up();
            }
        }
        assert!(in_range(MIN_RANGE2) && !in_range(MIN_RANGE2.next_down()));
        assert!(in_range(MAX_RANGE2) && !in_range(MAX_RANGE2.next_up()));
    }

    #[test]
    fn voxel_indexing() {
        let d = GridDims::SEMANTIC_KITTI;
        assert_eq!(point_to_voxel([0.0, -25.6, -2.0], d), Some(0));
        assert_eq!(
            point_to_voxel([0.1, 0.0, 0.0], d),
            Some(d.index(0, 128, 10))
        );
        assert_eq!(point_to_voxel([51.19, 25.59, 4.39], d), Some(d.len() - 1));
        assert_eq!(point_to_voxel([51.2, 0.0, 0.0], d), None);
        assert_eq!(point_to_voxel([-0.01, 0.0, 0.0], d), None);
        assert_eq!(point_to_voxel([1.0, 0.0, 4.4], d), None);
        assert_eq!(point_to_voxel([1.0, f32::NAN, 0.0], d), None);
    }
}
