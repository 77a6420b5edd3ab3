//! LiDAR scan -> input occupancy grid, reproducing how the SemanticKITTI `.bin` inputs were made
//! (`voxelizer.md` §5, §6, §8): 3D range 2.5..=70 m, ego-car box removed, f32 voxel indexing from
//! [`GRID_ORIGIN`], and, when per-point labels exist, "occupied iff the voxel's majority raw label is
//! non-zero" (ties to the smaller id), which reproduces the released files exactly. Without labels any
//! point makes its voxel occupied. Output is in the v1.1 convention and file layout.

use crate::error::{bail, invalid, Result};
use crate::formats::velodyne::semantic;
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
    /// OR of all keys: how many voxel and label bits are really used.
    used: u64,
}

impl LabelVotes {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with_capacity(n: usize) -> Self {
        LabelVotes {
            keys: Vec::with_capacity(n),
            used: 0,
        }
    }

    #[inline]
    pub fn push(&mut self, voxel: usize, label: u16) {
        let key = ((voxel as u64) << 16) | label as u64;
        self.used |= key;
        self.keys.push(key);
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Majority label of every voxel that got a vote, in ascending voxel order (ties to the smaller id).
    pub fn majority(self) -> Vec<VoxelVote> {
        let bits = |v: u64| 64 - v.leading_zeros();
        let label_bits = bits(self.used & 0xFFFF);
        let voxel_bits = bits(self.used >> 16);
        if label_bits + voxel_bits <= 32 {
            // Real scans: 21 voxel bits + 9 label bits (ids < 512) fit a u32, which halves the memory the
            // sort moves.
            let mut keys: Vec<u32> = self
                .keys
                .iter()
                .map(|&k| (((k >> 16) << label_bits) | (k & 0xFFFF)) as u32)
                .collect();
            radix_sort(&mut keys);
            resolve_runs(&keys, label_bits, |l| l as u16)
        } else {
            let mut keys = self.keys;
            radix_sort(&mut keys);
            resolve_runs(&keys, 16, |l| l as u16)
        }
    }
}

/// Walks sorted `voxel << label_bits | label` keys and picks each voxel's most frequent label; labels
/// ascend within a voxel, so a strict `>` keeps the smaller id on ties.
fn resolve_runs<K: Copy + Into<u64>>(
    keys: &[K],
    label_bits: u32,
    decode: impl Fn(u64) -> u16,
) -> Vec<VoxelVote> {
    let mask = (1u64 << label_bits) - 1;
    let mut out = Vec::new();
    let mut i = 0;
    while i < keys.len() {
        let voxel = keys[i].into() >> label_bits;
        let (mut best, mut best_n, mut total) = (0u64, 0u32, 0u32);
        while i < keys.len() && keys[i].into() >> label_bits == voxel {
            let key = keys[i].into();
            let mut run = 0u32;
            while i < keys.len() && keys[i].into() == key {
                run += 1;
                i += 1;
            }
            if run > best_n {
                best = key & mask;
                best_n = run;
            }
            total += run;
        }
        out.push(VoxelVote {
            voxel: voxel as usize,
            label: decode(best),
            points: total,
        });
    }
    out
}

/// LSD radix sort on the bits actually used (11-bit digits, all histograms from one read pass, passes
/// where every key shares the digit skipped); several times faster than a comparison sort for the ~60k
/// keys of a scan.
fn radix_sort<K: Copy + Default + Ord + Into<u64>>(keys: &mut Vec<K>) {
    const BITS: u32 = 11;
    const BUCKETS: usize = 1 << BITS;
    if keys.len() < 256 {
        keys.sort_unstable();
        return;
    }
    let used = 64 - keys.iter().fold(0u64, |a, &k| a | k.into()).leading_zeros();
    let digits = used.div_ceil(BITS) as usize;
    let mut hist = vec![0u32; digits * BUCKETS];
    for &k in keys.iter() {
        let k = k.into();
        for (d, h) in hist.chunks_exact_mut(BUCKETS).enumerate() {
            h[((k >> (d as u32 * BITS)) as usize) & (BUCKETS - 1)] += 1;
        }
    }
    let mut tmp = vec![K::default(); keys.len()];
    for (d, h) in hist.chunks_exact_mut(BUCKETS).enumerate() {
        if h.iter().any(|&c| c as usize == keys.len()) {
            continue;
        }
        let mut sum = 0u32;
        for c in h.iter_mut() {
            let n = *c;
            *c = sum;
            sum += n;
        }
        let shift = d as u32 * BITS;
        for &k in keys.iter() {
            let b = ((k.into() >> shift) as usize) & (BUCKETS - 1);
            tmp[h[b] as usize] = k;
            h[b] += 1;
        }
        std::mem::swap(keys, &mut tmp);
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

/// A rigid transform (composed, inverted, read from and written to a 4x4: the simulator's poses use
/// it too); as the voxelizer's pose, sensor to grid. The grid is SemanticKITTI's, defined in the
/// HDL-64E frame of the KITTI car (x forward, z up, the sensor 1.73 m above the road); a LiDAR mounted
/// at another height or orientation passes its pose in that frame so the network sees the geometry it
/// was trained on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorPose {
    /// Row-major rotation.
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

impl SensorPose {
    /// From a row-major 4x4 homogeneous matrix; errors unless it is finite, its last row is (0, 0, 0, 1)
    /// and its rotation is orthonormal with determinant +1 (within 1e-4), so it can be inverted exactly
    /// enough to map voxel centres back to the sensor frame.
    pub fn from_matrix(m: [[f64; 4]; 4]) -> Result<SensorPose> {
        if m.iter().flatten().any(|v| !v.is_finite()) {
            bail!(invalid!(
                "sensor pose: the 4x4 matrix has a non-finite entry"
            ));
        }
        if m[3] != [0.0, 0.0, 0.0, 1.0] {
            bail!(invalid!(
                "sensor pose: the last row of the 4x4 matrix must be 0 0 0 1, got {:?}",
                m[3]
            ));
        }
        let r = [
            [m[0][0], m[0][1], m[0][2]],
            [m[1][0], m[1][1], m[1][2]],
            [m[2][0], m[2][1], m[2][2]],
        ];
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                if (dot - want).abs() > 1e-4 {
                    bail!(invalid!("sensor pose: the rotation part is not orthonormal (rows {i} and {j} give {dot:.6}); pass a rigid transform"));
                }
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if det < 0.0 {
            bail!(invalid!("sensor pose: the rotation is a reflection (determinant {det:.4}); pass a proper rotation"));
        }
        Ok(SensorPose {
            r,
            t: [m[0][3], m[1][3], m[2][3]],
        })
    }

    /// The identity (a sensor mounted like KITTI's).
    pub const IDENTITY: SensorPose = SensorPose {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };

    pub fn is_identity(&self) -> bool {
        *self == Self::IDENTITY
    }

    /// The row-major 4x4 homogeneous matrix (what [`SensorPose::from_matrix`] reads).
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let (r, t) = (&self.r, &self.t);
        [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// `self * inner`: first `inner`, then `self` (chaining frames, e.g. sensor -> vehicle -> grid).
    pub fn compose(&self, inner: &SensorPose) -> SensorPose {
        let (a, b) = (&self.r, &inner.r);
        let dot = |i: usize, col: [f64; 3]| a[i][0] * col[0] + a[i][1] * col[1] + a[i][2] * col[2];
        SensorPose {
            r: std::array::from_fn(|i| {
                std::array::from_fn(|j| dot(i, [b[0][j], b[1][j], b[2][j]]))
            }),
            t: std::array::from_fn(|i| dot(i, inner.t) + self.t[i]),
        }
    }

    /// The inverse transform `[R^T | -R^T t]`, exact for a rigid one.
    pub fn inverse(&self) -> SensorPose {
        let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| self.r[j][i]));
        let t = std::array::from_fn(|i| {
            -(r[i][0] * self.t[0] + r[i][1] * self.t[1] + r[i][2] * self.t[2])
        });
        SensorPose { r, t }
    }

    /// Sensor frame -> grid frame (f64 arithmetic, rounded once to f32).
    #[inline]
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let p = [p[0] as f64, p[1] as f64, p[2] as f64];
        let row = |i: usize| {
            (self.r[i][0] * p[0] + self.r[i][1] * p[1] + self.r[i][2] * p[2] + self.t[i]) as f32
        };
        [row(0), row(1), row(2)]
    }

    /// Grid frame -> sensor frame.
    #[inline]
    pub fn apply_inverse(&self, g: [f32; 3]) -> [f32; 3] {
        let d = [
            g[0] as f64 - self.t[0],
            g[1] as f64 - self.t[1],
            g[2] as f64 - self.t[2],
        ];
        let col =
            |j: usize| (self.r[0][j] * d[0] + self.r[1][j] * d[1] + self.r[2][j] * d[2]) as f32;
        [col(0), col(1), col(2)]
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

/// Grid byte states while resolving labelled votes: 0 untouched, `FIRST_CODE..MIXED` "every point so far
/// has this label code", `MIXED` "several labels". Final values are 0/1, below every code.
const FIRST_CODE: u8 = 2;
const MIXED: u8 = 255;

/// Small dense codes for the raw labels of one scan (a scan holds a few dozen distinct ids).
struct LabelCodes {
    direct: [u8; 512],
    wide: Vec<(u16, u8)>,
    labels: Vec<u16>,
}

impl LabelCodes {
    fn new() -> Self {
        LabelCodes {
            direct: [0; 512],
            wide: Vec::new(),
            labels: Vec::new(),
        }
    }

    /// The code of `label`, assigning one on first sight; `None` once codes run out.
    #[inline]
    fn code(&mut self, label: u16) -> Option<u8> {
        let slot = match self.direct.get(label as usize) {
            Some(&c) if c != 0 => return Some(c),
            Some(_) => None,
            None => match self.wide.iter().find(|(l, _)| *l == label) {
                Some(&(_, c)) => return Some(c),
                None => Some(()),
            },
        };
        let code = FIRST_CODE as usize + self.labels.len();
        if code >= MIXED as usize {
            return None;
        }
        let code = code as u8;
        self.labels.push(label);
        match slot {
            None => self.direct[label as usize] = code,
            Some(()) => self.wide.push((label, code)),
        }
        Some(code)
    }

    fn label(&self, code: u8) -> u16 {
        code.checked_sub(FIRST_CODE)
            .and_then(|i| self.labels.get(i as usize))
            .copied()
            .unwrap_or(0)
    }
}

/// What the first labelled pass collected: every kept `(voxel, raw label)` and each voxel it touched once.
struct Kept<'a> {
    kept: &'a [(u32, u16)],
    touched: &'a [u32],
}

/// Turns the per-voxel states left by the first pass into "majority label non-zero": mixed voxels are
/// voted on, single-label voxels read their label's code. Without codes (more than 253 labels in a scan)
/// every point votes.
fn resolve_labelled(
    lists: Kept<'_>,
    codes: &LabelCodes,
    out_of_codes: bool,
    grid: &mut [u8],
    stats: &mut VoxelizeStats,
) {
    let mut votes = LabelVotes::new();
    for &(v, l) in lists.kept {
        if out_of_codes || grid[v as usize] == MIXED {
            votes.push(v as usize, l);
        }
    }
    if out_of_codes {
        for &(v, _) in lists.kept {
            grid[v as usize] = 0;
        }
    }
    for vote in votes.majority() {
        let occupied = vote.label != 0;
        grid[vote.voxel] = occupied as u8;
        stats.occupied += occupied as usize;
        stats.majority_unlabeled += !occupied as usize;
    }
    if out_of_codes {
        return;
    }
    for &v in lists.touched {
        let st = grid[v as usize];
        // Every MIXED voxel was voted on above, so only codes remain.
        if (FIRST_CODE..MIXED).contains(&st) {
            let occupied = codes.label(st) != 0;
            grid[v as usize] = occupied as u8;
            stats.occupied += occupied as usize;
            stats.majority_unlabeled += !occupied as usize;
        }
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

    /// `compose` is the 4x4 product, `inverse` undoes it, `matrix` reads back what `from_matrix` took.
    #[test]
    fn rigid_algebra() {
        let (c, s) = (0.6f64, 0.8f64);
        let a = [
            [c, -s, 0.0, 1.5],
            [s, c, 0.0, -2.0],
            [0.0, 0.0, 1.0, 0.25],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let b = [
            [1.0, 0.0, 0.0, 3.0],
            [0.0, 0.0, -1.0, 0.5],
            [0.0, 1.0, 0.0, -1.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let (pa, pb) = (
            SensorPose::from_matrix(a).unwrap(),
            SensorPose::from_matrix(b).unwrap(),
        );
        assert_eq!(pa.matrix(), a);
        let ab = pa.compose(&pb).matrix();
        for i in 0..4 {
            for j in 0..4 {
                let want: f64 = (0..4).map(|k| a[i][k] * b[k][j]).sum();
                assert!((ab[i][j] - want).abs() < 1e-12, "{i},{j}: {ab:?}");
            }
        }
        let id = pa.compose(&pa.inverse()).matrix();
        let back = pa.inverse().compose(&pa).matrix();
        for (m, n) in [(id, "a a^-1"), (back, "a^-1 a")] {
            for (i, row) in m.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((v - want).abs() < 1e-12, "{n}: {m:?}");
                }
            }
        }
        let p = [1.0f32, 2.0, 3.0];
        let q = pa.compose(&pb).apply(p);
        let r = pa.apply(pb.apply(p));
        assert!((0..3).all(|k| (q[k] - r[k]).abs() < 1e-5), "{q:?} vs {r:?}");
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

    /// `LabelVotes` against a brute-force histogram per voxel, on both the compact (<= 256 labels) and the
    /// wide (> 256 labels) path.
    #[test]
    fn votes_match_brute_force() {
        // (labels, voxel spacing): the second needs more than 32 key bits, exercising the u64 path.
        for (n_labels, spacing) in [(5u64, 677usize), (300, 677_000_000)] {
            let mut s = 1u64 + n_labels;
            let mut next = move || {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                s >> 33
            };
            let mut votes = LabelVotes::new();
            let mut hist =
                std::collections::BTreeMap::<usize, std::collections::BTreeMap<u16, u32>>::new();
            for _ in 0..20_000 {
                let voxel = (next() % 3000) as usize * spacing;
                let label = (next() % n_labels) as u16 * 3;
                votes.push(voxel, label);
                *hist.entry(voxel).or_default().entry(label).or_default() += 1;
            }
            let got = votes.majority();
            assert_eq!(got.len(), hist.len());
            for (g, (voxel, h)) in got.iter().zip(&hist) {
                assert_eq!(g.voxel, *voxel);
                assert_eq!(
                    Some(g.label),
                    majority_label(h.iter().map(|(&l, &c)| (l, c)))
                );
                assert_eq!(g.points, h.values().sum::<u32>());
            }
        }
    }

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
