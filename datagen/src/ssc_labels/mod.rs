//! The SemanticKITTI SSC label builder: from a labelled KITTI-odometry sequence, write
//! `voxels/NNNNNN.{bin,label,invalid,occluded}` for every anchor frame the way `jbehley/voxelizer`'s
//! `gen_data` did (spec: /work/shared/reference/voxelizer.md).
//!
//! Per anchor `a` (every `stride`-th scan): the input grid holds the anchor scan alone; the target grid
//! holds the anchor plus the next `future_scans` scans (and, off the reference, `past_scans` earlier ones),
//! moved into the anchor's LiDAR frame; labels are the
//! per-voxel majority of raw ids; `.occluded` / `.invalid` come from ray traversal on the target grid
//! ([`raycast`]). Frames run in parallel (one per worker thread); within a frame the passes are
//! sequential because each future pass depends on the previous ones.
//!
//! The rooms: `frame` (one frame: [`FrameBuilder`], [`write_frame`]), `keys` (the per-ISA vote-key
//! loop), `driver` (a whole sequence on worker threads: [`build_sequence`]), beside `pose`, `raycast`,
//! `sequence` and `votes`.

mod driver;
mod frame;
mod keys;
pub mod pose;
pub mod raycast;
pub mod sequence;
pub mod votes;

pub use driver::{build_sequence, Summary};
pub use frame::{write_frame, FrameBuilder, FrameStats, FrameVoxels, WindowScan};

use lmsc_runtime::formats::poses::Mat4;
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::grid::{GridDims, GRID_ORIGIN, VOXEL_SIZE};
use lmsc_runtime::voxelize::point_to_voxel;
use serde::Serialize;
use std::path::PathBuf;

/// Grid placement in the anchor's LiDAR frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridFrame {
    pub dims: GridDims,
    /// Minimum corner (m).
    pub origin: [f32; 3],
    /// Voxel edge (m).
    pub voxel: f32,
}

impl GridFrame {
    /// The SemanticKITTI placement for any grid size: x from 0 ahead of the sensor, y centred on it,
    /// z from 2 m below it (so the sensor stays on the boundary of layers 9/10). 256x256x32 gives the
    /// official extent exactly.
    pub fn for_dims(dims: GridDims) -> Self {
        GridFrame {
            dims,
            origin: [
                GRID_ORIGIN[0],
                -(dims.y as f32) * VOXEL_SIZE / 2.0,
                GRID_ORIGIN[2],
            ],
            voxel: VOXEL_SIZE,
        }
    }

    pub(crate) fn n(&self) -> [i32; 3] {
        [self.dims.x as i32, self.dims.y as i32, self.dims.z as i32]
    }

    /// Voxel (file-layout index) of a point in the anchor frame, if inside the grid. This is the
    /// runtime's [`point_to_voxel`] (f32 like the reference) after moving the point by this grid's
    /// offset from the official origin, which is zero for every grid as wide as the official one.
    #[inline]
    pub fn voxel_of(&self, q: [f32; 3]) -> Option<usize> {
        let shift = self.origin[1] - GRID_ORIGIN[1];
        if shift == 0.0 {
            point_to_voxel(q, self.dims)
        } else {
            point_to_voxel([q[0], q[1] - shift, q[2]], self.dims)
        }
    }

    /// [`GridFrame::voxel_of`] without branches, for the ~10^7 points of a target window, many of them
    /// outside the grid: the same f32 arithmetic and bounds, returning the voxel (meaningless when
    /// outside) and whether the point is inside.
    #[inline]
    pub fn voxel_of_unchecked(&self, q: [f32; 3]) -> (usize, bool) {
        let shift = self.origin[1] - GRID_ORIGIN[1];
        let q1 = if shift == 0.0 { q[1] } else { q[1] - shift };
        let n = [self.dims.x, self.dims.y, self.dims.z];
        let mut inside = true;
        let mut idx = [0usize; 3];
        for (a, v) in [q[0], q1, q[2]].into_iter().enumerate() {
            let t = (v - GRID_ORIGIN[a]) / VOXEL_SIZE;
            inside &= (t >= 0.0) & (t < n[a] as f32);
            idx[a] = t as u32 as usize;
        }
        let v = idx[0]
            .wrapping_mul(n[1])
            .wrapping_add(idx[1])
            .wrapping_mul(n[2])
            .wrapping_add(idx[2]);
        (v, inside)
    }

    /// The reference's "sensor voxel": truncation toward zero, not floor (voxelizer.md §9.1).
    pub(crate) fn sensor_voxel(&self, s: [f32; 3]) -> [i32; 3] {
        std::array::from_fn(|a| ((s[a] - self.origin[a]) / self.voxel) as i32)
    }
}

/// How the input `.bin` decides occupancy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize)]
pub enum InputRule {
    /// The reference: the voxel's majority raw label is non-zero (voxelizer.md §8).
    #[default]
    MajorityLabelled,
    /// Any point makes the voxel occupied (for scans without labels).
    AnyPoint,
}

