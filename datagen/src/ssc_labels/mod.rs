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

pub mod pose;
pub mod raycast;
pub mod sequence;
pub mod votes;

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use lmsc_runtime::formats::poses::Mat4;
use lmsc_runtime::formats::voxel::{write_labels_raw, write_packed, Release};
use lmsc_runtime::grid::{GridDims, GRID_ORIGIN, VOXEL_SIZE};
use lmsc_runtime::voxelize::{point_to_voxel, LabelVotes};
use pose::M4;
use sequence::{LabelledScan, Sequence};
use serde::Serialize;
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use votes::Votes;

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

/// One scan of a frame's window with its transform into the anchor's LiDAR frame.
#[derive(Clone, Copy)]
pub struct WindowScan<'a> {
    pub scan: &'a LabelledScan,
    pub to_anchor: M4,
}

/// The four grids of one frame, v1.1 layout, one value per voxel.
#[derive(Default)]
pub struct FrameVoxels {
    /// 0/1 input occupancy.
    pub input: Vec<u8>,
    /// Raw SemanticKITTI ids.
    pub labels: Vec<u16>,
    pub occluded: Vec<u8>,
    pub invalid: Vec<u8>,
    pub stats: FrameStats,
}

/// Where a frame's time went (seconds, one thread).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct FrameStats {
    /// Moving points into the anchor frame and voting.
    pub aggregate_s: f64,
    /// The anchor pass and all future passes.
    pub visibility_s: f64,
    pub traces: u64,
    pub steps: u64,
}

/// Per-thread state for building frames: the grid placement and the reusable target histogram.
pub struct FrameBuilder {
    frame: GridFrame,
    input_rule: InputRule,
    target: Votes,
    /// Scratch for [`FrameBuilder::vote_keys`].
    keys: Vec<u64>,
    vis: raycast::Visibility,
    /// The target occupancy the visibility pass reads.
    occupied: Vec<u8>,
    /// The last frame built; its ~10 MB of grids are reused by the next one.
    out: FrameVoxels,
}

impl FrameBuilder {
    pub fn new(grid: GridDims, input_rule: InputRule) -> Result<Self> {
        raycast::check_dims(grid)?;
        Ok(Self::with_frame(GridFrame::for_dims(grid), input_rule))
    }

    fn with_frame(frame: GridFrame, input_rule: InputRule) -> Self {
        FrameBuilder {
            frame,
            input_rule,
            target: Votes::new(frame.dims.len()),
            keys: Vec::new(),
            vis: raycast::Visibility::new(&frame),
            occupied: Vec::new(),
            out: FrameVoxels::default(),
        }
    }

    pub fn grid_frame(&self) -> &GridFrame {
        &self.frame
    }

    /// Calls `f(voxel, label)` for every point of `w` that lands in the grid.
    fn for_each_vote(&self, w: &WindowScan, mut f: impl FnMut(usize, u16)) {
        for (p, &l) in w.scan.xyz.iter().zip(&w.scan.labels) {
            if let Some(v) = self.frame.voxel_of(pose::apply(&w.to_anchor, *p)) {
                f(v, l);
            }
        }
    }

    /// Fills `keys` with the votes of the points of `w` inside the grid, as `(voxel << 16) | label`.
    fn vote_keys(&mut self, w: &WindowScan) {
        scan_keys(
            &self.frame,
            &w.to_anchor,
            &w.scan.xyz,
            &w.scan.labels,
            &mut self.keys,
        );
    }

