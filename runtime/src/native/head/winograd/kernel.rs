//! The Winograd head's kernels: conv0 (direct, one x row at a time) and the F(4,3) x F(2,3)
//! convolution, its transforms and its fused stores, for one pair of x rows at a time.

use super::{Geom, Plan, WConv, LANES, MAX_TILES, M_LEN, OUTS, OUTS_X, POINTS, POINTS_X, U_LEN};
use crate::native::head::gate::any;
use crate::native::head::volume::Volume;
use crate::native::head::{arg_max_from, Ptr, Store, PLANES};
use crate::native::simd::{Isa, IsaKind, Portable, Simd};

/// One Winograd convolution for x tile `i`: rows `x0 = tile_x0(i, d)` and `x0 + d` (when inside).
///
/// # Safety
/// `input` and the store's buffers have geometry `geom` (this plan's dims); `i < x_tiles(nx, d)`, and
/// no other thread writes the tile's rows.
pub(super) unsafe fn conv_tile(
    isa: Isa,
    conv: &WConv,
    input: Ptr<f32>,
    geom: &Geom,
    store: Store,
    gate: Option<&[u64]>,
    i: usize,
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
            (IsaKind::Avx512 | IsaKind::Avx2, false) => avx2_rows::<1, 8>(&job, i),
            #[cfg(target_arch = "x86_64")]
            (IsaKind::Avx512 | IsaKind::Avx2, true) => avx2_rows::<3, 4>(&job, i),
            (_, false) => job.rows::<Portable, 1, 8>(i),
            (_, true) => job.rows::<Portable, 3, 4>(i),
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
unsafe fn avx2_rows<const OV: usize, const NT: usize>(job: &Job, i: usize) {
    // SAFETY: as for `avx2_conv0`.
    unsafe { job.rows::<crate::native::simd::Avx2, OV, NT>(i) }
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

/// Tiles along x for dilation `d`: blocks of `2d` rows, `d` interleaved pairs `x0, x0 + d` each.
pub(super) fn x_tiles(nx: usize, d: usize) -> usize {
    nx.div_ceil(OUTS_X * d) * d
}

/// First row of x tile `i` (may lie past the grid for a ragged last block: such a tile is empty).
pub(super) fn tile_x0(i: usize, d: usize) -> usize {
    OUTS_X * d * (i / d) + i % d
}

/// The rows of x tile `i` inside an `nx`-row grid: `x0` and `x0 + d`, or fewer at the edge.
pub(super) fn tile_rows(i: usize, d: usize, nx: usize) -> impl Iterator<Item = usize> {
    (tile_x0(i, d)..nx).step_by(d).take(OUTS_X)
}

/// `B^T d` for F(2,3).
#[inline(always)]
unsafe fn input_transform_x<S: Simd>(d: [S::V; POINTS_X]) -> [S::V; POINTS_X] {
    // SAFETY: register arithmetic only; the caller runs on a CPU with `S`'s instruction set.
    unsafe {
        [
            S::sub(d[0], d[2]),
            S::add(d[1], d[2]),
            S::sub(d[2], d[1]),
            S::sub(d[1], d[3]),
        ]
    }
}

/// `A^T m` for F(2,3): output 0 never reads point 3, output 1 never point 0, so a row the tile does
/// not store may read anything.
#[inline(always)]
unsafe fn output_transform_x<S: Simd>(m: [S::V; POINTS_X]) -> [S::V; OUTS_X] {
    // SAFETY: register arithmetic only; the caller runs on a CPU with `S`'s instruction set.
    unsafe {
        [
            S::add(S::add(m[0], m[1]), m[2]),
            S::sub(S::sub(m[1], m[2]), m[3]),
        ]
    }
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
    /// All (z, y tile) outputs of x tile `i`: `OV` vectors of output channels, `NT` tiles in flight.
    /// A tile is 4 y outputs (F(4,3), `d` apart) times 2 x rows (F(2,3), `d` apart), read from 6 x 4
    /// inputs per z tap; its 24 Winograd points are independent 3-tap (z) convolutions.
    ///
    /// # Safety
    /// `input` and the store's buffers have geometry `geom`; `i < x_tiles(nx, d)`, and only this
    /// thread writes the tile's rows; `S::LANES == 8`.
    #[inline(always)]
    // Register-blocked loops over two small constant dimensions read clearest as indices.
    #[allow(clippy::needless_range_loop)]
    unsafe fn rows<S: Simd, const OV: usize, const NT: usize>(&self, i: usize) {
        const { assert!(NT <= MAX_TILES && OV <= 3) };
        let [nz, nx, ny] = self.geom.dims;
        let d = self.conv.dilation;
        let x0 = tile_x0(i, d);
        if x0 >= nx {
            return;
        }
        let x1 = x0 + d;
        let two = x1 < nx;
        let nt = tiles(ny, d);
        let (row, plane) = (self.geom.row as isize, self.geom.plane as isize);
        let di = d as isize;
        // The four x inputs relative to row x0; without a second row, its last input (read only by the
        // second row's output) repeats row x1, which lies in the margin.
        let xin: [isize; POINTS_X] = [-di, 0, di, if two { 2 * di } else { di }].map(|k| k * row);
        let zin: [isize; 3] = [-di, 0, di].map(|k| k * plane);
        let mut u = [0.0f32; U_LEN];
        let mut m = [0.0f32; M_LEN];
        // The gated tiles of one z row, or `None` for all of them.
        let mut active: Vec<usize> = Vec::new();
        // SAFETY: every load is at row x0 shifted by `d * [-1, 2]` rows (only when row x0 + d is
        // interior, so at most row nx - 1 + d; else by at most `d`) and `d * [-1, 1]` planes, at a y in
        // `[y0 - d, y0 + 4d]` with `y0 < 4d * ceil(ny / 4d)`, i.e. within `[-PAD, ny + 5d - 2] ⊂
        // [-PAD, ny + TAIL)`: inside the margins (`d <= PAD`). `u` and `m` are indexed below
        // `3 * NT * 192` and `24 * NT * OV * 8`, within their lengths (`NT <= MAX_TILES`, `OV <= 3`).
        // Stores go to `y < ny` of rows x0 and x1 (when `two`) only (`store`).
        unsafe {
            let w0 = self.conv.w.as_ptr();
            for z in 0..nz {
                let src = self.input.add(self.geom.at(z, x0, 0));
                let masks = self.gate.map(|g| {
                    let m1 = if two { g[x1 * nz + z] } else { 0 };
                    [g[x0 * nz + z], m1]
                });
                if let Some([m0, m1]) = masks {
                    if m0 | m1 == 0 {
                        continue;
                    }
                    active.clear();
                    active.extend((0..nt).filter(|&t| {
                        let y0 = tile_y0(t, d);
                        y0 < ny && any(m0 | m1, y0, (y0 + (OUTS - 1) * d + 1).min(ny))
                    }));
                }
                let count = if masks.is_some() { active.len() } else { nt };
                let tile = |k: usize| if masks.is_some() { active[k] } else { k };
                for g in (0..count).step_by(NT) {
                    let cnt = (count - g).min(NT);
                    // Tiles past `cnt` keep the last group's (finite) transforms; their sums are dropped.
                    for (dz, &zo) in zin.iter().enumerate() {
                        for t in 0..cnt {
                            let y0 = tile_y0(tile(g + t), d) as isize;
                            let q = src.offset(zo + (y0 - di) * PLANES as isize);
                            let ex: [[S::V; POINTS_X]; POINTS] = std::array::from_fn(|j| {
                                input_transform_x::<S>(std::array::from_fn(|k| {
                                    S::load(q.offset(xin[k]).add(j * d * PLANES))
                                }))
                            });
                            let dst = u
                                .as_mut_ptr()
                                .add((dz * NT + t) * POINTS * POINTS_X * PLANES);
                            for k in 0..POINTS_X {
                                let uy = input_transform::<S>(std::array::from_fn(|j| ex[j][k]));
                                for (p, v) in uy.iter().enumerate() {
                                    S::store(dst.add((p * POINTS_X + k) * PLANES), *v);
                                }
                            }
                        }
                    }
                    for pt in 0..POINTS * POINTS_X {
                        let mut acc = [[S::zero(); NT]; OV];
                        let mut w = w0.add(pt * 3 * PLANES * OV * LANES);
                        for dz in 0..3 {
                            let ub = u.as_ptr().add((dz * NT * POINTS * POINTS_X + pt) * PLANES);
                            for ic in 0..PLANES {
                                let wv: [S::V; OV] =
                                    std::array::from_fn(|o| S::load(w.add(o * LANES)));
                                w = w.add(OV * LANES);
                                for t in 0..NT {
                                    let b = S::splat(*ub.add(t * POINTS * POINTS_X * PLANES + ic));
                                    for o in 0..OV {
                                        acc[o][t] = S::fma(b, wv[o], acc[o][t]);
                                    }
                                }
                            }
                        }
                        for t in 0..NT {
                            for (o, a) in acc.iter().enumerate() {
                                S::store(
                                    m.as_mut_ptr().add(((pt * NT + t) * OV + o) * LANES),
                                    a[t],
                                );
                            }
                        }
                    }
                    for t in 0..cnt {
                        let y0 = tile_y0(tile(g + t), d);
                        let mut outv = [[[S::zero(); OV]; OUTS]; OUTS_X];
                        for o in 0..OV {
                            let bias = S::load(self.conv.bias.as_ptr().add(o * LANES));
                            // A^T along x for each y point, then A^T along y for each x output.
                            let mx: [[S::V; OUTS_X]; POINTS] = std::array::from_fn(|p| {
                                output_transform_x::<S>(std::array::from_fn(|k| {
                                    let pt = p * POINTS_X + k;
                                    S::load(m.as_ptr().add(((pt * NT + t) * OV + o) * LANES))
                                }))
                            });
                            for r in 0..OUTS_X {
                                let ys = output_transform::<S>(std::array::from_fn(|p| mx[p][r]));
                                for (k, y) in ys.iter().enumerate() {
                                    outv[r][k][o] = S::add(*y, bias);
                                }
                            }
                        }
                        let y_end = (y0 + (OUTS - 1) * d + 1).min(ny);
                        for (r, x) in [x0, x1].into_iter().enumerate() {
                            if r == 1 && !two {
                                break;
                            }
                            // A row stores only the tiles its own set holds.
                            if masks.is_some_and(|ms| !any(ms[r], y0, y_end)) {
                                continue;
                            }
                            for (k, v) in outv[r].iter().enumerate() {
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