/// Builder settings; [`Default`] is the official `semantic_kitti.cfg`.
#[derive(Clone, Debug)]
pub struct SscOptions {
    pub grid: GridDims,
    /// Later scans aggregated into each target (`past scans` in the reference config).
    pub future_scans: usize,
    /// Earlier scans aggregated too (0 = SemanticKITTI's future-only window). Denser targets for
    /// training: with few scans per sequence, a frame near the end sees little of its scene otherwise.
    pub past_scans: usize,
    /// Scans between anchor frames.
    pub stride: usize,
    pub input_rule: InputRule,
    /// v1.1 writes the true grid; v1.0 reproduces the original release's one-voxel z shift.
    pub release: Release,
    /// Worker threads (frames in parallel); 0 = one per available core.
    pub threads: usize,
    /// Output directory; `None` = `<sequence>/voxels`.
    pub out_dir: Option<PathBuf>,
    /// Velodyne-to-camera transform to use instead of `calib.txt`'s `Tr`.
    pub tr: Option<Mat4>,
    /// Build only the first `n` anchor frames (quick checks and benchmarks).
    pub max_frames: Option<usize>,
    /// Build only the anchors this shard owns ([`lmsc_runtime::shard`]): machines share a dataset
    /// and write one tree.
    pub shard: lmsc_runtime::shard::Shard,
}

impl Default for SscOptions {
    fn default() -> Self {
        SscOptions {
            grid: GridDims::SEMANTIC_KITTI,
            future_scans: 70,
            past_scans: 0,
            stride: 5,
            input_rule: InputRule::MajorityLabelled,
            release: Release::V1_1,
            threads: 0,
            out_dir: None,
            tr: None,
            max_frames: None,
            shard: Default::default(),
        }
    }
}

/// Scan indices of a frame's future window: `a+1 ..= min(a+n, N-1)`, or the anchor itself for the last
/// scan (the reference's degenerate window, voxelizer.md §5).
pub fn future_window(
    anchor: usize,
    future_scans: usize,
    n_scans: usize,
) -> std::ops::RangeInclusive<usize> {
    if anchor + 1 >= n_scans {
        anchor..=anchor
    } else {
        anchor + 1..=(anchor + future_scans).min(n_scans - 1)
    }
}

/// Scan indices of a frame's window besides the anchor: the future ones in time order
/// ([`future_window`], minus the degenerate anchor-only window when past scans exist), then up to
/// `past_scans` earlier ones, nearest first. Each one's sensor position is a view point of `.invalid`.
pub fn scan_window(
    anchor: usize,
    past_scans: usize,
    future_scans: usize,
    n_scans: usize,
) -> Vec<usize> {
    let past = (anchor.saturating_sub(past_scans)..anchor).rev();
    let mut w: Vec<usize> = if anchor + 1 >= n_scans && past_scans > 0 && anchor > 0 {
        Vec::new()
    } else {
        future_window(anchor, future_scans, n_scans).collect()
    };
    w.extend(past);
    w
}

#[cfg(test)]
mod tests {
    use super::keys::*;
    use super::pose::M4;
    use super::*;

    #[test]
    fn small_grids_are_centred_on_the_sensor() {
        let f = GridFrame::for_dims(GridDims::new(64, 64, 16));
        assert_eq!(f.origin, [0.0, -6.4, -2.0]);
        assert_eq!(f.voxel_of([0.1, 0.1, 0.1]), Some(f.dims.index(0, 32, 10)));
        assert_eq!(f.voxel_of([0.1, -0.1, -0.1]), Some(f.dims.index(0, 31, 9)));
        assert_eq!(f.voxel_of([12.9, 0.0, 0.0]), None);
        assert_eq!(f.voxel_of([1.0, 6.5, 0.0]), None);
        let full = GridFrame::for_dims(GridDims::SEMANTIC_KITTI);
        assert_eq!(full.origin, GRID_ORIGIN);
        assert_eq!(
            full.voxel_of([0.1, 0.1, 0.1]),
            Some(full.dims.index(0, 128, 10))
        );
        assert_eq!(full.sensor_voxel([0.0; 3]), [0, 128, 10]);
    }

