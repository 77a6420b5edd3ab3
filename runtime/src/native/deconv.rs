//! 2D transposed convolutions (ONNX `ConvTranspose`, square kernel `k`, stride `s`, padding `p`, no
//! groups or dilation) over pixel-major [`Plane`]s: the decoder's upsampling. Each output pixel
//! gathers the `ceil(k / s)^2` taps that reach it, vectorised over the output channels.

use super::alloc;
use super::conv2d::{lanes, padded};
use super::plane::Plane;
#[cfg(target_arch = "x86_64")]
use super::simd::{Avx2, Avx512};
use super::simd::{Isa, IsaKind, Portable, Simd};
use crate::error::{ensure, invalid, rejected, unsupported, Result};
use crate::native::par::*;

/// Output-channel vectors one output pixel keeps in registers.
const MAXV: usize = 4;

pub struct Deconv {
    cin: usize,
    cout: usize,
    coutp: usize,
    k: usize,
    s: usize,
    p: usize,
    /// `w[kx][ky][ci][coutp]`, zero in the channel padding.
    w: Vec<f32>,
    bias: Vec<f32>,
    isa: Isa,
}

impl Deconv {
    /// `weight` is ONNX's `[C_in, C_out, k, k]`, `bias` `[C_out]` (zeros when the node has none).
    pub fn new(
        weight: &[f32],
        bias: &[f32],
        [cin, cout, k]: [usize; 3],
        stride: usize,
        pad: usize,
        isa: Isa,
    ) -> Result<Deconv> {
        let what = "transposed convolution";
        let n = alloc::product(what, &[cin, cout, k, k])?;
        ensure!(
            weight.len() == n && bias.len() == cout && k > 0 && stride > 0,
            rejected!(
                "transposed convolution: {} weights and {} biases for [{cin}, {cout}, {k}, {k}]",
                weight.len(),
                bias.len()
            )
        );
        ensure!(
            2 * pad < k + stride,
            rejected!("transposed convolution: padding {pad} with kernel {k} and stride {stride} is not supported"));
        let coutp = padded(cout, lanes(isa));
        ensure!(
            coutp / lanes(isa) <= MAXV,
            unsupported!(
                "transposed convolution: {cout} output channels; the kernel holds at most {}",
                MAXV * lanes(isa)
            )
        );
        let mut w = alloc::zeroed(alloc::product(what, &[k, k, cin, coutp])?, what)?;
        for ci in 0..cin {
            for co in 0..cout {
                for kx in 0..k {
                    for ky in 0..k {
                        w[((kx * k + ky) * cin + ci) * coutp + co] =
                            weight[((ci * cout + co) * k + kx) * k + ky];
                    }
                }
            }
        }
        let mut b = vec![0.0f32; coutp];
        b[..cout].copy_from_slice(bias);
        Ok(Deconv {
            cin,
            cout,
            coutp,
            k,
            s: stride,
            p: pad,
            w,
            bias: b,
            isa,
        })
    }

    pub fn channels(&self) -> usize {
        self.cout
    }

    pub fn padded_channels(&self) -> usize {
        self.coutp
    }

    /// The output size along one axis for an input of `n` (`n >= 1`; an error where it overflows).
    pub fn out_len(&self, n: usize) -> Result<usize> {
        let len = n
            .checked_sub(1)
            .and_then(|m| m.checked_mul(self.s))
            .and_then(|m| m.checked_add(self.k))
            .ok_or_else(|| {
                invalid!(
                    "transposed convolution: no output size for an input of {n} with stride {} \
                     and kernel {}",
                    self.s,
                    self.k
                )
            })?;
        Ok(len.saturating_sub(2 * self.p))
    }

