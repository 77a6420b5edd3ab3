//! The head's 3x3x3 convolutions with a third of the multiplies: Winograd F(4,3) along y times F(2,3)
//! along x, direct along z.
//!
//! Why: direct convolution cannot bring the 1:1 head under the FMA bound (~62 GFLOP); the same
//! outputs, exactly in real arithmetic, cost 9 instead of 27 multiplies per input-output channel pair
//! this way (F(4,3) along y alone: 13.5). For dilation `d` the taps `y - d, y, y + d` only ever meet
//! voxels of one residue of `y` mod `d`, and likewise along x, so a tile is four outputs `y0 + k d`
//! times two rows `x0, x0 + d`, read from 6 x 4 inputs `d` apart: dilation costs nothing extra. For
//! each z tap a tile's inputs become 24 Winograd points (`B_y^T d B_x`); every point is then an
//! independent 3-tap (z) convolution with the y and x kernels folded in (`W_pq = G_y g G_x^T`), and
//! `A^T` turns the 24 sums back into eight outputs, fused with bias, residual, ReLU or arg-max. An x
//! tile's two rows belong to one job, so rows are still written by one thread each. A row stores a
//! y tile only when its own set holds it; F(2,3)'s first output never reads the fourth input row and
//! its second never the first, so a row's stored values read only its own `x +- d` neighbours, as
//! the direct convolution's do, and the gate's sets ([`super::gate`]) need no reach along x.
//!
//! The activations are channel-last (`[Z][X][Y][8]`, one 8-lane vector per voxel), so the transforms
//! are plain vector adds over 8 channels and the multiplies broadcast one transformed input against the
//! 8 (or 24) output channels of one weight: no transposes anywhere. The input transform is redone for
//! each of the 3 z taps that read a tile instead of stored: it runs on the adder pipes beside the
//! FMAs and keeps the working set near L1. Against F(4,3) along y alone (the 9 (z, x) taps each
//! transforming 6 inputs) the 1:1 head took 0.84x the time (`runtime/benches/kernels.rs`, 2026-12-25).
//! conv0 (one input channel) stays direct. Only 8-lane code exists: on AVX-512 CPUs it runs as
//! AVX2 (an AVX-512 `Isa` implies AVX2+FMA), which is why the default there stays direct.

mod kernel;

use super::gate::Sets;
use super::volume::{advise_huge_pages, Volume};
use super::{PriorPtr, Ptr, Store, PLANES};
use crate::error::{ensure, invalid, rejected, Result};
use crate::native::alloc;
use crate::native::par::*;
use crate::native::simd::{Isa, IsaKind, Portable};
use crate::native::ConvWeights;
use kernel::{avx2_conv0, conv0_generic, conv_tile, tile_rows, x_tiles};

/// Zero margin before z, x and y: the largest dilation.
const PAD: usize = 3;
/// Zero margin after each y row: the last tile of a row reads up to `5d - 2` voxels past it.
const TAIL: usize = 16;
/// Winograd points per tile and outputs per tile along y, F(4,3).
const POINTS: usize = 6;
const OUTS: usize = 4;
/// The same along x, F(2,3).
const POINTS_X: usize = 4;
const OUTS_X: usize = 2;
/// Tiles in flight per multiply loop: 8 (8-channel convolutions) or 4 (24-lane class convolution),
/// so accumulators stay within the 16 vector registers.
const MAX_TILES: usize = 8;
/// Lanes of one output-channel vector.
const LANES: usize = 8;
const U_LEN: usize = 3 * MAX_TILES * POINTS * POINTS_X * PLANES;
const M_LEN: usize = POINTS * POINTS_X * MAX_TILES * 3 * LANES;

