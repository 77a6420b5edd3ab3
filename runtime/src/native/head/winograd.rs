//! The head's 3x3x3 convolutions with half the multiplies: 1D Winograd F(4,3) along y, direct along z
//! and x.
//!
//! Why: direct convolution cannot bring the 1:1 head under the FMA bound (~62 GFLOP); the same
//! outputs, exactly in real arithmetic, cost 13.5 instead of 27 multiplies per input-output channel pair
//! this way. For dilation `d` the taps `y - d, y, y + d` only ever meet voxels of one residue of `y`
//! mod `d`, so a tile is four outputs `y0, y0 + d, y0 + 2d, y0 + 3d` read from six inputs `d` apart:
//! dilation costs nothing extra. Each tile's six inputs become six Winograd points (`B^T d`); every
//! point is then an independent 9-tap (z, x) convolution with the y kernels folded in (`W_p = G g`),
//! and `A^T` turns the six sums back into four outputs, fused with bias, residual, ReLU or arg-max.
//!
//! The activations are channel-last (`[Z][X][Y][8]`, one 8-lane vector per voxel), so the transforms
//! are plain vector adds over 8 channels and the multiplies broadcast one transformed input against the
//! 8 (or 24) output channels of one weight: no transposes anywhere. The input transform is redone for
//! each of the 9 (z, x) taps that read a tile instead of stored: it runs on the adder pipes beside the
//! FMAs and keeps the working set in L1, where a stored transform would move 1.5x the volume through
//! memory. conv0 (one input channel) stays direct. Only 8-lane code exists: on AVX-512 CPUs it runs as
//! AVX2 (an AVX-512 `Isa` implies AVX2+FMA), which is why the default there stays direct.

use super::volume::{advise_huge_pages, Volume};
use super::{Ptr, Store, PLANES};
use crate::native::simd::{Isa, IsaKind, Portable, Simd};
use crate::native::ConvWeights;
use anyhow::{ensure, Result};
use rayon::prelude::*;

/// Zero margin before z, x and y: the largest dilation.
const PAD: usize = 3;
/// Zero margin after each y row: the last tile of a row reads up to `5d - 2` voxels past it.
const TAIL: usize = 16;
/// Winograd points per tile and outputs per tile, F(4,3).
const POINTS: usize = 6;
const OUTS: usize = 4;
/// Tiles in flight per multiply loop: 8 (8-channel convolutions) or 4 (24-lane class convolution),
/// so accumulators stay within the 16 vector registers.
const MAX_TILES: usize = 8;
/// Lanes of one output-channel vector.
const LANES: usize = 8;
const U_LEN: usize = 9 * MAX_TILES * POINTS * PLANES;
const M_LEN: usize = POINTS * MAX_TILES * 3 * LANES;

/// `G`, F(4,3): the y kernel `g` becomes six points `G g`.
const G: [[f64; 3]; POINTS] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Where the voxels of a channel-last volume `[Z][X][Y][8]` lie: zero margins of `PAD` around z and
/// x, `PAD` before and `TAIL` after each y row.
#[derive(Clone, Copy)]
struct Geom {
    dims: [usize; 3],
    /// Floats between x rows and between z planes.
    row: usize,
    plane: usize,
}

impl Geom {
    fn new(dims: [usize; 3]) -> Geom {
        let [_, x, y] = dims;
        let row = (PAD + y + TAIL) * PLANES;
        Geom {
            dims,
            row,
            plane: row * (x + 2 * PAD),
        }
    }

    fn len(&self) -> usize {
        self.plane * (self.dims[0] + 2 * PAD)
    }

    /// Index of channel 0 of interior voxel (z, x, y).
    #[inline(always)]
    fn at(&self, z: usize, x: usize, y: usize) -> usize {
        (z + PAD) * self.plane + (x + PAD) * self.row + (y + PAD) * PLANES
    }
}

/// A channel-last volume. Only the interior is ever written, so the margins stay zero across calls.
struct ClVolume {
    geom: Geom,
    data: Vec<f32>,
}

impl ClVolume {
    fn zeros(dims: [usize; 3]) -> ClVolume {
        let geom = Geom::new(dims);
        let data = vec![0.0; geom.len()];
        advise_huge_pages(&data);
        ClVolume { geom, data }
    }
}