    /// `input` holds at least `C_in` channels; `out` must be `[coutp, out_len(X), out_len(Y)]`.
    pub fn run(&self, input: &Plane, out: &mut Plane) -> Result<()> {
        let [ci, nx, ny] = input.dims();
        let (ox, oy) = (self.out_len(nx)?, self.out_len(ny)?);
        ensure!(
            ci >= self.cin && out.dims() == [self.coutp, ox, oy],
            rejected!(
                "transposed convolution: input {:?} and output {:?} for {} -> {} channels",
                input.dims(),
                out.dims(),
                self.cin,
                self.coutp
            )
        );
        let rs = (oy + 2) * self.coutp;
        let rows = &mut out.data_mut()[rs..(ox + 1) * rs];
        rows.par_chunks_mut(rs).enumerate().for_each(|(x, row)| {
            // SAFETY: `isa` was made by CPU detection (an `Isa` cannot be made otherwise), so the
            // CPU runs the kernel this dispatches to; `row` is padded output row x + 1 (checked sizes).
            unsafe {
                match self.isa.kind() {
                    #[cfg(target_arch = "x86_64")]
                    IsaKind::Avx512 => self.row_avx512(input, x, row),
                    #[cfg(target_arch = "x86_64")]
                    IsaKind::Avx2 => self.row_avx2(input, x, row),
                    _ => self.row::<Portable>(input, x, row),
                }
            }
        });
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn row_avx512(&self, input: &Plane, x: usize, row: &mut [f32]) {
        // SAFETY: this function enables exactly the features `Avx512` is written for; the caller's
        // contract carries over.
        unsafe { self.row::<Avx512>(input, x, row) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_avx2(&self, input: &Plane, x: usize, row: &mut [f32]) {
        // SAFETY: this function enables exactly the features `Avx2` is written for; the caller's
        // contract carries over.
        unsafe { self.row::<Avx2>(input, x, row) }
    }

    /// Output row `x` into `row` (one padded row of the output plane).
    ///
    /// # Safety
    /// The CPU runs `S`; `x < out_len(X)`, `row` holds `(out_len(Y) + 2) * coutp` floats, and
    /// `out_len(Y)` exists (checked by [`Deconv::run`]).
    #[inline(always)]
    unsafe fn row<S: Simd>(&self, input: &Plane, x: usize, row: &mut [f32]) {
        let [cip, nx, ny] = input.dims();
        let (k, s, p, cp, l) = (self.k, self.s, self.p, self.coutp, S::LANES);
        let oy = self.out_len(ny).unwrap_or(0);
        debug_assert!(row.len() == (oy + 2) * cp && l == lanes(self.isa));
        // The taps along one axis that reach output `o`: (kernel index, input index).
        let taps = |o: usize, n: usize| {
            let first = (o + p) % s;
            (first..k).step_by(s).filter_map(move |t| {
                let i = (o + p).checked_sub(t)? / s;
                (i < n).then_some((t, i))
            })
        };
        let src = input.data();
        // SAFETY (whole body): every input index comes from `taps`, so it is < nx (< ny), and the
        // pixel's channels `cip >= cin` lie inside `src`; weight offsets are below k * k * cin * cp;
        // the output pixel y + 1 <= oy and its `cp` floats lie inside `row`; vectors start at
        // multiples of `l` below `cp`, and `cp / l <= MAXV` (checked by `Deconv::new`).
        unsafe {
            for y in 0..oy {
                let mut acc = [S::zero(); MAXV];
                for (v, a) in acc.iter_mut().enumerate().take(cp / l) {
                    *a = S::load(self.bias.as_ptr().add(v * l));
                }
                for (kx, ix) in taps(x, nx) {
                    for (ky, iy) in taps(y, ny) {
                        let px = src.as_ptr().add(((ix + 1) * (ny + 2) + iy + 1) * cip);
                        let wt = self.w.as_ptr().add((kx * k + ky) * self.cin * cp);
                        for ci in 0..self.cin {
                            let xv = S::splat(*px.add(ci));
                            for (v, a) in acc.iter_mut().enumerate().take(cp / l) {
                                *a = S::fma(xv, S::load(wt.add(ci * cp + v * l)), *a);
                            }
                        }
                    }
                }
                let o = row.as_mut_ptr().add((y + 1) * cp);
                for (v, a) in acc.iter().enumerate().take(cp / l) {
                    S::store(o.add(v * l), *a);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against a plain scatter in f64 on every ISA this CPU has, for the decoder's three shapes.
    #[test]
    fn transposed_convolution_equals_the_scatter() {
        println!("{}", crate::native::simd::coverage_line());
        for isa in Isa::available() {
            for &(cin, cout, k, s, p, n) in &[
                (4, 4, 6, 2, 2, 5),
                (8, 8, 4, 4, 0, 3),
                (3, 5, 8, 8, 0, 2),
                (16, 16, 6, 2, 2, 4),
            ] {
                let mut st = (cin * 7 + k) as u64;
                let mut next = || {
                    st = st
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((st >> 40) as f32 / (1u64 << 24) as f32) - 0.5
                };
                let w: Vec<f32> = (0..cin * cout * k * k).map(|_| next()).collect();
                let b: Vec<f32> = (0..cout).map(|_| next()).collect();
                let input: Vec<f32> = (0..cin * n * n).map(|_| next()).collect();
                let d = Deconv::new(&w, &b, [cin, cout, k], s, p, isa).unwrap();
                let on = d.out_len(n).unwrap();
                let mut want = vec![0.0f64; cout * on * on];
                for co in 0..cout {
                    for v in want[co * on * on..][..on * on].iter_mut() {
                        *v = b[co] as f64;
                    }
                }
                for ci in 0..cin {
                    for ix in 0..n {
                        for iy in 0..n {
                            for kx in 0..k {
                                for ky in 0..k {
                                    let (ox, oy) = (
                                        (ix * s + kx) as i64 - p as i64,
                                        (iy * s + ky) as i64 - p as i64,
                                    );
                                    if ox < 0 || oy < 0 || ox >= on as i64 || oy >= on as i64 {
                                        continue;
                                    }
                                    for co in 0..cout {
                                        want[(co * on + ox as usize) * on + oy as usize] +=
                                            input[(ci * n + ix) * n + iy] as f64
                                                * w[((ci * cout + co) * k + kx) * k + ky] as f64;
                                    }
                                }
                            }
                        }
                    }
                }
                let mut plane = Plane::zeros(padded(cin, lanes(isa)), n, n).unwrap();
                plane.fill_from_channel_major(cin, &input).unwrap();
                let mut out = Plane::zeros(d.padded_channels(), on, on).unwrap();
                d.run(&plane, &mut out).unwrap();
                let mut got = vec![0.0; cout * on * on];
                out.channels_to_channel_major(cout, &mut got).unwrap();
                for (g, e) in got.iter().zip(&want) {
                    assert!(
                        (*g as f64 - e).abs() < 1e-4,
                        "{} k{k} s{s}: {g} vs {e}",
                        isa.name()
                    );
                }
            }
        }
    }
}