    /// A seeded generator of floats in [0, 1) (an LCG's top 24 bits).
    fn uniform(seed: u64) -> impl FnMut() -> f32 {
        let mut x = seed;
        move || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    /// The branch-free voxel lookup agrees with the checked one everywhere, grid edges included.
    #[test]
    fn unchecked_voxel_lookup_matches_voxel_of() {
        let mut rnd = uniform(5);
        for dims in [GridDims::SEMANTIC_KITTI, GridDims::new(64, 64, 16)] {
            let f = GridFrame::for_dims(dims);
            let hi = [
                f.origin[0] + dims.x as f32 * f.voxel,
                f.origin[1] + dims.y as f32 * f.voxel,
                f.origin[2] + dims.z as f32 * f.voxel,
            ];
            let mut inside = 0;
            for n in 0..20_000 {
                let q: [f32; 3] = std::array::from_fn(|a| match n % 4 {
                    // Exactly on the faces, and one ulp either side of them.
                    0 => [f.origin[a], hi[a]][(rnd() * 2.0) as usize],
                    1 => f32::from_bits([f.origin[a], hi[a]][(rnd() * 2.0) as usize].to_bits() ^ 1),
                    _ => f.origin[a] - 5.0 + rnd() * (hi[a] - f.origin[a] + 10.0),
                });
                let (v, ok) = f.voxel_of_unchecked(q);
                assert_eq!(f.voxel_of(q), ok.then_some(v), "{q:?} in {dims}");
                inside += ok as usize;
            }
            for q in [
                [f32::NAN, 1.0, 0.0],
                [f32::INFINITY, 0.0, 0.0],
                [1.0, f32::NEG_INFINITY, 0.0],
            ] {
                assert_eq!(f.voxel_of_unchecked(q).1, f.voxel_of(q).is_some());
            }
            assert!(inside > 1000, "{dims}: {inside}");
        }
    }

    /// Every vote-key path (AVX-512, AVX2, SSE, portable) gives the same keys for a rotated, shifted scan, on
    /// the official grid and on a smaller, off-centre one; the point count leaves an AVX-512 tail, and a
    /// few points are NaN, infinite or on the grid's faces.
    #[test]
    fn scan_keys_paths_agree() {
        let mut rnd = uniform(11);
        let (c, s) = (0.8f32, 0.6f32);
        let m: M4 = [
            [c, -s, 0.01, 3.7],
            [s, c, -0.02, -1.3],
            [-0.01, 0.02, 1.0, 0.05],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mut xyz: Vec<[f32; 3]> = (0..20_003)
            .map(|_| [rnd() * 80.0 - 20.0, rnd() * 80.0 - 40.0, rnd() * 8.0 - 3.0])
            .collect();
        for (n, q) in [
            [f32::NAN, 1.0, 0.0],
            [f32::INFINITY, 0.0, 0.0],
            [1.0, f32::NEG_INFINITY, 0.0],
            [-3.7, 1.3, -2.05],
        ]
        .into_iter()
        .enumerate()
        {
            xyz[n * 37] = q;
        }
        let labels: Vec<u16> = (0..xyz.len()).map(|n| (n * 7 % 300) as u16).collect();
        for dims in [GridDims::SEMANTIC_KITTI, GridDims::new(64, 64, 16)] {
            let f = GridFrame::for_dims(dims);
            let mut portable = Vec::new();
            scan_keys_portable(&f, &m, &xyz, &labels, &mut portable);
            assert!(
                portable.len() > 100 && portable.len() < xyz.len(),
                "{dims}: {}",
                portable.len()
            );
            let mut a = Vec::new();
            scan_keys(&f, &m, &xyz, &labels, &mut a);
            assert_eq!(a, portable, "dispatched, {dims}");
            #[cfg(target_arch = "x86_64")]
            {
                scan_keys_sse(&f, &m, &xyz, &labels, &mut a);
                assert_eq!(a, portable, "sse, {dims}");
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx2")
                {
                    // Reusing a longer buffer must not leave stale keys.
                    a.resize(xyz.len() + 5, 7);
                    // SAFETY: the features were detected above.
                    unsafe { scan_keys_avx512(&f, &m, &xyz, &labels, &mut a) };
                    assert_eq!(a, portable, "avx512, {dims}");
                } else {
                    eprintln!("no AVX-512 here: its vote-key path is not tested on this CPU");
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    a.resize(xyz.len() + 3, 9);
                    // SAFETY: the feature was detected above.
                    unsafe { scan_keys_avx2(&f, &m, &xyz, &labels, &mut a) };
                    assert_eq!(a, portable, "avx2, {dims}");
                } else {
                    eprintln!("no AVX2 here: its vote-key path is not tested on this CPU");
                }
            }
        }
    }

    #[test]
    fn future_window_follows_the_reference() {
        assert_eq!(future_window(0, 70, 10), 1..=9);
        assert_eq!(future_window(5, 3, 100), 6..=8);
        // The last scan's window is the anchor itself.
        assert_eq!(future_window(9, 70, 10), 9..=9);
    }

    #[test]
    fn past_and_future_window() {
        assert_eq!(scan_window(0, 0, 70, 10), (1..=9).collect::<Vec<_>>());
        assert_eq!(scan_window(4, 2, 3, 10), vec![5, 6, 7, 3, 2]);
        assert_eq!(scan_window(1, 5, 1, 10), vec![2, 0]);
        // The last scan: past scans replace the degenerate anchor-only window, unless there are none.
        assert_eq!(scan_window(9, 3, 70, 10), vec![8, 7, 6]);
        assert_eq!(scan_window(9, 0, 70, 10), vec![9]);
        assert_eq!(scan_window(0, 3, 70, 1), vec![0]);
    }
}