/// The three volumes the Winograd head passes between its convolutions (~3 x 87 MB at 1:1).
pub struct Buffers {
    x0: ClVolume,
    t: ClVolume,
    sum: ClVolume,
}

/// conv0 (1 -> 8 channels), direct: weights `[tap][oc]`.
struct Conv0 {
    w: Vec<f32>,
    bias: Vec<f32>,
}

/// One 8-input-channel convolution in Winograd form: `w[p][tap][ic][oc]` with `oc` padded to `ocp`
/// (8, or 24 for the 20 classes; the padding is zero and never read back).
struct WConv {
    dilation: usize,
    w: Vec<f32>,
    bias: Vec<f32>,
}

impl WConv {
    fn new(cw: &ConvWeights, dilation: usize, ocp: usize) -> Result<WConv> {
        let oc = cw.shape.first().copied().unwrap_or(0);
        ensure!(
            cw.shape == [oc, PLANES, 3, 3, 3] && (1..=ocp).contains(&oc) && cw.bias.len() == oc,
            "head convolution has weight shape {:?} and {} biases, expected [1..={ocp}, {PLANES}, 3, 3, 3]",
            cw.shape,
            cw.bias.len()
        );
        ensure!(
            (1..=PAD).contains(&dilation),
            "head dilation {dilation} outside 1..={PAD}"
        );
        let mut w = vec![0.0f32; POINTS * 9 * PLANES * ocp];
        for (p, g) in G.iter().enumerate() {
            for tap in 0..9 {
                for ic in 0..PLANES {
                    for o in 0..oc {
                        let k = ((o * PLANES + ic) * 9 + tap) * 3;
                        let v: f64 = (0..3).map(|ky| g[ky] * cw.weight[k + ky] as f64).sum();
                        w[((p * 9 + tap) * PLANES + ic) * ocp + o] = v as f32;
                    }
                }
            }
        }
        let mut bias = vec![0.0; ocp];
        bias[..oc].copy_from_slice(&cw.bias);
        Ok(WConv { dilation, w, bias })
    }
}

/// The head's weights in the forms this module computes with.
pub struct Plan {
    dims: [usize; 3],
    conv0: Conv0,
    branches: Vec<(WConv, WConv)>,
    classes: WConv,
}

impl Plan {
    pub fn new(
        dims: [usize; 3],
        conv0: &ConvWeights,
        conv1: &[ConvWeights],
        conv2: &[ConvWeights],
        classes: &ConvWeights,
        dilations: &[usize],
    ) -> Result<Plan> {
        ensure!(
            conv1.len() == dilations.len() && conv2.len() == dilations.len(),
            "head: {} conv1, {} conv2 and {} dilations; expected one of each per branch",
            conv1.len(),
            conv2.len(),
            dilations.len()
        );
        for c in std::iter::once(conv0)
            .chain(conv1)
            .chain(conv2)
            .chain([classes])
        {
            ensure!(
                c.weight.len() == c.shape.iter().product::<usize>(),
                "head convolution holds {} weights for shape {:?}",
                c.weight.len(),
                c.shape
            );
        }
        ensure!(
            conv0.shape == [PLANES, 1, 3, 3, 3] && conv0.bias.len() == PLANES,
            "head conv0 has weight shape {:?}, expected [{PLANES}, 1, 3, 3, 3]",
            conv0.shape
        );
        let mut w = vec![0.0; 27 * PLANES];
        for o in 0..PLANES {
            for tap in 0..27 {
                w[tap * PLANES + o] = conv0.weight[o * 27 + tap];
            }
        }
        let branches = conv1
            .iter()
            .zip(conv2)
            .zip(dilations)
            .map(|((a, b), &d)| Ok((WConv::new(a, d, PLANES)?, WConv::new(b, d, PLANES)?)))
            .collect::<Result<Vec<_>>>()?;
        ensure!(!branches.is_empty(), "head without ASPP branches");
        Ok(Plan {
            dims,
            conv0: Conv0 {
                w,
                bias: conv0.bias.clone(),
            },
            branches,
            classes: WConv::new(classes, 1, 3 * LANES)?,
        })
    }

    pub fn buffers(&self) -> Buffers {
        Buffers {
            x0: ClVolume::zeros(self.dims),
            t: ClVolume::zeros(self.dims),
            sum: ClVolume::zeros(self.dims),
        }
    }