    /// Builds one frame. `future` are the later scans of the window in time order; their sensor positions
    /// (the translations of `to_anchor`) are the extra view points of `.invalid`.
    pub fn build(&mut self, anchor: &WindowScan, future: &[WindowScan]) -> &FrameVoxels {
        let t0 = Instant::now();
        let n = self.frame.dims.len();
        let mut votes = LabelVotes::with_capacity(anchor.scan.xyz.len());
        self.for_each_vote(anchor, |v, l| votes.push(v, l));
        let out = &mut self.out;
        out.input.clear();
        out.input.resize(n, 0);
        for v in votes.majority() {
            out.input[v.voxel] = match self.input_rule {
                InputRule::MajorityLabelled => (v.label != 0) as u8,
                InputRule::AnyPoint => 1,
            };
        }
        let mut target = std::mem::replace(&mut self.target, Votes::new(0));
        target.clear();
        for w in std::iter::once(anchor).chain(future) {
            self.vote_keys(w);
            target.push_keys(&self.keys);
        }
        let out = &mut self.out;
        target.majority_into(&mut out.labels);
        target.occupied_into(&mut self.occupied);
        self.target = target;
        let sensors: Vec<[f32; 3]> = future
            .iter()
            .map(|w| pose::translation(&w.to_anchor))
            .collect();
        let t1 = Instant::now();
        let mut masks = raycast::Masks {
            occluded: std::mem::take(&mut out.occluded),
            invalid: std::mem::take(&mut out.invalid),
            stats: Default::default(),
        };
        self.vis.run_into(&self.occupied, &sensors, &mut masks);
        out.occluded = masks.occluded;
        out.invalid = masks.invalid;
        out.stats = FrameStats {
            aggregate_s: (t1 - t0).as_secs_f64(),
            visibility_s: t1.elapsed().as_secs_f64(),
            traces: masks.stats.traces,
            steps: masks.stats.steps,
        };
        &self.out
    }
}

/// The votes `(voxel << 16) | label` of the points `xyz` moved by `m` that land in the grid, in point
/// order: [`pose::apply`] then [`GridFrame::voxel_of_unchecked`], with the same f32 operations in the
/// same order, on one SSE register per point (lanes x, y, z), and no branch on whether a point is
/// inside, which is unpredictable. ~10^7 points per frame go through here.
#[cfg(target_arch = "x86_64")]
fn scan_keys(f: &GridFrame, m: &M4, xyz: &[[f32; 3]], labels: &[u16], keys: &mut Vec<u64>) {
    if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx2")
    {
        // SAFETY: the feature was detected at run time.
        unsafe { scan_keys_avx512(f, m, xyz, labels, keys) }
    } else if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature was detected at run time.
        unsafe { scan_keys_avx2(f, m, xyz, labels, keys) }
    } else {
        scan_keys_sse(f, m, xyz, labels, keys)
    }
}

