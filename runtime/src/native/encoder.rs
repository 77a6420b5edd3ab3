//! The second convolution of `Encoder_block1` (3x3, ReLU), only where its input varies, with the 2x2
//! max-pool that opens `Encoder_block2` fused into the store.
//!
//! The stem's output equals `relu(bias)` wherever no voxel lies within one pixel, so this convolution's
//! output is one constant vector wherever no voxel lies within two (away from the border, where the
//! zero padding enters). On a single scan that leaves ~30-40% of the plane to compute: this layer is
//! 0.6 GMAC dense at 256x256, the largest 2D convolution of the network.

use super::alloc;
use super::plane::Plane;
use super::simd::{Isa, IsaKind, Portable, Simd};
use super::ConvWeights;
use crate::error::{ensure, rejected, Result};
use crate::native::par::*;

/// Output channels per weight chunk: two vectors of the widest ISA.
const CHUNK: usize = 32;

pub struct Conv3x3 {
    cin: usize,
    cout: usize,
    /// `cout` rounded up to [`CHUNK`].
    coutp: usize,
    /// `[chunk][tap][cin][CHUNK]`, zero past `cout`.
    packed: Vec<f32>,
    bias: Vec<f32>,
    /// The output where every tap reads `input_constant` (padded to `coutp`).
    constant: Vec<f32>,
    isa: Isa,
}

/// Where [`Conv3x3::run`] writes; each is channel-major `[C][X][Y]` (pooled: `[C][X/2][Y/2]`).
pub struct Outputs<'a> {
    pub full: Option<&'a mut [f32]>,
    pub pooled: Option<&'a mut [f32]>,
}

impl Conv3x3 {
    /// `w` is `[cout, cin, 3, 3]`; `input_constant` is the input's value at pixels whose 3x3
    /// neighbourhood holds no occupied column.
    pub fn new(w: &ConvWeights, input_constant: &[f32], isa: Isa) -> Result<Conv3x3> {
        let (cout, cin) = (w.shape.first().copied().unwrap_or(0), input_constant.len());
        ensure!(
            w.shape == [cout, cin, 3, 3]
                && w.bias.len() == cout
                && cout > 0
                && Some(w.weight.len()) == cout.checked_mul(cin).and_then(|n| n.checked_mul(9)),
            rejected!(
                "encoder convolution has weight shape {:?}, expected [C, {cin}, 3, 3]",
                w.shape
            )
        );
        let coutp = cout.div_ceil(CHUNK) * CHUNK;
        let mut packed = vec![0.0; coutp * 9 * cin];
        for o in 0..cout {
            let (chunk, lane) = (o / CHUNK, o % CHUNK);
            for i in 0..cin {
                for t in 0..9 {
                    packed[((chunk * 9 + t) * cin + i) * CHUNK + lane] =
                        w.weight[(o * cin + i) * 9 + t];
                }
            }
        }
        let mut bias = w.bias.clone();
        bias.resize(coutp, 0.0);
        // Summed in the kernel's order (tap, then input channel), so a computed constant pixel and
        // this value agree to the last bit.
        let constant = (0..coutp)
            .map(|o| {
                let (chunk, lane) = (o / CHUNK, o % CHUNK);
                let mut s = bias[o];
                for t in 0..9 {
                    for (i, &v) in input_constant.iter().enumerate() {
                        s = v.mul_add(packed[((chunk * 9 + t) * cin + i) * CHUNK + lane], s);
                    }
                }
                s.max(0.0)
            })
            .collect();
        Ok(Conv3x3 {
            cin,
            cout,
            coutp,
            packed,
            bias,
            constant,
            isa,
        })
    }

    pub fn channels(&self) -> usize {
        self.cout
    }