    /// The head on `input` (channel 0 holds the map; its geometry is the direct head's): labels
    /// `[X][Y][Z]`, and logits `[C][X][Y][Z]` for the first `C` classes when given.
    pub fn run(
        &self,
        isa: Isa,
        input: &Volume,
        bufs: &mut Buffers,
        labels: &mut [u8],
        logits: Option<&mut [f32]>,
    ) -> Result<()> {
        let n: usize = self.dims.iter().product();
        let classes = crate::grid::NUM_CLASSES;
        ensure!(
            input.dims() == self.dims
                && [&bufs.x0, &bufs.t, &bufs.sum]
                    .iter()
                    .all(|b| b.geom.dims == self.dims && b.data.len() == b.geom.len())
                && labels.len() == n
                && logits.as_ref().is_none_or(|l| l.len() == n * classes),
            "Winograd head buffers do not match its {:?} grid",
            self.dims
        );
        ensure!(
            self.classes.bias.len() >= classes,
            "Winograd head has fewer than {classes} classes"
        );
        let Buffers { x0, t, sum } = bufs;
        let [x0p, tp, sump] = [x0, t, sum].map(|v| Ptr(v.data.as_mut_ptr()));
        let last = self.branches.len() - 1;
        // SAFETY (all calls below): the volumes and outputs have this plan's geometry (checked above);
        // each call reads one volume and writes another (or, for the residual sum, the voxel it read).
        unsafe {
            let geom = &Geom::new(self.dims);
            self.each_x(|x| self.conv0_rows(isa, input, x0p, geom, x));
            for (b, (c1, c2)) in self.branches.iter().enumerate() {
                let store = Store::Volume {
                    out: tp,
                    addend: None,
                    relu: true,
                };
                self.each_x(|x| conv_rows(isa, c1, x0p, geom, store, x));
                let store = Store::Volume {
                    out: sump,
                    addend: Some(if b == 0 { x0p } else { sump }),
                    relu: b == last,
                };
                self.each_x(|x| conv_rows(isa, c2, tp, geom, store, x));
            }
            let store = Store::Classes {
                labels: Ptr(labels.as_mut_ptr()),
                logits: logits.map(|l| Ptr(l.as_mut_ptr())),
            };
            self.each_x(|x| conv_rows(isa, &self.classes, sump, geom, store, x));
        }
        Ok(())
    }

    /// Runs `f` for every x row on the rayon pool.
    fn each_x(&self, f: impl Fn(usize) + Sync + Send) {
        (0..self.dims[1]).into_par_iter().for_each(f);
    }

    /// conv0 + ReLU for one x row, into `out` (channel-last, geometry `geom`).
    ///
    /// # Safety
    /// `input` has this plan's dims (its margins cover the taps); `out` points at a buffer of geometry
    /// `geom`; `x < nx`, and no other thread writes row `x`.
    unsafe fn conv0_rows(&self, isa: Isa, input: &Volume, out: Ptr<f32>, geom: &Geom, x: usize) {
        // SAFETY: `isa` came from CPU detection, so the CPU runs the code this dispatches to; the
        // caller's contract carries over.
        unsafe {
            match isa.kind() {
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx512 | IsaKind::Avx2 => avx2_conv0(self, input, out, geom, x),
                _ => conv0_generic::<Portable>(self, input, out, geom, x),
            }
        }
    }
}

