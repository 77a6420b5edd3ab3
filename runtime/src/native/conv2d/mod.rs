//! Dense 3x3 convolutions (padding 1, stride 1) + bias [+ ReLU] [+ the 2x2 max-pool after them] over
//! pixel-major [`Plane`]s, as Winograd F(2x2, 3x3): a 2x2 output tile costs 16 multiplies per
//! channel pair instead of 36. The encoder blocks after the first are such convolutions and sit at
//! ~86% of the FMA peak in ONNX Runtime, so only fewer multiplies make them faster.
//!
//! Per row of tiles: the input tiles are transformed (`B^T d B`, adds only), then the 16 transformed
//! positions are 16 small matrix products `[tiles x C_in] x [C_in x C_out]` with the transformed
//! weights (`G g G^T`, made once at load), then `A^T m A` (adds only) gives the 2x2 outputs, with bias,
//! ReLU and the max-pool in the same pass. F(2x2, 3x3)'s transforms hold only 0, +-1 and 1/2, so the
//! results differ from direct convolution by float rounding only.

mod kernel;

use super::alloc;
use super::plane::Plane;
use super::simd::{Isa, IsaKind, Portable};
use super::ConvWeights;
use crate::error::{ensure, rejected, Result};
use crate::native::par::*;
use kernel::{Row, Scratch};

/// Tiles per register block of the matrix products.
pub(super) const MR: usize = 6;
/// Vectors of output channels per register block: 6 x 2 accumulators + 2 weight vectors + 1
/// broadcast leave AVX2's 16 registers one spare (4 x 3 needs all 16, and the compiler spills).
pub(super) const NR: usize = 2;

/// One convolution's transformed weights, padded to the ISA's vector width on both channel axes.
pub struct Conv2d {
    cin: usize,
    cinp: usize,
    cout: usize,
    coutp: usize,
    relu: bool,
    /// `U[k][ci][co]`, `k = 4a + b` over the transformed 4x4 tile; zero in the padding.
    u: Vec<f32>,
    bias: Vec<f32>,
    /// The output (`coutp`) where every input in the 3x3 window equals the input constant
    /// ([`Conv2d::with_input_constant`]): what [`Conv2d::run_masked`] writes for inactive tiles.
    constant: Option<Vec<f32>>,
    /// `sum over the 9 taps of w[co][ci]`, `[C_out][C_in]`, for the constant.
    tap_sums: Vec<f64>,
    isa: Isa,
}

/// Where one convolution writes: the full-resolution map, its 2x2 max-pool, or both.
pub struct Outputs<'a> {
    pub full: Option<&'a mut Plane>,
    pub pooled: Option<&'a mut Plane>,
}

/// The vector width the kernels use on `isa`; planes passed between them pad channels to it.
pub fn lanes(isa: Isa) -> usize {
    match isa.kind() {
        IsaKind::Avx512 => 16,
        IsaKind::Avx2 | IsaKind::Portable => 8,
    }
}

/// The 2x2 output tiles (`[X/2][Y/2]`) of a convolution over the stem's output that are not all the
/// constant: those with a pixel within two of an `occupied` column (`[X][Y]` flags), or on the border
/// (where the zero padding enters).
pub fn active_tiles(occupied: &[u8], nx: usize, ny: usize) -> Vec<u8> {
    let pixels = super::encoder::active_pixels(occupied, nx, ny);
    let (tx, ty) = (nx / 2, ny / 2);
    let mut tiles = vec![0u8; tx * ty];
    for (i, row) in tiles.chunks_exact_mut(ty).enumerate() {
        for (j, t) in row.iter_mut().enumerate() {
            *t = (0..4).any(|k| pixels[(2 * i + k / 2) * ny + 2 * j + k % 2] != 0) as u8;
        }
    }
    tiles
}

/// `n` rounded up to a multiple of `l`.
pub fn padded(n: usize, l: usize) -> usize {
    n.div_ceil(l) * l
}