/// `G`, F(4,3): the y kernel `g` becomes six points `G g`.
const G: [[f64; 3]; POINTS] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// `G`, F(2,3): the x kernel becomes four points.
const G_X: [[f64; 3]; POINTS_X] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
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
    /// The geometry of `dims`, every size checked: `len()` and every offset `at` computes fit in
    /// `usize`, and the whole volume within `isize::MAX` bytes.
    fn new(dims: [usize; 3]) -> Result<Geom> {
        let what = "Winograd head volume";
        let [z, x, y] = dims;
        let row = alloc::product(what, &[alloc::sum(what, y, PAD + TAIL)?, PLANES])?;
        let plane = alloc::product(what, &[row, alloc::sum(what, x, 2 * PAD)?])?;
        let len = alloc::product(what, &[plane, alloc::sum(what, z, 2 * PAD)?])?;
        ensure!(
            len <= isize::MAX as usize / std::mem::size_of::<f32>(),
            invalid!("{what}: {z}x{x}x{y} voxels exceed the largest possible allocation")
        );
        Ok(Geom { dims, row, plane })
    }

    /// Floats in the volume (fits: checked by [`Geom::new`]).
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
    fn zeros(geom: Geom) -> Result<ClVolume> {
        let data = alloc::zeroed(geom.len(), "Winograd head volume")?;
        advise_huge_pages(&data);
        Ok(ClVolume { geom, data })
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

/// One 8-input-channel convolution in Winograd form: `w[p][q][dz][ic][oc]` (y point, x point, z tap)
/// with `oc` padded to `ocp`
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
            rejected!("head convolution has weight shape {:?} and {} biases, expected [1..={ocp}, {PLANES}, 3, 3, 3]",
            cw.shape,
            cw.bias.len()));
        ensure!(
            (1..=PAD).contains(&dilation),
            rejected!("head dilation {dilation} outside 1..={PAD}")
        );
        let mut w = vec![0.0f32; POINTS * POINTS_X * 3 * PLANES * ocp];
        for (p, gy) in G.iter().enumerate() {
            for (q, gx) in G_X.iter().enumerate() {
                let pt = p * POINTS_X + q;
                for dz in 0..3 {
                    for ic in 0..PLANES {
                        for o in 0..oc {
                            // `G_y g G_x^T` for this point, the nine terms written out in one order
                            // (an iterator's `sum` is slow under Miri).
                            let mut v = 0.0f64;
                            for (kx, &cx) in gx.iter().enumerate() {
                                let k = ((o * PLANES + ic) * 9 + dz * 3 + kx) * 3;
                                let y = &cw.weight[k..k + 3];
                                let r =
                                    gy[0] * y[0] as f64 + gy[1] * y[1] as f64 + gy[2] * y[2] as f64;
                                v += cx * r;
                            }
                            w[((pt * 3 + dz) * PLANES + ic) * ocp + o] = v as f32;
                        }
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
    /// The volumes' geometry, checked once here.
    geom: Geom,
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
            rejected!(
                "head: {} conv1, {} conv2 and {} dilations; expected one of each per branch",
                conv1.len(),
                conv2.len(),
                dilations.len()
            )
        );
        let geom = Geom::new(dims)?;
        for c in std::iter::once(conv0)
            .chain(conv1)
            .chain(conv2)
            .chain([classes])
        {
            ensure!(
                Some(c.weight.len()) == c.shape.iter().try_fold(1usize, |p, &d| p.checked_mul(d)),
                rejected!(
                    "head convolution holds {} weights for shape {:?}",
                    c.weight.len(),
                    c.shape
                )
            );
        }
        ensure!(
            conv0.shape == [PLANES, 1, 3, 3, 3] && conv0.bias.len() == PLANES,
            rejected!(
                "head conv0 has weight shape {:?}, expected [{PLANES}, 1, 3, 3, 3]",
                conv0.shape
            )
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
        ensure!(
            !branches.is_empty(),
            rejected!("head without ASPP branches")
        );
        Ok(Plan {
            dims,
            geom,
            conv0: Conv0 {
                w,
                bias: conv0.bias.clone(),
            },
            branches,
            classes: WConv::new(classes, 1, 3 * LANES)?,
        })
    }

    pub fn buffers(&self) -> Result<Buffers> {
        Ok(Buffers {
            x0: ClVolume::zeros(self.geom)?,
            t: ClVolume::zeros(self.geom)?,
            sum: ClVolume::zeros(self.geom)?,
        })
    }

    /// The head on `input` (channel 0 holds the map; its geometry is the direct head's): labels
    /// `[X][Y][Z]`, and logits `[C][X][Y][Z]` for the first `C` classes when given.
    #[allow(clippy::too_many_arguments)]
    pub(in crate::native::head) fn run(
        &self,
        isa: Isa,
        input: &Volume,
        bufs: &mut Buffers,
        labels: &mut [u8],
        logits: Option<&mut [f32]>,
        hit: Option<&[u8]>,
        prior: Option<PriorPtr>,
        gate: Option<&Sets>,
    ) -> Result<()> {
        let n: usize = self.dims.iter().product();
        let classes = crate::grid::NUM_CLASSES;
        ensure!(
            input.dims() == self.dims
                && [&bufs.x0, &bufs.t, &bufs.sum]
                    .iter()
                    .all(|b| b.geom.dims == self.dims && b.data.len() == b.geom.len())
                && labels.len() == n
                && logits.as_ref().is_none_or(|l| l.len() == n * classes)
                && hit.is_none_or(|h| h.len() == n),
            rejected!(
                "Winograd head buffers do not match its {:?} grid",
                self.dims
            )
        );
        ensure!(
            self.classes.bias.len() >= classes,
            rejected!("Winograd head has fewer than {classes} classes")
        );
        let [nz, nx, _] = self.dims;
        ensure!(
            gate.is_none_or(|g| g.nz == nz
                && g.nx == nx
                && [&g.x0, &g.sum, &g.classes]
                    .into_iter()
                    .chain(&g.t)
                    .all(|s| s.len() == nz * nx)
                && g.t.len() == self.branches.len()
                && (g.x0_zero.is_empty() || g.x0_zero.len() == nz * nx)
                && (g.t_zero.is_empty()
                    || (g.t_zero.len() == self.branches.len()
                        && g.t_zero.iter().all(|s| s.len() == nz * nx)))),
            rejected!("the gate's sets were made for another head")
        );
        let Buffers { x0, t, sum } = bufs;
        let [x0p, tp, sump] = [x0, t, sum].map(|v| Ptr(v.data.as_mut_ptr()));
        let last = self.branches.len() - 1;
        // SAFETY (all calls below): the volumes and outputs have this plan's geometry (checked above);
        // each call reads one volume and writes another (or, for the residual sum, the voxel it read).
        unsafe {
            let geom = &self.geom;
            let x0_set = gate.map(|g| &g.x0[..]);
            // A lean gate's rings: read but not computed, so zeros (after the convolution, over
            // whatever its tiles wrote past their set).
            let x0_zero = gate.map(|g| &g.x0_zero[..]).filter(|z| !z.is_empty());
            self.each_x(|x| {
                self.conv0_rows(isa, input, x0p, geom, x0_set, x);
                if let Some(z) = x0_zero {
                    zero_blocks(x0p, geom, z, x);
                }
            });
            for (b, (c1, c2)) in self.branches.iter().enumerate() {
                let store = Store::Volume {
                    out: tp,
                    addend: None,
                    relu: true,
                };
                let set = gate.map(|g| &g.t[b][..]);
                let t_zero = gate.and_then(|g| g.t_zero.get(b)).map(|z| &z[..]);
                self.each_x_tile(c1.dilation, |i| {
                    conv_tile(isa, c1, x0p, geom, store, set, i);
                    if let Some(z) = t_zero {
                        for x in tile_rows(i, c1.dilation, self.dims[1]) {
                            zero_blocks(tp, geom, z, x);
                        }
                    }
                });
                let store = Store::Volume {
                    out: sump,
                    addend: Some(if b == 0 { x0p } else { sump }),
                    relu: b == last,
                };
                let set = gate.map(|g| &g.sum[..]);
                self.each_x_tile(c2.dilation, |i| conv_tile(isa, c2, tp, geom, store, set, i));
            }
            let store = Store::Classes {
                labels: Ptr(labels.as_mut_ptr()),
                logits: logits.map(|l| Ptr(l.as_mut_ptr())),
                // Only read (`Store::Classes`).
                hit: hit.map(|h| Ptr(h.as_ptr().cast_mut())),
                prior,
            };
            let set = gate.map(|g| &g.classes[..]);
            self.each_x_tile(self.classes.dilation, |i| {
                conv_tile(isa, &self.classes, sump, geom, store, set, i)
            });
        }
        Ok(())
    }

    /// Runs `f` for every x row on the rayon pool.
    fn each_x(&self, f: impl Fn(usize) + Sync + Send) {
        (0..self.dims[1]).into_par_iter().for_each(f);
    }

    /// Runs `f` for every x tile of dilation `d` on the rayon pool (the tiles partition the rows,
    /// so each job owns its rows: [`kernel::tile_rows`]).
    fn each_x_tile(&self, d: usize, f: impl Fn(usize) + Sync + Send) {
        (0..x_tiles(self.dims[1], d)).into_par_iter().for_each(f);
    }

    /// conv0 + ReLU for one x row, into `out` (channel-last, geometry `geom`).
    ///
    /// # Safety
    /// `input` has this plan's dims (its margins cover the taps); `out` points at a buffer of geometry
    /// `geom`; `x < nx`, and no other thread writes row `x`; `gate` holds `nz * nx` row masks.
    unsafe fn conv0_rows(
        &self,
        isa: Isa,
        input: &Volume,
        out: Ptr<f32>,
        geom: &Geom,
        gate: Option<&[u64]>,
        x: usize,
    ) {
        // SAFETY: `isa` came from CPU detection, so the CPU runs the code this dispatches to; the
        // caller's contract carries over.
        unsafe {
            match isa.kind() {
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx512 | IsaKind::Avx2 => avx2_conv0(self, input, out, geom, gate, x),
                _ => conv0_generic::<Portable>(self, input, out, geom, gate, x),
            }
        }
    }
}

/// Writes zeros over the blocks of row `x` that `mask` (`[X][Z]` bit rows, [`super::gate::BLOCK`]
/// voxels along y per bit) marks, every channel.
///
/// # Safety
/// `out` points at a buffer of geometry `geom`; `x < nx`; no other thread touches row `x`; `mask`
/// holds `nz * nx` rows.
unsafe fn zero_blocks(out: Ptr<f32>, geom: &Geom, mask: &[u64], x: usize) {
    let [nz, _, ny] = geom.dims;
    let block = super::gate::BLOCK;
    for z in 0..nz {
        let mut m = mask[x * nz + z];
        while m != 0 {
            let b = m.trailing_zeros() as usize;
            m &= m - 1;
            let (y0, y1) = (b * block, ((b + 1) * block).min(ny));
            if y0 < y1 {
                // SAFETY: (z, x, y0..y1) is interior, so its PLANES floats per voxel lie in the buffer.
                unsafe {
                    out.0
                        .add(geom.at(z, x, y0))
                        .write_bytes(0, (y1 - y0) * PLANES);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::kernel::{tile_y0, tiles};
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
        let mut inp = ClVolume::zeros(Geom::new(dims).unwrap()).unwrap();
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
        let mut out = ClVolume::zeros(Geom::new(dims).unwrap()).unwrap();
        let store = Store::Volume {
            out: Ptr(out.data.as_mut_ptr()),
            addend: None,
            relu: false,
        };
        for i in 0..x_tiles(nx, d) {
            // SAFETY: both volumes have geometry `g`; one thread.
            unsafe { conv_tile(isa, &conv, Ptr(inp.data.as_mut_ptr()), &g, store, None, i) };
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
        // Under Miri (interpreted) the first three only: for long rows one x row of 25 (several
        // tiles of every residue class at every dilation, full and ragged).
        let all: &[[usize; 3]] = &[
            [1, 1, 1],
            [2, 3, 2],
            [1, 1, 25],
            [3, 4, 7],
            [4, 5, 13],
            [3, 3, 37],
            [2, 2, 64],
        ];
        let dims = if cfg!(miri) { &all[..3] } else { all };
        for &dims in dims {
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
        // Under Miri, where a head call takes minutes, the direct head's Miri grid (a full and a
        // ragged tile at dilation 1, one ragged tile per residue class at 2 and 3), against the
        // reference only: `direct::tests` runs the direct head on it.
        let all: &[[usize; 3]] = &[[4, 5, 3], [8, 6, 37], [5, 3, 64], [3, 2, 25], [3, 1, 6]];
        let dims = if cfg!(miri) { &all[4..] } else { all };
        for &dims in dims {
            for isa in Isa::available() {
                let (worst, labels, _) = check(dims, isa, HeadAlgo::Winograd, 2e-4);
                worst_all = worst_all.max(worst);
                if cfg!(miri) {
                    continue;
                }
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
                let mut seen = vec![0; ny + 2 * d];
                for i in 0..x_tiles(ny, d) {
                    for x in tile_rows(i, d, ny) {
                        seen[x] += 1;
                    }
                }
                assert!(seen[..ny].iter().all(|&c| c == 1), "x: d={d} nx={ny}");
            }
        }
    }
}