/// [`scan_keys`] eight points at a time, for CPUs with AVX2 but not AVX-512 (AMD Zen 2/3, older
/// Intel): the same f32 operations per point (no FMA). Three loads hold eight interleaved points; each
/// axis takes its lanes from all three with two blends and puts them in order with one permute. The
/// kept keys are packed four at a time through a permute table. The tail goes through the SSE form.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn scan_keys_avx2(f: &GridFrame, m: &M4, xyz: &[[f32; 3]], labels: &[u16], keys: &mut Vec<u64>) {
    use std::arch::x86_64::*;
    const L: usize = 8;
    keys.resize(xyz.len(), 0);
    let (ny, nz) = (f.dims.y as i32, f.dims.z as i32);
    let bulk = xyz.len() / L * L;
    // Element 3l + a of the 24 floats lies in register (3l + a) / 8, lane (3l + a) % 8; the lanes of
    // one axis cover 0..8 once across the three registers, so two blends gather them and a permute
    // orders them.
    let order = |a: usize| -> [i32; 8] { std::array::from_fn(|l| ((3 * l + a) % 8) as i32) };
    let blend_from = |a: usize, reg: usize| -> [i32; 8] {
        let mut sel = [0i32; 8];
        for l in 0..L {
            if (3 * l + a) / 8 == reg {
                sel[(3 * l + a) % 8] = -1;
            }
        }
        sel
    };
    // For every 4-bit keep mask, the 32-bit lanes that move the kept u64 keys to the front.
    let mut pack = [[0i32; 8]; 16];
    for (mask, p) in pack.iter_mut().enumerate() {
        let kept: Vec<i32> = (0..4).filter(|b| mask >> b & 1 == 1).collect();
        for (n, &b) in kept.iter().enumerate() {
            (p[2 * n], p[2 * n + 1]) = (2 * b, 2 * b + 1);
        }
    }
    let shift = [0.0, f.origin[1] - GRID_ORIGIN[1], 0.0];
    let hi = [f.dims.x as f32, ny as f32, nz as f32];
    let mut kept = 0usize;
    let flat = xyz.as_flattened();
    // SAFETY: the tables are local arrays of 8 i32. In the loop p0 + 8 <= xyz.len(), so the 24 floats
    // and 8 labels read lie inside the slices, and `kept <= p0` keeps the two 4-key stores inside
    // `keys` (the second starts at most 4 keys after `kept`).
    unsafe {
        let load = |t: &[i32; 8]| _mm256_loadu_si256(t.as_ptr().cast());
        let orders = [load(&order(0)), load(&order(1)), load(&order(2))];
        let sel = |a: usize| {
            [
                _mm256_castsi256_ps(load(&blend_from(a, 1))),
                _mm256_castsi256_ps(load(&blend_from(a, 2))),
            ]
        };
        let sels = [sel(0), sel(1), sel(2)];
        let h = _mm256_set1_ps(VOXEL_SIZE);
        let zero = _mm256_setzero_ps();
        for p0 in (0..bulk).step_by(L) {
            let src = flat.as_ptr().add(3 * p0);
            let r = [
                _mm256_loadu_ps(src),
                _mm256_loadu_ps(src.add(8)),
                _mm256_loadu_ps(src.add(16)),
            ];
            let c: [__m256; 3] = std::array::from_fn(|a| {
                let mixed =
                    _mm256_blendv_ps(_mm256_blendv_ps(r[0], r[1], sels[a][0]), r[2], sels[a][1]);
                _mm256_permutevar8x32_ps(mixed, orders[a])
            });
            let mut inside = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
            let mut t = [_mm256_setzero_si256(); 3];
            for a in 0..3 {
                let q = _mm256_add_ps(
                    _mm256_add_ps(
                        _mm256_add_ps(
                            _mm256_mul_ps(_mm256_set1_ps(m[a][0]), c[0]),
                            _mm256_mul_ps(_mm256_set1_ps(m[a][1]), c[1]),
                        ),
                        _mm256_mul_ps(_mm256_set1_ps(m[a][2]), c[2]),
                    ),
                    _mm256_set1_ps(m[a][3]),
                );
                let ta = _mm256_div_ps(
                    _mm256_sub_ps(
                        _mm256_sub_ps(q, _mm256_set1_ps(shift[a])),
                        _mm256_set1_ps(GRID_ORIGIN[a]),
                    ),
                    h,
                );
                inside = _mm256_and_ps(
                    inside,
                    _mm256_and_ps(
                        _mm256_cmp_ps::<_CMP_GE_OQ>(ta, zero),
                        _mm256_cmp_ps::<_CMP_LT_OQ>(ta, _mm256_set1_ps(hi[a])),
                    ),
                );
                t[a] = _mm256_cvttps_epi32(ta);
            }
            // Exact for kept points (every index in range); the others are packed away.
            let v = _mm256_add_epi32(
                _mm256_mullo_epi32(
                    _mm256_add_epi32(_mm256_mullo_epi32(t[0], _mm256_set1_epi32(ny)), t[1]),
                    _mm256_set1_epi32(nz),
                ),
                t[2],
            );
            let lab = _mm_loadu_si128(labels.as_ptr().add(p0).cast());
            let key = |v: __m128i, lab: __m128i| {
                _mm256_or_si256(
                    _mm256_slli_epi64::<16>(_mm256_cvtepu32_epi64(v)),
                    _mm256_cvtepu16_epi64(lab),
                )
            };
            let lo_key = key(_mm256_castsi256_si128(v), lab);
            let hi_key = key(_mm256_extracti128_si256::<1>(v), _mm_srli_si128::<8>(lab));
            let bits = _mm256_movemask_ps(inside) as usize;
            let (lo, hi) = (bits & 15, bits >> 4);
            let out = keys.as_mut_ptr().add(kept);
            _mm256_storeu_si256(
                out.cast(),
                _mm256_permutevar8x32_epi32(lo_key, load(&pack[lo])),
            );
            let out = out.add(lo.count_ones() as usize);
            _mm256_storeu_si256(
                out.cast(),
                _mm256_permutevar8x32_epi32(hi_key, load(&pack[hi])),
            );
            kept += bits.count_ones() as usize;
        }
    }
    let mut tail = Vec::new();
    scan_keys_sse(f, m, &xyz[bulk..], &labels[bulk..], &mut tail);
    keys.truncate(kept);
    keys.extend_from_slice(&tail);
}