impl Conv2d {
    /// `w` is `[C_out, C_in, 3, 3]` as in ONNX (the first kernel axis runs along the plane's X).
    #[allow(clippy::needless_range_loop)] // the transform reads as its formula
    pub fn new(w: &ConvWeights, relu: bool, isa: Isa) -> Result<Conv2d> {
        ensure!(
            w.shape.len() == 4
                && w.shape[2] == 3
                && w.shape[3] == 3
                && w.bias.len() == w.shape[0]
                && Some(w.weight.len()) == w.shape[0].checked_mul(w.shape[1]).and_then(|n| n.checked_mul(9)),
            rejected!("2D convolution weights of shape {:?} are not [C_out, C_in, 3, 3] with C_out biases",
            w.shape));
        let (cout, cin) = (w.shape[0], w.shape[1]);
        let l = lanes(isa);
        let (cinp, coutp) = (padded(cin, l), padded(cout, l));
        // G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]], in f64 then rounded once.
        const G: [[f64; 3]; 4] = [
            [1.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, -0.5, 0.5],
            [0.0, 0.0, 1.0],
        ];
        let mut u = alloc::zeroed(
            alloc::product("2D convolution weights", &[16, cinp, coutp])?,
            "2D convolution weights",
        )?;
        for co in 0..cout {
            for ci in 0..cin {
                let g = |p: usize, q: usize| w.weight[((co * cin + ci) * 3 + p) * 3 + q] as f64;
                for a in 0..4 {
                    for b in 0..4 {
                        let mut s = 0.0;
                        for p in 0..3 {
                            for q in 0..3 {
                                s += G[a][p] * g(p, q) * G[b][q];
                            }
                        }
                        u[((a * 4 + b) * cinp + ci) * coutp + co] = s as f32;
                    }
                }
            }
        }
        let mut bias = vec![0.0f32; coutp];
        bias[..cout].copy_from_slice(&w.bias);
        Ok(Conv2d {
            cin,
            cinp,
            cout,
            coutp,
            relu,
            u,
            bias,
            constant: None,
            tap_sums: (0..cout * cin)
                .map(|k| w.weight[k * 9..][..9].iter().map(|&x| x as f64).sum())
                .collect(),
            isa,
        })
    }

    /// Records the output at pixels whose whole 3x3 input window holds `input` (per channel, the
    /// real ones): the stem's output is one vector away from occupied columns, so most of the
    /// first encoder convolution's tiles need no arithmetic.
    pub fn with_input_constant(mut self, input: &[f32]) -> Result<Conv2d> {
        ensure!(
            input.len() == self.cin,
            rejected!(
                "an input constant of {} channels for a convolution over {}",
                input.len(),
                self.cin
            )
        );
        let mut c = vec![0.0f32; self.coutp];
        for (co, out) in c.iter_mut().enumerate().take(self.cout) {
            let mut s = self.bias[co] as f64;
            for (ci, &v) in input.iter().enumerate() {
                s += self.tap_sums[co * self.cin + ci] * v as f64;
            }
            *out = if self.relu {
                s.max(0.0) as f32
            } else {
                s as f32
            };
        }
        self.constant = Some(c);
        Ok(self)
    }

    /// Output channels (unpadded).
    pub fn channels(&self) -> usize {
        self.cout
    }

    /// Output channels as the planes hold them.
    pub fn padded_channels(&self) -> usize {
        self.coutp
    }

    /// Input channels as the input plane must hold them.
    pub fn padded_inputs(&self) -> usize {
        self.cinp
    }

    /// Convolves `input` (`[C_in padded, X, Y]`, X and Y even) into the requested outputs; rows of
    /// tiles run in parallel on the current rayon pool.
    pub fn run(&self, input: &Plane, out: Outputs<'_>) -> Result<()> {
        self.run_inner(input, None, out)
    }

    /// As [`Conv2d::run`], computing only the 2x2 output tiles flagged in `active` (`[X/2][Y/2]`) and
    /// writing the constant ([`Conv2d::with_input_constant`]) to the others: the caller flags every
    /// tile whose inputs are not all the constant, borders included.
    pub fn run_masked(&self, input: &Plane, active: &[u8], out: Outputs<'_>) -> Result<()> {
        let [_, nx, ny] = input.dims();
        ensure!(
            self.constant.is_some(),
            rejected!("2D convolution: a masked run needs the input constant")
        );
        ensure!(
            active.len() == (nx / 2) * (ny / 2),
            rejected!(
                "2D convolution: {} tile flags for a {nx}x{ny} map",
                active.len()
            )
        );
        self.run_inner(input, Some(active), out)
    }