    /// `relu(conv(input))` for the pixels within two of an `occupied` column (`[X * Y]` flags) or on
    /// the border, the constant elsewhere; written to the requested [`Outputs`]. Pairs of rows run in
    /// parallel on the current rayon pool.
    pub fn run(&self, input: &Plane, occupied: &[u8], out: Outputs<'_>) -> Result<()> {
        let [c, nx, ny] = input.dims();
        let (px, py) = (nx / 2, ny / 2);
        // `nx * ny` fits (a plane's dims do); the products with the channel count are checked.
        let (full_len, pooled_len) = (
            self.cout.checked_mul(nx * ny),
            self.cout.checked_mul(px * py),
        );
        let row_len = alloc::product("encoder convolution rows", &[3, ny, self.coutp])?;
        ensure!(
            nx > 0 && ny > 0 && c == self.cin
                && occupied.len() == nx * ny
                && out.full.as_ref().is_none_or(|f| Some(f.len()) == full_len)
                && out.pooled.as_ref().is_none_or(|p| Some(p.len()) == pooled_len),
            rejected!("encoder convolution: input {:?} with {} column flags does not match {} input channels \
             and the output buffers",
            input.dims(),
            occupied.len(),
            self.cin));
        let active = active_pixels(occupied, nx, ny);
        let job = PairJob {
            conv: self,
            input,
            active: &active,
            full: out.full.map(|f| SendPtr(f.as_mut_ptr())),
            pooled: out.pooled.map(|p| SendPtr(p.as_mut_ptr())),
        };
        (0..nx.div_ceil(2)).into_par_iter().for_each_init(
            || vec![0.0f32; row_len],
            // SAFETY: reads within `input` (checked above); pair i owns rows 2i, 2i+1 of `full` and
            // row i of `pooled`.
            |rows, pair| unsafe { job.pair(pair, rows) },
        );
        Ok(())
    }
}

struct PairJob<'a> {
    conv: &'a Conv3x3,
    input: &'a Plane,
    active: &'a [u8],
    full: Option<SendPtr>,
    pooled: Option<SendPtr>,
}

// SAFETY: workers share the job read-only except through `full` / `pooled`, where each pair writes
// its own rows.
unsafe impl Sync for PairJob<'_> {}