/// Lane l of axis a reads element 3l + a of 16 interleaved points (48 floats in three registers): the
/// first permute picks it from the first two registers (index below 32), the second from the third.
#[cfg(target_arch = "x86_64")]
fn deinterleave_indices(a: usize) -> ([i32; 16], [i32; 16]) {
    let e = |l: usize| 3 * l + a;
    (
        std::array::from_fn(|l| if e(l) < 32 { e(l) as i32 } else { 0 }),
        std::array::from_fn(|l| {
            if e(l) < 32 {
                l as i32
            } else {
                (e(l) - 16) as i32
            }
        }),
    )
}

/// [`scan_keys`] sixteen points at a time: the same f32 operations per point (no FMA), with the kept
/// keys compressed into place. The tail goes through the SSE form.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
fn scan_keys_avx512(f: &GridFrame, m: &M4, xyz: &[[f32; 3]], labels: &[u16], keys: &mut Vec<u64>) {
    use std::arch::x86_64::*;
    const L: usize = 16;
    keys.resize(xyz.len(), 0);
    let (ny, nz) = (f.dims.y as i32, f.dims.z as i32);
    let bulk = xyz.len() / L * L;
    let mut perm = [[_mm512_setzero_si512(); 2]; 3];
    for (a, p) in perm.iter_mut().enumerate() {
        let (first, second) = deinterleave_indices(a);
        // SAFETY: unaligned loads of two local arrays of 16 i32.
        unsafe {
            p[0] = _mm512_loadu_si512(first.as_ptr().cast());
            p[1] = _mm512_loadu_si512(second.as_ptr().cast());
        }
    }
    let shift = [0.0, f.origin[1] - GRID_ORIGIN[1], 0.0];
    let hi = [f.dims.x as f32, ny as f32, nz as f32];
    let h = _mm512_set1_ps(VOXEL_SIZE);
    let zero = _mm512_setzero_ps();
    let mut kept = 0usize;
    let flat = xyz.as_flattened();
    for p0 in (0..bulk).step_by(L) {
        // SAFETY: p0 + 16 <= xyz.len(), so the 48 floats and 16 labels read lie inside the slices, and
        // `kept <= p0` keeps the compressed stores (at most 16 keys) inside `keys`.
        unsafe {
            let src = flat.as_ptr().add(3 * p0);
            let r = [
                _mm512_loadu_ps(src),
                _mm512_loadu_ps(src.add(16)),
                _mm512_loadu_ps(src.add(32)),
            ];
            let mut c = [zero; 3];
            for a in 0..3 {
                c[a] = _mm512_permutex2var_ps(
                    _mm512_permutex2var_ps(r[0], perm[a][0], r[1]),
                    perm[a][1],
                    r[2],
                );
            }
            let mut inside: __mmask16 = 0xFFFF;
            let mut t = [_mm512_setzero_si512(); 3];
            for a in 0..3 {
                let q = _mm512_add_ps(
                    _mm512_add_ps(
                        _mm512_add_ps(
                            _mm512_mul_ps(_mm512_set1_ps(m[a][0]), c[0]),
                            _mm512_mul_ps(_mm512_set1_ps(m[a][1]), c[1]),
                        ),
                        _mm512_mul_ps(_mm512_set1_ps(m[a][2]), c[2]),
                    ),
                    _mm512_set1_ps(m[a][3]),
                );
                let ta = _mm512_div_ps(
                    _mm512_sub_ps(
                        _mm512_sub_ps(q, _mm512_set1_ps(shift[a])),
                        _mm512_set1_ps(GRID_ORIGIN[a]),
                    ),
                    h,
                );
                inside &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(ta, zero)
                    & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(ta, _mm512_set1_ps(hi[a]));
                t[a] = _mm512_cvttps_epi32(ta);
            }
            // Exact for kept points (every index in range); the others are dropped by the compress.
            let v = _mm512_add_epi32(
                _mm512_mullo_epi32(
                    _mm512_add_epi32(_mm512_mullo_epi32(t[0], _mm512_set1_epi32(ny)), t[1]),
                    _mm512_set1_epi32(nz),
                ),
                t[2],
            );
            let lab = _mm256_loadu_si256(labels.as_ptr().add(p0).cast());
            let lo_key = _mm512_or_si512(
                _mm512_slli_epi64::<16>(_mm512_cvtepu32_epi64(_mm512_castsi512_si256(v))),
                _mm512_cvtepu16_epi64(_mm256_castsi256_si128(lab)),
            );
            let hi_key = _mm512_or_si512(
                _mm512_slli_epi64::<16>(_mm512_cvtepu32_epi64(_mm512_extracti64x4_epi64::<1>(v))),
                _mm512_cvtepu16_epi64(_mm256_extracti128_si256::<1>(lab)),
            );
            let out = keys.as_mut_ptr().add(kept);
            let lo_mask = inside as __mmask8;
            _mm512_mask_compressstoreu_epi64(out.cast(), lo_mask, lo_key);
            _mm512_mask_compressstoreu_epi64(
                out.add(lo_mask.count_ones() as usize).cast(),
                (inside >> 8) as __mmask8,
                hi_key,
            );
            kept += inside.count_ones() as usize;
        }
    }
    let mut tail = Vec::new();
    scan_keys_sse(f, m, &xyz[bulk..], &labels[bulk..], &mut tail);
    keys.truncate(kept);
    keys.extend_from_slice(&tail);
}