    fn run_inner(&self, input: &Plane, active: Option<&[u8]>, out: Outputs<'_>) -> Result<()> {
        let [c, nx, ny] = input.dims();
        ensure!(
            c == self.cinp && nx > 0 && ny > 0 && nx % 2 == 0 && ny % 2 == 0,
            rejected!("2D convolution: input plane {:?} does not hold {} channels over an even, non-empty map",
            input.dims(),
            self.cinp));
        let Outputs { full, pooled } = out;
        ensure!(
            full.is_some() || pooled.is_some(),
            rejected!("2D convolution: no output asked for")
        );
        if let Some(f) = &full {
            ensure!(
                f.dims() == [self.coutp, nx, ny],
                rejected!(
                    "2D convolution: output plane {:?}, expected {:?}",
                    f.dims(),
                    [self.coutp, nx, ny]
                )
            );
        }
        if let Some(p) = &pooled {
            ensure!(
                p.dims() == [self.coutp, nx / 2, ny / 2],
                rejected!(
                    "2D convolution: pooled plane {:?}, expected {:?}",
                    p.dims(),
                    [self.coutp, nx / 2, ny / 2]
                )
            );
        }
        let tiles = ny / 2;
        let scratch = || Scratch {
            v: vec![0.0f32; 16 * tiles * self.cinp],
            m: vec![0.0f32; 16 * tiles * self.coutp],
            list: Vec::with_capacity(tiles),
        };
        let mask = |i: usize| active.map(|a| &a[i * tiles..][..tiles]);
        // Tile row i writes padded rows 2i + 1, 2i + 2 of `full` and padded row i + 1 of `pooled`:
        // chunks of the interior rows, so each worker owns what it writes.
        let frs = (ny + 2) * self.coutp;
        let prs = (ny / 2 + 2) * self.coutp;
        match (full, pooled) {
            (Some(f), Some(p)) => {
                let fd = &mut f.data_mut()[frs..(nx + 1) * frs];
                let pd = &mut p.data_mut()[prs..(nx / 2 + 1) * prs];
                fd.par_chunks_mut(2 * frs)
                    .zip(pd.par_chunks_mut(prs))
                    .enumerate()
                    .for_each_init(scratch, |sc, (i, (f, p))| {
                        self.tile_row(input, i, mask(i), sc, Some(f), Some(p))
                    });
            }
            (Some(f), None) => {
                let fd = &mut f.data_mut()[frs..(nx + 1) * frs];
                fd.par_chunks_mut(2 * frs)
                    .enumerate()
                    .for_each_init(scratch, |sc, (i, f)| {
                        self.tile_row(input, i, mask(i), sc, Some(f), None)
                    });
            }
            (None, Some(p)) => {
                let pd = &mut p.data_mut()[prs..(nx / 2 + 1) * prs];
                pd.par_chunks_mut(prs)
                    .enumerate()
                    .for_each_init(scratch, |sc, (i, p)| {
                        self.tile_row(input, i, mask(i), sc, None, Some(p))
                    });
            }
            (None, None) => {}
        }
        Ok(())
    }

