//! LiDAR scan -> input occupancy grid, reproducing how the SemanticKITTI `.bin` inputs were made
//! (`voxelizer.md` §5, §6, §8): 3D range 2.5..=70 m, ego-car box removed, f32 voxel indexing from
//! [`GRID_ORIGIN`](crate::grid::GRID_ORIGIN), and, when per-point labels exist, "occupied iff the voxel's majority raw label is
//! non-zero" (ties to the smaller id), which reproduces the released files exactly. Without labels any
//! point makes its voxel occupied. Output is in the v1.1 convention and file layout.
//!
//! Files: `filters` (the official filters and voxel indexing), `votes` (majority labels), `pose` (the
//! sensor-to-grid transform); here the one per-point rule ([`voxel_of`]) and the passes over a scan.

mod filters;
mod pose;
mod votes;

pub use filters::{
    filter_reason, point_to_voxel, DropReason, EGO_HALF_Y, EGO_X, MAX_RANGE, MIN_RANGE,
};
pub use pose::SensorPose;
pub use votes::{majority_label, LabelVotes, VoxelVote};

use crate::error::{bail, invalid, Result};
use crate::formats::velodyne::semantic;
use crate::grid::GridDims;
use votes::{resolve_labelled, Kept, LabelCodes, MIXED};

/// What happened to the points of one scan.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct VoxelizeStats {
    pub points: usize,
    /// Points that landed in the grid and voted.
    pub kept: usize,
    pub dropped_non_finite: usize,
    pub dropped_range: usize,
    pub dropped_ego_car: usize,
    pub dropped_outside_grid: usize,
    /// Voxels set in the output grid.
    pub occupied: usize,
    /// Voxels that held points but stayed empty because their majority label was 0 (labelled mode only).
    pub majority_unlabeled: usize,
}

/// An input occupancy grid (0/1 per voxel, file layout, v1.1) and how it was made.
#[derive(Clone, Debug)]
pub struct Voxelized {
    pub dims: GridDims,
    pub grid: Vec<u8>,
    pub stats: VoxelizeStats,
}

/// Points as a voxelizer input: anything that can hand out (x, y, z) in the sensor frame, in order.
/// Both the `.bin` scans and [`crate::formats::pointcloud2`] messages go through the same per-point code
/// ([`voxel_of`]) this way, so their grids agree by construction and neither copies points first.
pub trait PointSource {
    /// Number of points `for_each_xyz` visits (including ones the filters drop).
    fn num_points(&self) -> usize;
    /// Calls `f` with every point's (x, y, z), sensor frame, metres.
    fn for_each_xyz(&self, f: impl FnMut([f32; 3]));
}

impl PointSource for [[f32; 4]] {
    fn num_points(&self) -> usize {
        self.len()
    }

    #[inline]
    fn for_each_xyz(&self, mut f: impl FnMut([f32; 3])) {
        for p in self {
            f([p[0], p[1], p[2]]);
        }
    }
}

/// Where one sensor-frame point goes: the official filters in the sensor frame (as the reference applies
/// them before any transform), then the pose, then the grid cell. The one per-point rule of every input.
#[inline(always)]
pub fn voxel_of(
    p: [f32; 3],
    pose: Option<&SensorPose>,
    dims: GridDims,
) -> Result<usize, DropReason> {
    if let Some(r) = filter_reason(p) {
        return Err(r);
    }
    let g = match pose {
        Some(t) => t.apply(p),
        None => p,
    };
    point_to_voxel(g, dims).ok_or(DropReason::OutsideGrid)
}

/// Voxelizes one scan in its own sensor frame. `labels`, if given, are the scan's per-point u32 labels.
pub fn voxelize(points: &[[f32; 4]], labels: Option<&[u32]>, dims: GridDims) -> Result<Voxelized> {
    voxelize_source(points, labels, None, dims)
}

/// [`voxelize`] for any [`PointSource`], with an optional sensor-to-grid pose (`None` or the identity:
/// the sensor frame is the grid frame).
pub fn voxelize_source<S: PointSource + ?Sized>(
    points: &S,
    labels: Option<&[u32]>,
    pose: Option<&SensorPose>,
    dims: GridDims,
) -> Result<Voxelized> {
    let n_points = points.num_points();
    if let Some(l) = labels {
        if l.len() != n_points {
            bail!(invalid!(
                "{} point labels for {} points: the label file must match the scan",
                l.len(),
                n_points
            ));
        }
    }
    let pose = pose.filter(|p| !p.is_identity());
    let mut stats = VoxelizeStats {
        points: n_points,
        ..Default::default()
    };
    let mut grid = vec![0u8; dims.len()];
    let visited = match labels {
        None => {
            let mut occupied = 0;
            let visited = for_each_kept(points, pose, dims, &mut stats, |_, v| {
                occupied += (grid[v] == 0) as usize;
                grid[v] = 1;
            });
            stats.occupied = occupied;
            visited
        }
        Some(labels) => {
            // Most voxels hold points of a single label, so the grid bytes first track "one label so
            // far" per voxel and only the points of mixed voxels go through the sorting vote.
            if u32::try_from(dims.len()).is_err() {
                bail!(invalid!(
                    "grid {dims} has more than 2^32 voxels; labelled voxelization needs fewer"
                ));
            }
            let mut kept: Vec<(u32, u16)> = Vec::with_capacity(n_points);
            let mut touched: Vec<u32> = Vec::with_capacity(n_points / 4);
            let mut codes = LabelCodes::new();
            let mut out_of_codes = false;
            let visited = for_each_kept(points, pose, dims, &mut stats, |n, v| {
                // `get`: a source that visits more points than it declared is caught below, not here.
                let l = semantic(labels.get(n).copied().unwrap_or(0));
                kept.push((v as u32, l));
                match codes.code(l) {
                    Some(c) => {
                        let st = grid[v];
                        if st == 0 {
                            touched.push(v as u32);
                        }
                        grid[v] = if st == 0 || st == c { c } else { MIXED };
                    }
                    None => out_of_codes = true,
                }
            });
            let lists = Kept {
                kept: &kept,
                touched: &touched,
            };
            resolve_labelled(lists, &codes, out_of_codes, &mut grid, &mut stats);
            visited
        }
    };
    if visited != n_points {
        bail!(invalid!(
            "the point source declared {n_points} points but visited {visited}"
        ));
    }
    Ok(Voxelized { dims, grid, stats })
}