#[cfg(target_arch = "x86_64")]
fn scan_keys_sse(f: &GridFrame, m: &M4, xyz: &[[f32; 3]], labels: &[u16], keys: &mut Vec<u64>) {
    use std::arch::x86_64::*;
    keys.resize(xyz.len(), 0);
    let (ny, nz) = (f.dims.y, f.dims.z);
    let mut kept = 0;
    // SAFETY: SSE2 is part of the x86_64 baseline; no pointer is dereferenced by the intrinsics.
    unsafe {
        let col = |c: usize| _mm_setr_ps(m[0][c], m[1][c], m[2][c], 0.0);
        let (c0, c1, c2, c3) = (col(0), col(1), col(2), col(3));
        // x - 0.0 is x for every x, -0.0 and NaN included, so the unshifted lanes are unchanged.
        let shift = _mm_setr_ps(0.0, f.origin[1] - GRID_ORIGIN[1], 0.0, 0.0);
        let origin = _mm_setr_ps(GRID_ORIGIN[0], GRID_ORIGIN[1], GRID_ORIGIN[2], 0.0);
        let h = _mm_set1_ps(VOXEL_SIZE);
        // Lane 3 computes t = 0, inside 0..1.
        let hi = _mm_setr_ps(f.dims.x as f32, ny as f32, nz as f32, 1.0);
        let zero = _mm_setzero_ps();
        for (p, &l) in xyz.iter().zip(labels) {
            let q = _mm_add_ps(
                _mm_add_ps(
                    _mm_add_ps(
                        _mm_mul_ps(c0, _mm_set1_ps(p[0])),
                        _mm_mul_ps(c1, _mm_set1_ps(p[1])),
                    ),
                    _mm_mul_ps(c2, _mm_set1_ps(p[2])),
                ),
                c3,
            );
            let t = _mm_div_ps(_mm_sub_ps(_mm_sub_ps(q, shift), origin), h);
            let ok = _mm_and_ps(_mm_cmpge_ps(t, zero), _mm_cmplt_ps(t, hi));
            let ti = _mm_cvttps_epi32(t);
            let i = _mm_cvtsi128_si32(ti) as u32 as usize;
            let j = _mm_cvtsi128_si32(_mm_shuffle_epi32::<1>(ti)) as u32 as usize;
            let k = _mm_cvtsi128_si32(_mm_shuffle_epi32::<2>(ti)) as u32 as usize;
            let v = i
                .wrapping_mul(ny)
                .wrapping_add(j)
                .wrapping_mul(nz)
                .wrapping_add(k);
            keys[kept] = ((v as u64) << 16) | l as u64;
            kept += (_mm_movemask_ps(ok) == 0b1111) as usize;
        }
    }
    keys.truncate(kept);
}

#[cfg(not(target_arch = "x86_64"))]
use scan_keys_portable as scan_keys;

/// Portable form of the SSE `scan_keys`, same contract and same keys.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn scan_keys_portable(
    f: &GridFrame,
    m: &M4,
    xyz: &[[f32; 3]],
    labels: &[u16],
    keys: &mut Vec<u64>,
) {
    keys.resize(xyz.len(), 0);
    let mut kept = 0;
    for (p, &l) in xyz.iter().zip(labels) {
        let (v, inside) = f.voxel_of_unchecked(pose::apply(m, *p));
        keys[kept] = ((v as u64) << 16) | l as u64;
        kept += inside as usize;
    }
    keys.truncate(kept);
}