    /// Tile row `i`: `full` is its two padded output rows, `pooled` its padded pooled row; `mask`
    /// flags the tiles to compute (all when `None`; the others get the constant).
    fn tile_row(
        &self,
        input: &Plane,
        i: usize,
        mask: Option<&[u8]>,
        sc: &mut Scratch,
        mut full: Option<&mut [f32]>,
        mut pooled: Option<&mut [f32]>,
    ) {
        let [_, nx, ny] = input.dims();
        let tiles = ny / 2;
        let cp = self.coutp;
        sc.list.clear();
        match mask {
            None => sc.list.extend(0..tiles as u32),
            Some(m) => sc
                .list
                .extend((0..tiles as u32).filter(|&j| m[j as usize] != 0)),
        }
        if let (Some(m), Some(c)) = (mask, &self.constant) {
            for j in (0..tiles).filter(|&j| m[j] == 0) {
                if let Some(f) = full.as_deref_mut() {
                    for e in 0..2 {
                        for x in 0..2 {
                            let at = e * (ny + 2) * cp + (2 * j + x + 1) * cp;
                            f[at..at + cp].copy_from_slice(c);
                        }
                    }
                }
                if let Some(p) = pooled.as_deref_mut() {
                    p[(j + 1) * cp..(j + 2) * cp].copy_from_slice(c);
                }
            }
        }
        if sc.list.is_empty() {
            return;
        }
        // The bounds every unchecked access below relies on.
        assert!(
            i < nx / 2
                && sc.list.iter().all(|&j| (j as usize) < tiles)
                && sc.v.len() == 16 * tiles * self.cinp
                && sc.m.len() == 16 * tiles * cp
                && input.data().len() == (nx + 2) * (ny + 2) * self.cinp
                && full.as_ref().is_none_or(|f| f.len() == 2 * (ny + 2) * cp)
                && pooled.as_ref().is_none_or(|p| p.len() == (tiles + 2) * cp),
            "2D convolution: tile row buffers do not match the plane"
        );
        let job = Row {
            conv: self,
            src: input.data(),
            i,
            ny,
            list: &sc.list,
            v: &mut sc.v,
            m: &mut sc.m,
            full,
            pooled,
        };
        // SAFETY: `isa` was made by CPU detection (an `Isa` cannot be made otherwise), so the CPU runs
        // the kernel this dispatches to; the sizes were checked just above.
        unsafe {
            match self.isa.kind() {
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx512 => job.run_avx512(),
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx2 => job.run_avx2(),
                _ => job.run::<Portable>(),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::reference;

    fn weights(cout: usize, cin: usize, seed: u64) -> ConvWeights {
        let mut s = seed;
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        ConvWeights {
            shape: vec![cout, cin, 3, 3],
            weight: (0..cout * cin * 9).map(|_| next() * 0.3).collect(),
            bias: (0..cout).map(|_| next() * 0.1).collect(),
        }
    }

    /// Runs `conv` on a channel-major `input` (over the `active` tiles only, when given) and checks its
    /// full output against the reference convolution; returns both output planes and the reference.
    fn run_against_reference(
        conv: &Conv2d,
        w: &ConvWeights,
        input: &[f32],
        [cin, nx, ny]: [usize; 3],
        active: Option<&[u8]>,
        what: &str,
    ) -> (Plane, Plane, Vec<f32>) {
        let cout = w.shape[0];
        let mut plane = Plane::zeros(conv.padded_inputs(), nx, ny).unwrap();
        plane.fill_from_channel_major(cin, input).unwrap();
        let mut full = Plane::zeros(conv.padded_channels(), nx, ny).unwrap();
        let mut pooled = Plane::zeros(conv.padded_channels(), nx / 2, ny / 2).unwrap();
        let out = Outputs {
            full: Some(&mut full),
            pooled: Some(&mut pooled),
        };
        match active {
            Some(a) => conv.run_masked(&plane, a, out),
            None => conv.run(&plane, out),
        }
        .unwrap();
        let want = reference::conv2d_relu(input, w, [cin, nx, ny]);
        let mut got = vec![0.0; cout * nx * ny];
        full.channels_to_channel_major(cout, &mut got).unwrap();
        for (k, (g, e)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - e).abs() < 1e-4,
                "{what} {cin}->{cout} at {k}: {g} vs {e}"
            );
        }
        (full, pooled, want)
    }

    /// Winograd equals the direct convolution (f64 reference) on every ISA this CPU has, full and
    /// pooled outputs, channel counts that do and do not fill a vector.
    #[test]
    fn winograd_equals_direct_convolution() {
        println!("{}", crate::native::simd::coverage_line());
        // Under Miri, where the large shapes take many minutes, only small ones: 12 -> 24 channels
        // (a partial input vector; register blocks of two output vectors and of one) over 7 tiles a
        // row (a block of MR = 6 tiles and a remainder of one).
        let shapes: &[(usize, usize, usize, usize)] = if cfg!(miri) {
            &[(3, 5, 4, 6), (12, 24, 4, 14), (20, 9, 2, 2)]
        } else {
            &[
                (3, 5, 4, 6),
                (32, 48, 12, 10),
                (20, 9, 2, 2),
                (8, 16, 6, 18),
                (12, 24, 4, 14),
            ]
        };
        for isa in Isa::available() {
            for &(cin, cout, nx, ny) in shapes {
                let w = weights(cout, cin, (cin * 31 + cout) as u64);
                let conv = Conv2d::new(&w, true, isa).unwrap();
                let mut s = 7u64;
                let input: Vec<f32> = (0..cin * nx * ny)
                    .map(|_| {
                        s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                        ((s >> 41) as f32 / (1u64 << 23) as f32) - 0.3
                    })
                    .collect();
                let (full, pooled, want) =
                    run_against_reference(&conv, &w, &input, [cin, nx, ny], None, isa.name());
                let mut gp = vec![0.0; cout * (nx / 2) * (ny / 2)];
                pooled.channels_to_channel_major(cout, &mut gp).unwrap();
                for o in 0..cout {
                    for x in 0..nx / 2 {
                        for y in 0..ny / 2 {
                            let e = (0..4)
                                .map(|q| want[(o * nx + 2 * x + q / 2) * ny + 2 * y + q % 2])
                                .fold(f32::MIN, f32::max);
                            let g = gp[(o * (nx / 2) + x) * (ny / 2) + y];
                            assert!((g - e).abs() < 1e-4, "{} pooled: {g} vs {e}", isa.name());
                        }
                    }
                }
                // The margin stays zero, so the next convolution reads its padding.
                let d = full.data();
                let rs = (ny + 2) * conv.padded_channels();
                assert!(d[..rs].iter().chain(&d[(nx + 1) * rs..]).all(|&x| x == 0.0));
            }
        }
    }

    /// A map that is one vector except near a few "occupied" columns, as the stem writes it: the
    /// masked run computes only the active tiles and still equals the dense convolution.
    #[test]
    fn masked_run_equals_the_dense_convolution() {
        if !cfg!(miri) {
            masked_run([8, 16, 20, 14], &[(3, 4), (12, 9), (17, 2)]);
        }
        // Under Miri (interpreted) only this: active tiles on the border and around one occupied
        // column, and four inactive ones.
        masked_run([8, 16, 12, 8], &[(3, 4)]);
    }

    /// The test above, `cin -> cout` channels over an `nx x ny` map occupied at `columns`.
    fn masked_run([cin, cout, nx, ny]: [usize; 4], columns: &[(usize, usize)]) {
        let constant: Vec<f32> = (0..cin).map(|c| 0.1 * c as f32).collect();
        let mut occupied = vec![0u8; nx * ny];
        for &(x, y) in columns {
            occupied[x * ny + y] = 1;
        }
        let mut s = 3u64;
        let mut input = vec![0.0f32; cin * nx * ny];
        for c in 0..cin {
            for x in 0..nx {
                for y in 0..ny {
                    let near = (x.saturating_sub(1)..(x + 2).min(nx)).any(|a| {
                        (y.saturating_sub(1)..(y + 2).min(ny)).any(|b| occupied[a * ny + b] != 0)
                    });
                    s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                    input[(c * nx + x) * ny + y] = if near {
                        (s >> 41) as f32 / (1u64 << 23) as f32
                    } else {
                        constant[c]
                    };
                }
            }
        }
        let active = active_tiles(&occupied, nx, ny);
        assert!(active.contains(&0), "the test needs inactive tiles");
        let w = weights(cout, cin, 5);
        for isa in Isa::available() {
            let conv = Conv2d::new(&w, true, isa)
                .unwrap()
                .with_input_constant(&constant)
                .unwrap();
            run_against_reference(
                &conv,
                &w,
                &input,
                [cin, nx, ny],
                Some(&active),
                &format!("{} masked", isa.name()),
            );
        }
        // Without the constant a masked run is refused rather than guessed.
        let conv = Conv2d::new(&w, true, Isa::PORTABLE).unwrap();
        let plane = Plane::zeros(conv.padded_inputs(), nx, ny).unwrap();
        let mut full = Plane::zeros(conv.padded_channels(), nx, ny).unwrap();
        assert!(conv
            .run_masked(
                &plane,
                &active,
                Outputs {
                    full: Some(&mut full),
                    pooled: None
                }
            )
            .is_err());
    }

    #[test]
    fn bad_planes_are_refused() {
        let conv = Conv2d::new(&weights(8, 8, 1), false, Isa::PORTABLE).unwrap();
        let input = Plane::zeros(8, 4, 4).unwrap();
        let mut wrong = Plane::zeros(8, 2, 2).unwrap();
        assert!(conv
            .run(
                &input,
                Outputs {
                    full: Some(&mut wrong),
                    pooled: None
                }
            )
            .is_err());
        let odd = Plane::zeros(8, 3, 4).unwrap();
        let mut out = Plane::zeros(8, 3, 4).unwrap();
        assert!(conv
            .run(
                &odd,
                Outputs {
                    full: Some(&mut out),
                    pooled: None
                }
            )
            .is_err());
        assert!(conv
            .run(
                &input,
                Outputs {
                    full: None,
                    pooled: None
                }
            )
            .is_err());
    }
}