/// Applies the input filters, the pose and the grid bounds, counting drops, and calls
/// `f(point index, voxel)` for every point that lands in the grid.
#[inline(always)]
fn for_each_kept<S: PointSource + ?Sized>(
    points: &S,
    pose: Option<&SensorPose>,
    dims: GridDims,
    stats: &mut VoxelizeStats,
    mut f: impl FnMut(usize, usize),
) -> usize {
    let mut n = 0usize;
    points.for_each_xyz(|xyz| {
        match voxel_of(xyz, pose, dims) {
            Ok(v) => {
                stats.kept += 1;
                f(n, v);
            }
            Err(DropReason::NonFinite) => stats.dropped_non_finite += 1,
            Err(DropReason::Range) => stats.dropped_range += 1,
            Err(DropReason::EgoCar) => stats.dropped_ego_car += 1,
            Err(DropReason::OutsideGrid) => stats.dropped_outside_grid += 1,
        }
        n += 1;
    });
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The single-label shortcut (few labels) and the all-points vote (more labels than codes) agree with
    /// a plain vote over every kept point.
    #[test]
    fn labelled_fast_path_matches_plain_vote() {
        let d = GridDims::new(16, 16, 8);
        for n_labels in [3u32, 400] {
            let mut s = 5u64 + n_labels as u64;
            let mut next = move |m: u32| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 33) % m as u64) as u32
            };
            let pts: Vec<[f32; 4]> = (0..4000)
                .map(|_| {
                    let x = next(340) as f32 * 0.01;
                    let y = -25.6 + next(340) as f32 * 0.01;
                    [x, y, -2.0 + next(170) as f32 * 0.01, 0.0]
                })
                .collect();
            let labels: Vec<u32> = (0..pts.len()).map(|_| next(n_labels)).collect();
            let got = voxelize(&pts, Some(&labels), d).unwrap();
            let mut votes = LabelVotes::new();
            for (p, &l) in pts.iter().zip(&labels) {
                let xyz = [p[0], p[1], p[2]];
                if let (None, Some(v)) = (filter_reason(xyz), point_to_voxel(xyz, d)) {
                    votes.push(v, l as u16);
                }
            }
            let mut want = vec![0u8; d.len()];
            let (mut occ, mut unl) = (0, 0);
            for vote in votes.majority() {
                want[vote.voxel] = (vote.label != 0) as u8;
                occ += (vote.label != 0) as usize;
                unl += (vote.label == 0) as usize;
            }
            assert_eq!(got.grid, want, "{n_labels} labels");
            assert_eq!(
                (got.stats.occupied, got.stats.majority_unlabeled),
                (occ, unl)
            );
            assert!(occ > 100 && unl > 0, "{occ} {unl}");
        }
    }

    #[test]
    fn labelled_and_unlabelled_paths() {
        // A 16x16x8 grid from GRID_ORIGIN covers x 0..3.2, y -25.6..-22.4, z -2..-0.4.
        let d = GridDims::new(16, 16, 8);
        // Voxel A: car vs unlabeled tie -> empty with labels, occupied without. Voxel B: one car point.
        // Then one point per drop reason.
        let pts = vec![
            [3.1, -24.1, -1.1, 0.0],
            [3.15, -24.05, -1.05, 0.0],
            [3.1, -23.5, -1.1, 0.0],
            [f32::NAN, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [2.9, 1.5, 1.0, 0.0],
            [30.0, 0.0, 0.0, 0.0],
        ];
        let labels = vec![10u32 | (3 << 16), 0, 10, 10, 10, 10, 10];
        let a = voxelize(&pts, Some(&labels), d).unwrap();
        let plain = voxelize(&pts, None, d).unwrap();
        let va = point_to_voxel([3.1, -24.1, -1.1], d).unwrap();
        let vb = point_to_voxel([3.1, -23.5, -1.1], d).unwrap();
        assert_ne!(va, vb);
        assert_eq!((a.grid[va], a.grid[vb]), (0, 1));
        assert_eq!((plain.grid[va], plain.grid[vb]), (1, 1));
        let s = a.stats;
        assert_eq!(
            (
                s.kept,
                s.dropped_non_finite,
                s.dropped_range,
                s.dropped_ego_car,
                s.dropped_outside_grid
            ),
            (3, 1, 1, 1, 1)
        );
        assert_eq!((s.occupied, s.majority_unlabeled), (1, 1));
        assert_eq!(plain.stats.occupied, 2);
        assert_eq!(a.grid.iter().map(|&g| g as usize).sum::<usize>(), 1);
        assert!(voxelize(&pts, Some(&labels[1..]), d).is_err());
    }
}