/// Writes a frame's four files (`<stem>.bin/.label/.invalid/.occluded`), each atomically.
pub fn write_frame(
    dir: &Path,
    stem: &str,
    v: &FrameVoxels,
    dims: GridDims,
    release: Release,
) -> Result<()> {
    // v1.1 files hold the grids as built; only v1.0 needs shifted copies.
    fn in_release<T: Copy + Default>(g: &[T], release: Release) -> Cow<'_, [T]> {
        if release == Release::V1_1 {
            Cow::Borrowed(g)
        } else {
            let mut g = g.to_vec();
            release.from_v11(&mut g);
            Cow::Owned(g)
        }
    }
    let shifted = |g| in_release(g, release);
    let labels = in_release(&v.labels, release);
    write_packed(&dir.join(format!("{stem}.bin")), &shifted(&v.input), dims)?;
    write_labels_raw(&dir.join(format!("{stem}.label")), &labels, dims)?;
    write_packed(
        &dir.join(format!("{stem}.invalid")),
        &shifted(&v.invalid),
        dims,
    )?;
    write_packed(
        &dir.join(format!("{stem}.occluded")),
        &shifted(&v.occluded),
        dims,
    )?;
    Ok(())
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

/// What a run produced.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub sequence: PathBuf,
    pub out_dir: PathBuf,
    pub scans: usize,
    /// Frame indices written, ascending.
    pub frames: Vec<usize>,
    /// Anchors skipped because their future window holds no labelled point.
    pub skipped: Vec<usize>,
    pub threads: usize,
    pub seconds: f64,
    /// Mean wall time of one frame on one thread (load, aggregate, trace, write).
    pub seconds_per_frame: f64,
    /// Means over the written frames.
    pub mean_frame: FrameStats,
}

/// Loaded scans shared by the workers; a scan is read once and dropped when no pending frame needs it.
struct ScanCache<'s> {
    seq: &'s Sequence,
    slots: Vec<Mutex<Option<Arc<LabelledScan>>>>,
}

impl ScanCache<'_> {
    fn get(&self, t: usize) -> Result<Arc<LabelledScan>> {
        let mut slot = self.slots[t]
            .lock()
            .map_err(|_| anyhow::anyhow!("scan cache poisoned by a failed worker"))?;
        if let Some(s) = slot.as_ref() {
            return Ok(s.clone());
        }
        let s = Arc::new(self.seq.load(t)?);
        *slot = Some(s.clone());
        Ok(s)
    }

    fn evict_below(&self, t: usize) {
        for slot in &self.slots[..t.min(self.slots.len())] {
            if let Ok(mut s) = slot.lock() {
                *s = None;
            }
        }
    }
}