/// One Winograd convolution for one x row.
///
/// # Safety
/// `input` and the store's buffers have geometry `geom` (this plan's dims); `x < nx`, and no other
/// thread writes row `x`.
unsafe fn conv_rows(isa: Isa, conv: &WConv, input: Ptr<f32>, geom: &Geom, store: Store, x: usize) {
    let job = Job {
        conv,
        input: input.0,
        geom,
        store,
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
unsafe fn avx2_conv0(plan: &Plan, input: &Volume, out: Ptr<f32>, geom: &Geom, x: usize) {
    // SAFETY: this function enables the features `Avx2` is written for (an AVX-512 token implies
    // them, see `Isa::available`); the caller's contract carries over.
    unsafe { conv0_generic::<crate::native::simd::Avx2>(plan, input, out, geom, x) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2_rows<const OV: usize, const NT: usize>(job: &Job, x: usize) {
    // SAFETY: as for `avx2_conv0`.
    unsafe { job.rows::<crate::native::simd::Avx2, OV, NT>(x) }
}

/// conv0 + ReLU: eight y voxels at a time, each an 8-channel accumulator, 27 broadcast taps.
#[inline(always)]
unsafe fn conv0_generic<S: Simd>(
    plan: &Plan,
    input: &Volume,
    out: Ptr<f32>,
    geom: &Geom,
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
            for y0 in (0..ny).step_by(8) {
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
}

/// Tiles of one row for dilation `d`: blocks of `4d` outputs, `d` interleaved tiles each.
fn tiles(ny: usize, d: usize) -> usize {
    ny.div_ceil(OUTS * d) * d
}

/// First output of tile `i`.
fn tile_y0(i: usize, d: usize) -> usize {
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
        // SAFETY: every load is at an interior voxel's (z, x) row shifted by at most `d <= PAD` rows and
        // planes, and at a y in `[y0 - d, y0 + 4d]` with `y0 < 4d * ceil(ny / 4d)`, i.e. within
        // `[-PAD, ny + 5d - 2] ⊂ [-PAD, ny + TAIL)`: inside the margins. `u` and `m` are indexed below
        // `9 * NT * 48` and `6 * NT * OV * 8`, within their lengths (`NT <= MAX_TILES`, `OV <= 3`).
        // Stores go to `y < ny` of row `x` only (`store`).
        unsafe {
            let w0 = self.conv.w.as_ptr();
            for z in 0..nz {
                let src = self.input.add(self.geom.at(z, x, 0));
                for g in (0..nt).step_by(NT) {
                    let cnt = (nt - g).min(NT);
                    // Tiles past `cnt` keep the last group's (finite) transforms; their sums are dropped.
                    for (tap, &off) in offs.iter().enumerate() {
                        for t in 0..cnt {
                            let y0 = tile_y0(g + t, d) as isize;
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
                        let y0 = tile_y0(g + t, d);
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
        // of this geometry, and `(x * ny + y) * nz + z` (+ `c * n`) indexes inside the label (logit)
        // buffers `Plan::run` checked.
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
                Store::Classes { labels, logits } => {
                    let [nz, nx, ny] = self.geom.dims;
                    let mut vals = [0.0f32; 3 * LANES];
                    for (o, vo) in v.iter().enumerate() {
                        S::store(vals.as_mut_ptr().add(o * LANES), *vo);
                    }
                    let classes = &vals[..crate::grid::NUM_CLASSES];
                    // Strictly greater: the first maximum wins, as ONNX ArgMax does.
                    let mut best = 0;
                    for (c, &l) in classes.iter().enumerate().skip(1) {
                        if l > classes[best] {
                            best = c;
                        }
                    }
                    let at = (x * ny + y) * nz + z;
                    *labels.0.add(at) = best as u8;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::head::tests::{check, conv3d_ref, weights};
    use crate::native::head::HeadAlgo;

    /// One Winograd convolution (no epilogue) on a dense `[8][Z][X][Y]` input, every x row.
    fn conv_dense(
        isa: Isa,
        cw: &ConvWeights,
        d: usize,
        dims: [usize; 3],
        input: &[f32],
    ) -> Vec<f32> {
        let [nz, nx, ny] = dims;
        let n = nz * nx * ny;
        let conv = WConv::new(cw, d, PLANES).unwrap();
        let mut inp = ClVolume::zeros(dims);
        let g = inp.geom;
        for c in 0..PLANES {
            for z in 0..nz {
                for x in 0..nx {
                    for y in 0..ny {
                        inp.data[g.at(z, x, y) + c] = input[c * n + (z * nx + x) * ny + y];
                    }
                }
            }
        }
        let mut out = ClVolume::zeros(dims);
        let store = Store::Volume {
            out: Ptr(out.data.as_mut_ptr()),
            addend: None,
            relu: false,
        };
        for x in 0..nx {
            // SAFETY: both volumes have geometry `g`; one thread.
            unsafe { conv_rows(isa, &conv, Ptr(inp.data.as_mut_ptr()), &g, store, x) };
        }
        let mut dense = vec![0.0; PLANES * n];
        for c in 0..PLANES {
            for z in 0..nz {
                for x in 0..nx {
                    for y in 0..ny {
                        dense[c * n + (z * nx + x) * ny + y] = out.data[g.at(z, x, y) + c];
                    }
                }
            }
        }
        // The margins must still be zero: later convolutions read them as padding.
        let interior: f64 = dense.iter().map(|v| v.abs() as f64).sum();
        let all: f64 = out.data.iter().map(|v| v.abs() as f64).sum();
        assert!(
            (all - interior).abs() <= 1e-6 * all.max(1.0),
            "a margin was written"
        );
        dense
    }

    /// Every dilation, on rows shorter than one tile, not a multiple of `4d`, and long; every ISA.
    /// F(4,3)'s transforms scale inputs by up to 5 and sums by up to 8, so its rounding is ~10x the
    /// direct kernel's: the bound here is 1e-5 relative to the output scale, against ~1e-6 for direct.
    #[test]
    fn each_dilation_matches_the_reference_convolution() {
        eprintln!("{}", crate::native::simd::coverage_line());
        let mut seed = 11u64;
        let mut worst_all = 0.0f32;
        for dims in [
            [1, 1, 1],
            [2, 3, 2],
            [3, 4, 7],
            [4, 5, 13],
            [3, 3, 37],
            [2, 2, 64],
        ] {
            let [nz, nx, ny] = dims;
            let n = nz * nx * ny;
            let input: Vec<f32> = (0..PLANES * n)
                .map(|i| ((i * 7919 % 29) as f32 - 14.0) / 7.0)
                .collect();
            for d in 1..=3 {
                let cw = weights(PLANES, PLANES, &mut seed);
                let want = conv3d_ref(&input, PLANES, dims, &cw, d);
                let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                for isa in Isa::available() {
                    let got = conv_dense(isa, &cw, d, dims, &input);
                    let worst = want
                        .iter()
                        .zip(&got)
                        .map(|(a, b)| (a - b).abs() / scale)
                        .fold(0.0f32, f32::max);
                    worst_all = worst_all.max(worst);
                    assert!(worst < 1e-5, "{isa:?} d={d} {dims:?}: differs by {worst}");
                }
            }
        }
        eprintln!(
            "Winograd convolution vs f64 reference: worst {worst_all:.2e} of the output scale"
        );
    }

    /// The whole head against the closed-form reference and against the direct kernels: logits within
    /// 2e-4 (`|a - b| / (1 + |a|)`, the direct path's test allows 1e-4; three chained F(4,3)
    /// convolutions add up their rounding), labels equal to the direct head's except where the direct
    /// head's two best classes are within that tolerance (a near-tie either may break).
    #[test]
    fn winograd_head_matches_reference_and_direct_head() {
        eprintln!("{}", crate::native::simd::coverage_line());
        let mut worst_all = 0.0f32;
        for dims in [[4, 5, 3], [8, 6, 37], [5, 3, 64], [3, 2, 25]] {
            for isa in Isa::available() {
                let (worst, labels, _) = check(dims, isa, HeadAlgo::Winograd, 2e-4);
                worst_all = worst_all.max(worst);
                let (_, dlabels, dlogits) = check(dims, isa, HeadAlgo::Direct, 1e-4);
                let n = labels.len();
                for v in 0..n {
                    if labels[v] != dlabels[v] {
                        let a = dlogits[labels[v] as usize * n + v];
                        let b = dlogits[dlabels[v] as usize * n + v];
                        assert!(
                            (a - b).abs() <= 4e-4 * (1.0 + b.abs()),
                            "{isa:?} {dims:?}: labels differ at {v} by more than a near-tie"
                        );
                    }
                }
            }
        }
        eprintln!("Winograd head vs f64 reference: worst logit difference {worst_all:.2e}");
    }

    #[test]
    fn tiles_cover_every_output_once() {
        for d in 1..=3 {
            for ny in 1..40 {
                let mut seen = vec![0; ny + 5 * d];
                for i in 0..tiles(ny, d) {
                    for k in 0..OUTS {
                        seen[tile_y0(i, d) + k * d] += 1;
                    }
                }
                assert!(seen[..ny].iter().all(|&c| c == 1), "d={d} ny={ny}");
            }
        }
    }
}