impl PairJob<'_> {
    /// Output rows `2 * pair` and `2 * pair + 1`, and their pooled row; `buf` holds three
    /// `[Y][coutp]` pixel-major rows.
    unsafe fn pair(&self, pair: usize, buf: &mut [f32]) {
        // SAFETY: `isa` was made by CPU detection (an `Isa` cannot be made otherwise), so the CPU runs the
        // kernel this dispatches to; the rest of the caller's contract carries over.
        unsafe {
            match self.conv.isa.kind() {
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx512 => self.pair_avx512(pair, buf),
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx2 => self.pair_avx2(pair, buf),
                _ => self.pair_generic::<Portable>(pair, buf),
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn pair_avx512(&self, pair: usize, buf: &mut [f32]) {
        // SAFETY: this function enables exactly the features `S` is written for; the caller's contract
        // carries over.
        unsafe { self.pair_generic::<super::simd::Avx512>(pair, buf) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn pair_avx2(&self, pair: usize, buf: &mut [f32]) {
        // SAFETY: this function enables exactly the features `S` is written for; the caller's contract
        // carries over.
        unsafe { self.pair_generic::<super::simd::Avx2>(pair, buf) }
    }

    #[inline(always)]
    unsafe fn pair_generic<S: Simd>(&self, pair: usize, buf: &mut [f32]) {
        // SAFETY: the caller gives `pair < ceil(nx / 2)` and `buf` of `3 * ny * coutp` floats (`run`
        // makes it so); `full` and `pooled` were checked in `run` to hold `cout * nx * ny` and
        // `cout * px * py` floats, and this pair alone writes rows `2 * pair`, `2 * pair + 1` of one and
        // row `pair` of the other; the pooled reads stay within the two `ny * coutp` rows of `buf`.
        unsafe {
            let [_, nx, ny] = self.input.dims();
            let conv = self.conv;
            let cp = conv.coutp;
            let x0 = 2 * pair;
            let n = (nx - x0).min(2);
            let (rows, pooled_row) = buf.split_at_mut(2 * ny * cp);
            for r in 0..n {
                let row = &mut rows[r * ny * cp..][..ny * cp];
                let active = &self.active[(x0 + r) * ny..][..ny];
                // 16 accumulators (+ 2 weights) fit 32 zmm registers; 8-lane ISAs have 16 registers.
                if S::LANES >= 16 {
                    conv.row_tiles::<S, 8, 4>(self.input, active, x0 + r, row)
                } else {
                    conv.row_tiles::<S, 4, 2>(self.input, active, x0 + r, row)
                }
            }
            if let Some(f) = self.full {
                for r in 0..n {
                    let plane = f.0.add((x0 + r) * ny);
                    transpose_out(
                        &rows[r * ny * cp..][..ny * cp],
                        cp,
                        conv.cout,
                        plane,
                        nx * ny,
                    );
                }
            }
            let (px, py) = (nx / 2, ny / 2);
            if let (Some(p), true) = (self.pooled, n == 2 && pair < px) {
                let (r0, r1) = rows.split_at(ny * cp);
                for j in 0..py {
                    let (a, b) = (r0.as_ptr().add(2 * j * cp), r1.as_ptr().add(2 * j * cp));
                    let dst = pooled_row.as_mut_ptr().add(j * cp);
                    for o in (0..cp).step_by(S::LANES) {
                        let top = S::max(S::load(a.add(o)), S::load(a.add(cp + o)));
                        let bottom = S::max(S::load(b.add(o)), S::load(b.add(cp + o)));
                        S::store(dst.add(o), S::max(top, bottom));
                    }
                }
                let plane = p.0.add(pair * py);
                transpose_out(&pooled_row[..py * cp], cp, conv.cout, plane, px * py);
            }
        }
    }
}

/// Pixel-major `[n][cp]` to `cout` channel rows of `n`, `stride` apart from `dst`.
#[inline(always)]
unsafe fn transpose_out(src: &[f32], cp: usize, cout: usize, dst: *mut f32, stride: usize) {
    // SAFETY: the caller gives a `dst` valid for `cout` rows of `src.len() / cp` floats, `stride`
    // apart; `(y0 + k) * cp + o < src.len()` because `o < cout <= cp`.
    unsafe {
        let n = src.len() / cp;
        const B: usize = 16;
        let mut y0 = 0;
        while y0 < n {
            let m = (n - y0).min(B);
            for o in 0..cout {
                let d = dst.add(o * stride + y0);
                for k in 0..m {
                    *d.add(k) = *src.get_unchecked((y0 + k) * cp + o);
                }
            }
            y0 += m;
        }
    }
}

impl Conv3x3 {
    #[inline(always)]
    unsafe fn row_tiles<S: Simd, const P: usize, const H: usize>(
        &self,
        input: &Plane,
        active: &[u8],
        x: usize,
        row: &mut [f32],
    ) {
        // SAFETY: `x < nx` and `row` holds `ny * coutp` floats (caller); every tile starts at
        // `y0 <= ny - P` (or is one pixel when `ny < P`), so it writes inside `row`.
        unsafe {
            let ny = input.dims()[2];
            let cp = self.coutp;
            let fill = |row: &mut [f32], from: usize, to: usize| {
                for p in row[from * cp..to * cp].chunks_exact_mut(cp) {
                    p.copy_from_slice(&self.constant);
                }
            };
            // Tiles start at the next active pixel; one that would run past the row end is moved back
            // over pixels already done (recomputing them gives the same values). A run of active pixels
            // that ends within half a tile takes a half tile.
            let (mut y, mut done) = (0, 0);
            while y < ny {
                if active[y] == 0 {
                    y += 1;
                    continue;
                }
                fill(row, done, y);
                if ny >= P
                    && active[(y + H).min(ny)..(y + P).min(ny)]
                        .iter()
                        .all(|&a| a == 0)
                {
                    let y0 = y.min(ny - H);
                    self.tile::<S, H>(input, x, y0, row.as_mut_ptr().add(y0 * cp));
                    y = y0 + H;
                } else if ny >= P {
                    let y0 = y.min(ny - P);
                    self.tile::<S, P>(input, x, y0, row.as_mut_ptr().add(y0 * cp));
                    y = y0 + P;
                } else {
                    self.tile::<S, 1>(input, x, y, row.as_mut_ptr().add(y * cp));
                    y += 1;
                }
                done = done.max(y);
            }
            fill(row, done, ny);
        }
    }

    /// `P` output pixels from `(x, y0)` on, all channels, into `out` (`[P][coutp]`).
    #[inline(always)]
    unsafe fn tile<S: Simd, const P: usize>(
        &self,
        input: &Plane,
        x: usize,
        y0: usize,
        out: *mut f32,
    ) {
        // SAFETY: `(x, y0..y0 + P)` are interior pixels (caller), so the window from `(x - 1, y0 - 1)` to
        // `(x + 1, y0 + P)` lies within `input`'s one-pixel margin; `out` holds `P * coutp` floats.
        unsafe {
            let nv = CHUNK / S::LANES;
            let cin = self.cin;
            let rs = input.row_stride();
            // The window's top-left, pixel (x - 1, y0 - 1), in the padded layout.
            let base = input.data().as_ptr().add(input.at(x, y0) - rs - cin);
            for chunk in 0..self.coutp / CHUNK {
                // Two passes of CHUNK/2 channels on 8-lane ISAs keep the accumulators in registers.
                let halves = if nv > 2 { 2 } else { 1 };
                let per = nv / halves;
                for h in 0..halves {
                    let lane0 = h * per * S::LANES;
                    self.tile_vectors::<S, P>(
                        base,
                        rs,
                        chunk,
                        lane0,
                        per,
                        out.add(chunk * CHUNK + lane0),
                    );
                }
            }
        }
    }

    #[inline(always)]
    unsafe fn tile_vectors<S: Simd, const P: usize>(
        &self,
        base: *const f32,
        rs: usize,
        chunk: usize,
        lane0: usize,
        nv: usize,
        out: *mut f32,
    ) {
        // SAFETY: `base` starts a 3 x (P + 2) pixel window inside `input` (caller: `tile`); `bias` and
        // `packed` hold `coutp` and `9 * cin * coutp` floats and `chunk * CHUNK + lane0 + nv * LANES <=
        // coutp`; `out` holds `P * coutp` floats.
        unsafe {
            debug_assert!(nv <= 2);
            let cin = self.cin;
            let cp = self.coutp;
            let b0 = S::load(self.bias.as_ptr().add(chunk * CHUNK + lane0));
            let b1 = if nv > 1 {
                S::load(self.bias.as_ptr().add(chunk * CHUNK + lane0 + S::LANES))
            } else {
                S::zero()
            };
            let mut a0 = [b0; P];
            let mut a1 = [b1; P];
            let w0 = self.packed.as_ptr().add(chunk * 9 * cin * CHUNK + lane0);
            for kx in 0..3 {
                for ky in 0..3 {
                    let q = base.add(kx * rs + ky * cin);
                    let w = w0.add((kx * 3 + ky) * cin * CHUNK);
                    for i in 0..cin {
                        let wa = S::load(w.add(i * CHUNK));
                        if nv > 1 {
                            let wb = S::load(w.add(i * CHUNK + S::LANES));
                            for p in 0..P {
                                let v = S::splat(*q.add(p * cin + i));
                                a0[p] = S::fma(v, wa, a0[p]);
                                a1[p] = S::fma(v, wb, a1[p]);
                            }
                        } else {
                            for (p, a) in a0.iter_mut().enumerate() {
                                *a = S::fma(S::splat(*q.add(p * cin + i)), wa, *a);
                            }
                        }
                    }
                }
            }
            for p in 0..P {
                S::store(out.add(p * cp), S::relu(a0[p]));
                if nv > 1 {
                    S::store(out.add(p * cp + S::LANES), S::relu(a1[p]));
                }
            }
        }
    }
}

/// Pixels within Chebyshev distance 2 of an occupied column, or on the border: `[X * Y]` flags.
pub(super) fn active_pixels(occupied: &[u8], nx: usize, ny: usize) -> Vec<u8> {
    let mut rows = vec![0u8; nx * ny];
    for x in 0..nx {
        let src = &occupied[x * ny..][..ny];
        let dst = &mut rows[x * ny..][..ny];
        for (y, &v) in src.iter().enumerate() {
            if v != 0 {
                dst[y.saturating_sub(2)..(y + 3).min(ny)].fill(1);
            }
        }
    }
    let mut active = vec![0u8; nx * ny];
    for x in 0..nx {
        let dst = &mut active[x * ny..][..ny];
        for sx in x.saturating_sub(2)..(x + 3).min(nx) {
            for (d, &s) in dst.iter_mut().zip(&rows[sx * ny..][..ny]) {
                *d |= s;
            }
        }
        if x == 0 || x + 1 == nx {
            dst.fill(1);
        }
        dst[0] = 1;
        dst[ny - 1] = 1;
    }
    active
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: a write-only output pointer; `PairJob` gives each worker disjoint rows of it.
unsafe impl Send for SendPtr {}
// SAFETY: as for `Send`.
unsafe impl Sync for SendPtr {}

#[cfg(test)]
mod tests {
    use super::super::reference::conv2d_relu;
    use super::super::stem::Stem;
    use super::*;
    use ndarray::Array3;

    fn rnd(seed: &mut u32) -> f32 {
        *seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
        (*seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
    }

    fn weights(shape: [usize; 4], seed: &mut u32) -> ConvWeights {
        ConvWeights {
            shape: shape.to_vec(),
            weight: (0..shape.iter().product()).map(|_| rnd(seed)).collect(),
            bias: (0..shape[0]).map(|_| rnd(seed) * 0.3).collect(),
        }
    }

    fn isas() -> Vec<Isa> {
        eprintln!("{}", crate::native::simd::coverage_line());
        Isa::available()
    }

    /// Stem then this convolution on a sparse grid equals dense convolutions, on every ISA, for
    /// channel counts that do and do not fill a chunk, rows shorter and longer than a tile, odd sizes.
    ///
    /// Under Miri (interpreted) smaller grids with the same cases: an odd row count, a row of 18 (a
    /// tile moved back at its end; two transpose blocks), 33 channels (a second, one-channel chunk)
    /// and an empty grid (constant pixels inside the border); one run each, not two.
    #[test]
    fn sparse_equals_dense() {
        let cases: &[(usize, usize, usize, usize, u32)] = if cfg!(miri) {
            &[
                (9, 5, 4, 3, 40),
                (3, 18, 2, 8, 40),
                (2, 4, 2, 33, 50),
                (6, 6, 2, 8, 0),
            ]
        } else {
            &[
                (9, 5, 4, 3, 40),
                (14, 21, 8, 8, 25),
                (20, 37, 8, 40, 6),
                (16, 16, 6, 32, 0),
                (3, 18, 2, 8, 40),
                (2, 4, 2, 33, 50),
                (6, 6, 2, 8, 0),
            ]
        };
        for &(nx, ny, nz, c1, density) in cases {
            let mut seed = (nx * 31 + ny) as u32;
            let stem_w = weights([c1, nz, 3, 3], &mut seed);
            let conv_w = weights([c1, c1, 3, 3], &mut seed);
            // Occupied voxels in a few clustered columns, so active and constant pixels both occur.
            let occ = Array3::from_shape_fn((nx, ny, nz), |(x, y, z)| {
                let h = (x * 73856093) ^ (y * 19349663) ^ (z * 83492791);
                u8::from(x % 7 < 2 && y % 9 < 3 && (h % 100) < density as usize)
            });
            let stem = Stem::new(&stem_w, nz, Isa::detect()).unwrap();
            let mut plane = Plane::zeros(c1, nx, ny).unwrap();
            let mut occupied = vec![0; nx * ny];
            stem.run(occ.view(), &mut plane, &mut occupied).unwrap();
            let mut stem_out = vec![0.0; c1 * nx * ny];
            plane.to_channel_major(&mut stem_out).unwrap();
            let want = conv2d_relu(&stem_out, &conv_w, [c1, nx, ny]);
            let (px, py) = (nx / 2, ny / 2);
            let want_pooled: Vec<f32> = (0..c1 * px * py)
                .map(|k| {
                    let (o, i, j) = (k / (px * py), k / py % px, k % py);
                    let at = |x: usize, y: usize| want[(o * nx + x) * ny + y];
                    at(2 * i, 2 * j)
                        .max(at(2 * i, 2 * j + 1))
                        .max(at(2 * i + 1, 2 * j))
                        .max(at(2 * i + 1, 2 * j + 1))
                })
                .collect();
            for isa in isas() {
                let conv = Conv3x3::new(&conv_w, &stem.constant(), isa).unwrap();
                let mut full = vec![f32::NAN; c1 * nx * ny];
                let mut pooled = vec![f32::NAN; c1 * px * py];
                for _ in 0..if cfg!(miri) { 1 } else { 2 } {
                    conv.run(
                        &plane,
                        &occupied,
                        Outputs {
                            full: Some(&mut full),
                            pooled: Some(&mut pooled),
                        },
                    )
                    .unwrap();
                }
                for (what, got, want) in [("full", &full, &want), ("pooled", &pooled, &want_pooled)]
                {
                    for (k, (g, w)) in got.iter().zip(want.iter()).enumerate() {
                        assert!(
                            (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                            "{isa:?} {nx}x{ny}x{nz} c{c1} {what}[{k}]: {g} vs {w}"
                        );
                    }
                }
                let mut only_pooled = vec![f32::NAN; c1 * px * py];
                conv.run(
                    &plane,
                    &occupied,
                    Outputs {
                        full: None,
                        pooled: Some(&mut only_pooled),
                    },
                )
                .unwrap();
                assert_eq!(only_pooled, pooled, "{isa:?}: pooled alone differs");
            }
        }
    }

    #[test]
    fn mismatched_buffers_are_an_error() {
        let mut seed = 1;
        let conv =
            Conv3x3::new(&weights([4, 3, 3, 3], &mut seed), &[0.0; 3], Isa::PORTABLE).unwrap();
        let plane = Plane::zeros(3, 4, 4).unwrap();
        let mut small = vec![0.0; 5];
        let err = conv
            .run(
                &plane,
                &[0; 16],
                Outputs {
                    full: Some(&mut small),
                    pooled: None,
                },
            )
            .unwrap_err();
        assert!(err.to_string().contains("does not match"), "{err}");
        assert!(Conv3x3::new(&weights([4, 2, 3, 3], &mut seed), &[0.0; 3], Isa::PORTABLE).is_err());
    }
}
