//! LiDAR scan -> input occupancy grid, reproducing how the SemanticKITTI `.bin` inputs were made
//! (`voxelizer.md` §5, §6, §8): 3D range 2.5..=70 m, ego-car box removed, f32 voxel indexing from
//! [`GRID_ORIGIN`], and, when per-point labels exist, "occupied iff the voxel's majority raw label is
//! non-zero" (ties to the smaller id), which reproduces the released files exactly. Without labels any
//! point makes its voxel occupied. Output is in the v1.1 convention and file layout.

use crate::formats::velodyne::semantic;
use crate::grid::{GridDims, GRID_ORIGIN, VOXEL_SIZE};
use anyhow::{bail, Result};

/// Points closer than this (3D range, sensor frame) are dropped.
pub const MIN_RANGE: f32 = 2.5;
/// Points farther than this are dropped.
pub const MAX_RANGE: f32 = 70.0;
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
    let r = (x * x + y * y + z * z).sqrt();
    if !(MIN_RANGE..=MAX_RANGE).contains(&r) {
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
    let axis = |v: f32, o: f32, n: usize| -> Option<usize> {
        let f = ((v - o) / VOXEL_SIZE).floor();
        // NaN fails both comparisons.
        if f >= 0.0 && f < n as f32 {
            Some(f as usize)
        } else {
            None
        }
    };
    let i = axis(p[0], GRID_ORIGIN[0], dims.x)?;
    let j = axis(p[1], GRID_ORIGIN[1], dims.y)?;
    let k = axis(p[2], GRID_ORIGIN[2], dims.z)?;
    Some(dims.index(i, j, k))
}

/// Majority label of one voxel's histogram: the most points wins, ties go to the smaller label id,
/// whatever order the entries come in. `None` for an empty histogram.
pub fn majority_label(hist: impl IntoIterator<Item = (u16, u32)>) -> Option<u16> {
    let mut best: Option<(u16, u32)> = None;
    for (label, count) in hist {
        best = match best {
            Some((bl, bc)) if bc > count || (bc == count && bl <= label) => Some((bl, bc)),
            _ if count == 0 => best,
            _ => Some((label, count)),
        };
    }
    best.map(|(l, _)| l)
}

/// One occupied voxel's vote result.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VoxelVote {
    pub voxel: usize,
    pub label: u16,
    /// Points that fell in the voxel, all labels together.
    pub points: u32,
}

/// Collects (voxel, raw label) votes and resolves each voxel's majority label.
///
/// Votes are packed into sortable u64 keys instead of a per-voxel map: one scan touches ~10-20k of the 2M
/// voxels, so sorting ~60k keys beats any dense or hashed histogram.
#[derive(Clone, Debug, Default)]
pub struct LabelVotes {
    keys: Vec<u64>,
}

impl LabelVotes {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with_capacity(n: usize) -> Self {
        LabelVotes {
            keys: Vec::with_capacity(n),
        }
    }

