//! The Winograd head's kernels: conv0 (direct) and the per-row F(4,3) convolution, its transforms and
//! its fused stores, for one x row at a time.

use super::{Geom, Plan, WConv, LANES, MAX_TILES, M_LEN, OUTS, POINTS, U_LEN};
use crate::native::head::gate::any;
use crate::native::head::volume::Volume;
use crate::native::head::{arg_max_from, Ptr, Store, PLANES};
use crate::native::simd::{Isa, IsaKind, Portable, Simd};

/// One Winograd convolution for one x row.
///
/// # Safety
/// `input` and the store's buffers have geometry `geom` (this plan's dims); `x < nx`, and no other
/// thread writes row `x`.
pub(super) unsafe fn conv_rows(
    isa: Isa,
    conv: &WConv,
    input: Ptr<f32>,
    geom: &Geom,
    store: Store,
    gate: Option<&[u64]>,
    x: usize,
) {
    let job = Job {
        conv,
        input: input.0,
        geom,
        store,
        gate,
    };
    // SAFETY: as for `conv0_rows`.
    unsafe {
        match (isa.kind(), matches!(store, Store::Classes { .. })) {
            #[cfg(target_arch = "x86_64")]
            (IsaKind::Avx512 | IsaKind::Avx2, false) => avx2_rows::<1, 8>(&job, x),
            #[cfg(target_arch = "x86_64")]
            (IsaKind::Avx512 | IsaKind::Avx2, true) => avx2_rows::<3, 4>(&job, x),
            (_, false) => job.rows::<Portable, 1, 8>(x),
            (_, true) => job.rows::<Portable, 3, 4>(x),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn avx2_conv0(
    plan: &Plan,
    input: &Volume,
    out: Ptr<f32>,
    geom: &Geom,
    gate: Option<&[u64]>,
    x: usize,
) {
    // SAFETY: this function enables the features `Avx2` is written for (an AVX-512 token implies
    // them, see `Isa::available`); the caller's contract carries over.
    unsafe { conv0_generic::<crate::native::simd::Avx2>(plan, input, out, geom, gate, x) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2_rows<const OV: usize, const NT: usize>(job: &Job, x: usize) {
    // SAFETY: as for `avx2_conv0`.
    unsafe { job.rows::<crate::native::simd::Avx2, OV, NT>(x) }
}

/// conv0 + ReLU: eight y voxels at a time, each an 8-channel accumulator, 27 broadcast taps.
#[inline(always)]
pub(super) unsafe fn conv0_generic<S: Simd>(
    plan: &Plan,
    input: &Volume,
    out: Ptr<f32>,
    geom: &Geom,
    gate: Option<&[u64]>,
    x: usize,
) {
    let [nz, _, ny] = plan.dims;
    let taps = input.taps(1);
    // SAFETY: `S::LANES == 8 == PLANES` for every `S` this is instantiated with; a block starts at an
    // interior voxel and its 8 voxels plus a 1-voxel tap stay within the input row's padding (rows
    // are padded to 32 voxels plus the margin); outputs are stored only for `y < ny`, into row `x`.
    unsafe {
        let src = input.data().as_ptr();
        let w = plan.conv0.w.as_ptr();
        let bias = S::load(plan.conv0.bias.as_ptr());
        for z in 0..nz {
            let mask = gate.map(|g| g[x * nz + z]);
            for y0 in (0..ny).step_by(8) {
                if mask.is_some_and(|m| !any(m, y0, (y0 + 8).min(ny))) {
                    continue;
                }
                let base = src.add(input.at(0, z, x, y0));
                let mut acc = [bias; 8];
                for (t, &off) in taps.iter().enumerate() {
                    let wv = S::load(w.add(t * PLANES));
                    let q = base.offset(off);
                    for (v, a) in acc.iter_mut().enumerate() {
                        *a = S::fma(S::splat(*q.add(v)), wv, *a);
                    }
                }
                for (v, a) in acc.iter().enumerate().take(ny - y0) {
                    S::store(out.0.add(geom.at(z, x, y0 + v)), S::relu(*a));
                }
            }
        }
    }
}

/// One Winograd convolution's inputs and outputs.
struct Job<'a> {
    conv: &'a WConv,
    input: *const f32,
    geom: &'a Geom,
    store: Store,
    /// Row masks `[X][Z]` of the outputs to compute (`gate::Sets`); `None`: all.
    gate: Option<&'a [u64]>,
}

/// Tiles of one row for dilation `d`: blocks of `4d` outputs, `d` interleaved tiles each.
pub(super) fn tiles(ny: usize, d: usize) -> usize {
    ny.div_ceil(OUTS * d) * d
}

/// First output of tile `i`.
pub(super) fn tile_y0(i: usize, d: usize) -> usize {
    OUTS * d * (i / d) + i % d
}

/// `B^T d` for F(4,3).
#[inline(always)]
unsafe fn input_transform<S: Simd>(d: [S::V; POINTS]) -> [S::V; POINTS] {
    // SAFETY: register arithmetic only; the caller runs on a CPU with `S`'s instruction set.
    unsafe {
        let (four, two) = (S::splat(4.0), S::splat(2.0));
        let neg4 = S::splat(-4.0);
        let a = S::fma(neg4, d[2], d[4]); // d4 - 4 d2
        let b = S::fma(neg4, d[1], d[3]); // d3 - 4 d1
        let c = S::sub(d[4], d[2]);
        let e = S::mul(two, S::sub(d[3], d[1]));
        [
            S::fma(S::splat(-5.0), d[2], S::fma(four, d[0], d[4])),
            S::add(a, b),
            S::sub(a, b),
            S::add(c, e),
            S::sub(c, e),
            S::fma(S::splat(-5.0), d[3], S::fma(four, d[1], d[5])),
        ]
    }
}

/// `A^T m` for F(4,3).
#[inline(always)]
unsafe fn output_transform<S: Simd>(m: [S::V; POINTS]) -> [S::V; OUTS] {
    // SAFETY: register arithmetic only; the caller runs on a CPU with `S`'s instruction set.
    unsafe {
        let a = S::add(m[1], m[2]);
        let b = S::sub(m[1], m[2]);
        let c = S::add(m[3], m[4]);
        let e = S::sub(m[3], m[4]);
        [
            S::add(S::add(m[0], a), c),
            S::fma(S::splat(2.0), e, b),
            S::fma(S::splat(4.0), c, a),
            S::add(S::fma(S::splat(8.0), e, b), m[5]),
        ]
    }
}

impl Job<'_> {
    /// All (z, tile) outputs of row `x`: `OV` vectors of output channels, `NT` tiles in flight.
    ///
    /// # Safety
    /// `input` and the store's buffers have geometry `geom`; `x < nx`, and only this thread writes row
    /// `x`; `S::LANES == 8`.
    #[inline(always)]
    // Register-blocked loops over two small constant dimensions read clearest as indices.
    #[allow(clippy::needless_range_loop)]
    unsafe fn rows<S: Simd, const OV: usize, const NT: usize>(&self, x: usize) {
        const { assert!(NT <= MAX_TILES && OV <= 3) };
        let [nz, _, ny] = self.geom.dims;
        let d = self.conv.dilation;
        let nt = tiles(ny, d);
        let (row, plane) = (self.geom.row as isize, self.geom.plane as isize);
        let mut offs = [0isize; 9];
        for (i, o) in offs.iter_mut().enumerate() {
            let (dz, dx) = (i as isize / 3 - 1, i as isize % 3 - 1);
            *o = d as isize * (dz * plane + dx * row);
        }
        let mut u = [0.0f32; U_LEN];
        let mut m = [0.0f32; M_LEN];
        // The gated tiles of one z row, or `None` for all of them.
        let mut active: Vec<usize> = Vec::new();
        // SAFETY: every load is at an interior voxel's (z, x) row shifted by at most `d <= PAD` rows and
        // planes, and at a y in `[y0 - d, y0 + 4d]` with `y0 < 4d * ceil(ny / 4d)`, i.e. within
        // `[-PAD, ny + 5d - 2] ⊂ [-PAD, ny + TAIL)`: inside the margins. `u` and `m` are indexed below
        // `9 * NT * 48` and `6 * NT * OV * 8`, within their lengths (`NT <= MAX_TILES`, `OV <= 3`).
        // Stores go to `y < ny` of row `x` only (`store`).
        unsafe {
            let w0 = self.conv.w.as_ptr();
            for z in 0..nz {
                let src = self.input.add(self.geom.at(z, x, 0));
                let gated = self.gate.map(|g| g[x * nz + z]);
                if let Some(mask) = gated {
                    if mask == 0 {
                        continue;
                    }
                    active.clear();
                    active.extend((0..nt).filter(|&i| {
                        let y0 = tile_y0(i, d);
                        y0 < ny && any(mask, y0, (y0 + (OUTS - 1) * d + 1).min(ny))
                    }));
                }
                let count = if gated.is_some() { active.len() } else { nt };
                let tile = |k: usize| if gated.is_some() { active[k] } else { k };
                for g in (0..count).step_by(NT) {
                    let cnt = (count - g).min(NT);
                    // Tiles past `cnt` keep the last group's (finite) transforms; their sums are dropped.
                    for (tap, &off) in offs.iter().enumerate() {
                        for t in 0..cnt {
                            let y0 = tile_y0(tile(g + t), d) as isize;
                            let q = src.offset(off + (y0 - d as isize) * PLANES as isize);
                            let dv: [S::V; POINTS] =
                                std::array::from_fn(|j| S::load(q.add(j * d * PLANES)));
                            let uv = input_transform::<S>(dv);
                            let dst = u.as_mut_ptr().add((tap * NT + t) * POINTS * PLANES);
                            for (p, v) in uv.iter().enumerate() {
                                S::store(dst.add(p * PLANES), *v);
                            }
                        }
                    }
                    for p in 0..POINTS {
                        let mut acc = [[S::zero(); NT]; OV];
                        let mut w = w0.add(p * 9 * PLANES * OV * LANES);
                        for tap in 0..9 {
                            let ub = u.as_ptr().add(tap * NT * POINTS * PLANES + p * PLANES);
                            for ic in 0..PLANES {
                                let wv: [S::V; OV] =
                                    std::array::from_fn(|o| S::load(w.add(o * LANES)));
                                w = w.add(OV * LANES);
                                for t in 0..NT {
                                    let b = S::splat(*ub.add(t * POINTS * PLANES + ic));
                                    for o in 0..OV {
                                        acc[o][t] = S::fma(b, wv[o], acc[o][t]);
                                    }
                                }
                            }
                        }
                        for t in 0..NT {
                            for (o, a) in acc.iter().enumerate() {
                                S::store(m.as_mut_ptr().add(((p * NT + t) * OV + o) * LANES), a[t]);
                            }
                        }
                    }
                    for t in 0..cnt {
                        let y0 = tile_y0(tile(g + t), d);
                        let mut outv = [[S::zero(); OV]; OUTS];
                        for o in 0..OV {
                            let mp: [S::V; POINTS] = std::array::from_fn(|p| {
                                S::load(m.as_ptr().add(((p * NT + t) * OV + o) * LANES))
                            });
                            let bias = S::load(self.conv.bias.as_ptr().add(o * LANES));
                            for (k, y) in output_transform::<S>(mp).iter().enumerate() {
                                outv[k][o] = S::add(*y, bias);
                            }
                        }
                        for (k, v) in outv.iter().enumerate() {
                            let y = y0 + k * d;
                            if y < ny {
                                self.store::<S, OV>(z, x, y, v);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Stores one voxel's outputs.
    ///
    /// # Safety
    /// `(z, x, y)` is an interior voxel of row `x`, which only this thread writes; for
    /// [`Store::Classes`] `OV * 8 >= NUM_CLASSES`.
    #[inline(always)]
    unsafe fn store<S: Simd, const OV: usize>(&self, z: usize, x: usize, y: usize, v: &[S::V; OV]) {
        // SAFETY: the caller's contract; `at` of an interior voxel indexes 8 floats inside every volume
        // of this geometry, and `(x * ny + y) * nz + z` (+ `c * n`) indexes inside the label (hit,
        // logit) buffers `Plan::run` checked.
        unsafe {
            match self.store {
                Store::Volume { out, addend, relu } => {
                    let at = self.geom.at(z, x, y);
                    let mut r = v[0];
                    if let Some(a) = addend {
                        r = S::add(r, S::load(a.0.add(at)));
                    }
                    if relu {
                        r = S::relu(r);
                    }
                    S::store(out.0.add(at), r);
                }
                Store::Classes {
                    labels,
                    logits,
                    hit,
                    prior,
                } => {
                    let [nz, nx, ny] = self.geom.dims;
                    let mut vals = [0.0f32; 3 * LANES];
                    for (o, vo) in v.iter().enumerate() {
                        S::store(vals.as_mut_ptr().add(o * LANES), *vo);
                    }
                    let classes = &mut vals[..crate::grid::NUM_CLASSES];
                    if let Some(p) = prior {
                        p.add_to(x, y, z, classes);
                    }
                    let classes = &*classes;
                    let at = (x * ny + y) * nz + z;
                    // A hit voxel (the observed-voxel rule) never considers empty.
                    let from = usize::from(hit.is_some_and(|h| *h.0.add(at) != 0));
                    let best = arg_max_from(classes, from);
                    *labels.0.add(at) = best;
                    if let Some(lg) = logits {
                        let n = nx * ny * nz;
                        for (c, &l) in classes.iter().enumerate() {
                            *lg.0.add(c * n + at) = l;
                        }
                    }
                }
            }
        }
    }
}