/// Builds the voxel files of a whole sequence (see the module docs).
pub fn build_sequence(seq_dir: &Path, opts: &SscOptions, progress: bool) -> Result<Summary> {
    let start = Instant::now();
    if opts.stride == 0 || opts.future_scans == 0 {
        bail!(
            "stride ({}) and future scans ({}) must be at least 1",
            opts.stride,
            opts.future_scans
        );
    }
    raycast::check_dims(opts.grid)?;
    let seq = Sequence::open(seq_dir, opts.tr.as_ref())?;
    let n = seq.len();
    let seq_name = seq_dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let anchors: Vec<usize> = (0..n)
        .step_by(opts.stride)
        .take(opts.max_frames.unwrap_or(usize::MAX))
        .filter(|a| opts.shard.owns(&seq_name, &format!("{a:06}")))
        .collect();
    let out_dir = opts
        .out_dir
        .clone()
        .unwrap_or_else(|| seq_dir.join("voxels"));
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create the output directory {}", out_dir.display()))?;

    let threads = match opts.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        t => t,
    }
    .min(anchors.len())
    .max(1);
    let frame = GridFrame::for_dims(opts.grid);
    let cache = ScanCache {
        seq: &seq,
        slots: (0..n).map(|_| Mutex::new(None)).collect(),
    };
    let bar = if progress {
        let b = ProgressBar::new(anchors.len() as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{msg} [{bar:40}] {pos}/{len} frames, {elapsed} (eta {eta})",
        ) {
            b.set_style(style);
        }
        b.set_message(format!("ssc labels {}", seq_dir.display()));
        b
    } else {
        ProgressBar::hidden()
    };
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let active = Mutex::new(Vec::<usize>::new());
    let results: Mutex<Vec<(usize, Option<FrameStats>, f64)>> = Mutex::new(Vec::new());
    let errors: Mutex<Vec<anyhow::Error>> = Mutex::new(Vec::new());

    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                let mut builder = FrameBuilder::with_frame(frame, opts.input_rule);
                loop {
                    if failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let a = {
                        let Ok(mut act) = active.lock() else { break };
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&a) = anchors.get(k) else { break };
                        act.push(a);
                        a
                    };
                    let t0 = Instant::now();
                    let res = run_frame(&mut builder, &cache, &seq, a, opts, &out_dir);
                    if let Ok(mut act) = active.lock() {
                        act.retain(|&x| x != a);
                        let low = act.iter().copied().min().unwrap_or_else(|| {
                            anchors
                                .get(next.load(Ordering::Relaxed))
                                .copied()
                                .unwrap_or(n)
                        });
                        // Later anchors still read up to `past_scans` scans before themselves.
                        cache.evict_below(low.saturating_sub(opts.past_scans));
                    }
                    match res {
                        Ok(written) => {
                            if let Ok(mut r) = results.lock() {
                                r.push((a, written, t0.elapsed().as_secs_f64()));
                            }
                            bar.inc(1);
                        }
                        Err(e) => {
                            failed.store(true, Ordering::Relaxed);
                            if let Ok(mut errs) = errors.lock() {
                                errs.push(
                                    e.context(format!("frame {a:06} of {}", seq_dir.display())),
                                );
                            }
                            break;
                        }
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut errors = errors
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker thread panicked"))?;
    if let Some(e) = errors.pop() {
        return Err(e);
    }
    let mut results = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker thread panicked"))?;
    results.sort_by_key(|r| r.0);
    let written: Vec<(usize, FrameStats, f64)> = results
        .iter()
        .filter_map(|r| r.1.map(|s| (r.0, s, r.2)))
        .collect();
    let k = written.len().max(1) as f64;
    let seconds_per_frame = written.iter().map(|r| r.2).sum::<f64>() / k;
    let mean_frame = FrameStats {
        aggregate_s: written.iter().map(|r| r.1.aggregate_s).sum::<f64>() / k,
        visibility_s: written.iter().map(|r| r.1.visibility_s).sum::<f64>() / k,
        traces: written.iter().map(|r| r.1.traces).sum::<u64>() / k as u64,
        steps: written.iter().map(|r| r.1.steps).sum::<u64>() / k as u64,
    };
    Ok(Summary {
        sequence: seq_dir.to_path_buf(),
        out_dir,
        scans: n,
        frames: written.iter().map(|r| r.0).collect(),
        skipped: results
            .iter()
            .filter(|r| r.1.is_none())
            .map(|r| r.0)
            .collect(),
        threads,
        seconds: start.elapsed().as_secs_f64(),
        seconds_per_frame,
        mean_frame,
    })
}

/// Loads the window of anchor `a`, builds and writes it; `Ok(None)` when the frame is skipped.
fn run_frame(
    builder: &mut FrameBuilder,
    cache: &ScanCache,
    seq: &Sequence,
    a: usize,
    opts: &SscOptions,
    out_dir: &Path,
) -> Result<Option<FrameStats>> {
    let window = scan_window(a, opts.past_scans, opts.future_scans, seq.len());
    let anchor_scan = cache.get(a)?;
    let others: Vec<(usize, Arc<LabelledScan>)> = window
        .into_iter()
        .map(|t| cache.get(t).map(|s| (t, s)))
        .collect::<Result<_>>()?;
    // The reference's frame test: some labelled point in the (future) window (outliers count).
    let labelled: usize = others.iter().map(|(_, s)| s.n_labelled).sum();
    if labelled == 0 {
        return Ok(None);
    }
    let va_inv = pose::invert_pose(&seq.poses[a], a)?;
    let anchor = WindowScan {
        scan: &anchor_scan,
        to_anchor: pose::relative(&va_inv, &seq.poses[a]),
    };
    let future: Vec<WindowScan> = others
        .iter()
        .map(|(t, s)| WindowScan {
            scan: s,
            to_anchor: pose::relative(&va_inv, &seq.poses[*t]),
        })
        .collect();
    let voxels = builder.build(&anchor, &future);
    write_frame(out_dir, &format!("{a:06}"), voxels, opts.grid, opts.release)?;
    Ok(Some(voxels.stats))
}

#[cfg(test)]
mod tests {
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