    #[inline]
    pub fn push(&mut self, voxel: usize, label: u16) {
        self.keys.push(((voxel as u64) << 16) | label as u64);
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Majority label of every voxel that got a vote, in ascending voxel order (ties to the smaller id).
    pub fn majority(mut self) -> Vec<VoxelVote> {
        radix_sort(&mut self.keys);
        let mut out = Vec::new();
        let mut it = self.keys.iter().peekable();
        while let Some(&first) = it.next() {
            let voxel = first >> 16;
            let (mut label, mut run) = ((first & 0xFFFF) as u16, 1u32);
            let (mut best, mut best_n, mut total) = (label, 0u32, 1u32);
            loop {
                let next = it.peek().map(|&&k| k);
                match next {
                    Some(k) if k == ((voxel << 16) | label as u64) => {
                        run += 1;
                        total += 1;
                        it.next();
                    }
                    _ => {
                        // Labels ascend within a voxel, so a strict `>` keeps the smaller id on ties.
                        if run > best_n {
                            best = label;
                            best_n = run;
                        }
                        match next {
                            Some(k) if k >> 16 == voxel => {
                                label = (k & 0xFFFF) as u16;
                                run = 1;
                                total += 1;
                                it.next();
                            }
                            _ => break,
                        }
                    }
                }
            }
            out.push(VoxelVote {
                voxel: voxel as usize,
                label: best,
                points: total,
            });
        }
        out
    }
}

/// LSD radix sort on the bits actually used (11-bit digits); ~5x faster than a comparison sort here.
fn radix_sort(keys: &mut Vec<u64>) {
    const BITS: u32 = 11;
    const BUCKETS: usize = 1 << BITS;
    let max = keys.iter().copied().fold(0u64, |a, k| a | k);
    let used = 64 - max.leading_zeros();
    if keys.len() < 256 {
        keys.sort_unstable();
        return;
    }
    let mut tmp = vec![0u64; keys.len()];
    let mut shift = 0;
    while shift < used {
        let mut counts = [0usize; BUCKETS];
        for &k in keys.iter() {
            counts[((k >> shift) as usize) & (BUCKETS - 1)] += 1;
        }
        let mut sum = 0;
        for c in counts.iter_mut() {
            let n = *c;
            *c = sum;
            sum += n;
        }
        for &k in keys.iter() {
            let d = ((k >> shift) as usize) & (BUCKETS - 1);
            tmp[counts[d]] = k;
            counts[d] += 1;
        }
        std::mem::swap(keys, &mut tmp);
        shift += BITS;
    }
}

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

/// Voxelizes one scan in its own sensor frame. `labels`, if given, are the scan's per-point u32 labels.
pub fn voxelize(points: &[[f32; 4]], labels: Option<&[u32]>, dims: GridDims) -> Result<Voxelized> {
    if let Some(l) = labels {
        if l.len() != points.len() {
            bail!(
                "{} point labels for {} points: the label file must match the scan",
                l.len(),
                points.len()
            );
        }
    }
    let mut stats = VoxelizeStats {
        points: points.len(),
        ..Default::default()
    };
    let mut grid = vec![0u8; dims.len()];
    let mut votes = labels.map(|_| LabelVotes::with_capacity(points.len() / 2));
    for (n, p) in points.iter().enumerate() {
        let xyz = [p[0], p[1], p[2]];
        let reason = filter_reason(xyz);
        let voxel = match reason {
            None => point_to_voxel(xyz, dims),
            Some(_) => None,
        };
        let Some(v) = voxel else {
            match reason.unwrap_or(DropReason::OutsideGrid) {
                DropReason::NonFinite => stats.dropped_non_finite += 1,
                DropReason::Range => stats.dropped_range += 1,
                DropReason::EgoCar => stats.dropped_ego_car += 1,
                DropReason::OutsideGrid => stats.dropped_outside_grid += 1,
            }
            continue;
        };
        stats.kept += 1;
        match (&mut votes, labels) {
            (Some(votes), Some(l)) => votes.push(v, semantic(l[n])),
            _ => grid[v] = 1,
        }
    }
    match votes {
        Some(votes) => {
            for vote in votes.majority() {
                if vote.label != 0 {
                    grid[vote.voxel] = 1;
                    stats.occupied += 1;
                } else {
                    stats.majority_unlabeled += 1;
                }
            }
        }
        None => stats.occupied = grid.iter().filter(|&&g| g != 0).count(),
    }
    Ok(Voxelized { dims, grid, stats })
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

    #[test]
    fn majority_rule() {
        assert_eq!(majority_label([(10, 2), (0, 3)]), Some(0));
        assert_eq!(majority_label([(40, 2), (10, 2)]), Some(10));
        assert_eq!(majority_label([(0, 2), (10, 2)]), Some(0));
        assert_eq!(majority_label([(40, 1), (10, 0)]), Some(40));
        assert_eq!(majority_label(std::iter::empty()), None);

        let mut v = LabelVotes::new();
        for (vox, lab) in [
            (5, 40),
            (5, 10),
            (5, 40),
            (2, 0),
            (2, 10),
            (9, 7),
            (5, 10),
            (5, 10),
        ] {
            v.push(vox, lab);
        }
        let got = v.majority();
        assert_eq!(
            got,
            vec![
                VoxelVote {
                    voxel: 2,
                    label: 0,
                    points: 2
                },
                VoxelVote {
                    voxel: 5,
                    label: 10,
                    points: 5
                },
                VoxelVote {
                    voxel: 9,
                    label: 7,
                    points: 1
                },
            ]
        );
    }

    #[test]
    fn radix_matches_sort() {
        let mut s = 99u64;
        let mut keys: Vec<u64> = (0..5000)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                s >> 27
            })
            .collect();
        let mut want = keys.clone();
        want.sort_unstable();
        radix_sort(&mut keys);
        assert_eq!(keys, want);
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
