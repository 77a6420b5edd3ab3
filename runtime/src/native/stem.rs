//! The first 2D convolution (`Encoder_block1.0` + ReLU) as a scatter from occupied voxels.
//!
//! Its input is the binary grid with height as channels, and a single LiDAR scan fills ~0.6% of it, so
//! instead of 9 x Z x C multiply-adds per pixel (0.6 GMAC at 256x256x32) each occupied voxel adds its
//! 3x3 weight columns into the neighbouring pixels: ~3.6 M adds, and no float copy of the input.

use super::plane::Plane;
use super::simd::{Isa, IsaKind, Portable, Simd};
use super::ConvWeights;
use crate::error::{bail, ensure, rejected, Result};
use crate::native::par::*;
use ndarray::ArrayView3;

pub struct Stem {
    /// Output channels.
    c: usize,
    /// Input heights (channels of the convolution).
    z: usize,
    /// Weights as `[z][kx][ky][c]`: one contiguous column of output channels per tap.
    packed: Vec<f32>,
    bias: Vec<f32>,
    isa: Isa,
}

impl Stem {
    pub fn new(w: &ConvWeights, grid_z: usize, isa: Isa) -> Result<Stem> {
        let c = w.shape.first().copied().unwrap_or(0);
        ensure!(
            w.shape == [c, grid_z, 3, 3]
                && w.bias.len() == c
                && Some(w.weight.len()) == c.checked_mul(grid_z).and_then(|n| n.checked_mul(9)),
            rejected!(
                "stem convolution has weight shape {:?}, expected [C, {grid_z}, 3, 3]",
                w.shape
            )
        );
        let mut packed = vec![0.0; grid_z * 9 * c];
        for o in 0..c {
            for z in 0..grid_z {
                for t in 0..9 {
                    packed[(z * 9 + t) * c + o] = w.weight[(o * grid_z + z) * 9 + t];
                }
            }
        }
        Ok(Stem {
            c,
            z: grid_z,
            packed,
            bias: w.bias.clone(),
            isa,
        })
    }

    pub fn channels(&self) -> usize {
        self.c
    }

    /// `relu(conv(occupancy))` for one `[X, Y, Z]` grid (values 0/1), written into the interior of
    /// `out`, and `occupied[x * Y + y] = 1` for every column holding a voxel (0 elsewhere): the later
    /// kernels skip what lies far from any.
    ///
    /// Works in bands of output rows, in parallel on the current rayon pool; a band's rows (~256 KB)
    /// stay in L2 while its voxels scatter into them.
    pub fn run(&self, occ: ArrayView3<'_, u8>, out: &mut Plane, occupied: &mut [u8]) -> Result<()> {
        let (nx, ny, nz) = occ.dim();
        ensure!(
            nz == self.z && out.dims() == [self.c, nx, ny] && occupied.len() == nx * ny,
            rejected!("stem: grid {nx}x{ny}x{nz} with an output of {:?} and {} column flags, expected height {} \
             and [{}, {nx}, {ny}]",
            out.dims(),
            occupied.len(),
            self.z,
            self.c));
        let occ = occ.as_standard_layout();
        let Some(cells) = occ.as_slice() else {
            bail!(rejected!(
                "stem: the occupancy grid is not contiguous after copying"
            ));
        };
        const BAND: usize = 8;
        let shared = Shared {
            plane: out.data_mut().as_mut_ptr(),
            occupied: occupied.as_mut_ptr(),
        };
        let geometry = (out.row_stride(), out.at(0, 0));
        (0..nx.div_ceil(BAND)).into_par_iter().for_each(|b| {
            let x0 = b * BAND;
            let x1 = (x0 + BAND).min(nx);
            // SAFETY: each band writes only its own rows x0..x1 of the plane and of `occupied`.
            unsafe { self.band(cells, [nx, ny, nz], x0, x1, geometry, shared) };
        });
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    unsafe fn band(
        &self,
        cells: &[u8],
        dims: [usize; 3],
        x0: usize,
        x1: usize,
        geometry: (usize, usize),
        shared: Shared,
    ) {
        // SAFETY: `isa` was made by CPU detection (an `Isa` cannot be made otherwise), so the CPU runs the
        // kernel this dispatches to; the rest of the caller's contract carries over.
        unsafe {
            match self.isa.kind() {
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx512 => self.band_avx512(cells, dims, x0, x1, geometry, shared),
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx2 => self.band_avx2(cells, dims, x0, x1, geometry, shared),
                _ => self.band_body::<Portable>(cells, dims, x0, x1, geometry, shared),
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn band_avx512(
        &self,
        cells: &[u8],
        dims: [usize; 3],
        x0: usize,
        x1: usize,
        geometry: (usize, usize),
        shared: Shared,
    ) {
        // SAFETY: this function enables exactly the features `S` is written for; the caller's contract
        // carries over.
        unsafe { self.band_body::<super::simd::Avx512>(cells, dims, x0, x1, geometry, shared) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn band_avx2(
        &self,
        cells: &[u8],
        dims: [usize; 3],
        x0: usize,
        x1: usize,
        geometry: (usize, usize),
        shared: Shared,
    ) {
        // SAFETY: this function enables exactly the features `S` is written for; the caller's contract
        // carries over.
        unsafe { self.band_body::<super::simd::Avx2>(cells, dims, x0, x1, geometry, shared) }
    }

    /// One band, with per-pixel channel vectors of `S` (scalar when `C` is not a multiple of its lanes).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn band_body<S: Simd>(
        &self,
        cells: &[u8],
        [nx, ny, nz]: [usize; 3],
        x0: usize,
        x1: usize,
        (row_stride, origin): (usize, usize),
        shared: Shared,
    ) {
        // SAFETY: `run` checked the plane's dims against the grid, so rows `x0..x1` (`x1 <= nx`), each
        // `ny * c` floats from `origin + x * row_stride`, lie inside the plane, and `occupied` holds `nx * ny`
        // flags; this band alone writes those rows of both.
        unsafe {
            let c = self.c;
            let row = |x: usize| {
                std::slice::from_raw_parts_mut(shared.plane.add(origin + x * row_stride), ny * c)
            };
            // Input rows lo..hi reach this band's output rows through the 3-wide kernel.
            let (lo, hi) = (x0.saturating_sub(1), (x1 + 1).min(nx));
            let mut flags = vec![0u8; (hi - lo) * ny];
            for x in lo..hi {
                for y in 0..ny {
                    let col = &cells[(x * ny + y) * nz..][..nz];
                    // Eight heights per test: `as_chunks` gives whole [u8; 8] words and the rest.
                    let (words, rest) = col.as_chunks::<8>();
                    let any = words.iter().fold(0u64, |a, w| a | u64::from_ne_bytes(*w))
                        | rest.iter().fold(0u64, |a, &v| a | u64::from(v));
                    flags[(x - lo) * ny + y] = u8::from(any != 0);
                }
            }
            for x in x0..x1 {
                std::ptr::copy_nonoverlapping(
                    flags.as_ptr().add((x - lo) * ny),
                    shared.occupied.add(x * ny),
                    ny,
                );
            }
            // Pixels no voxel reaches hold relu(bias) from the start; the others bias, then the scatter,
            // then the ReLU.
            let constant = self.constant();
            let mut near = vec![0u8; (x1 - x0) * ny];
            for x in x0..x1 {
                let n = &mut near[(x - x0) * ny..][..ny];
                for sx in x.saturating_sub(1).max(lo)..(x + 2).min(hi) {
                    for (y, &f) in flags[(sx - lo) * ny..][..ny].iter().enumerate() {
                        if f != 0 {
                            n[y.saturating_sub(1)..(y + 2).min(ny)].fill(1);
                        }
                    }
                }
                for (p, &m) in row(x).chunks_exact_mut(c).zip(n.iter()) {
                    copy::<S>(p, if m != 0 { &self.bias } else { &constant });
                }
            }
            for x in lo..hi {
                for y in 0..ny {
                    if flags[(x - lo) * ny + y] == 0 {
                        continue;
                    }
                    let zs = &cells[(x * ny + y) * nz..][..nz];
                    for (z, _) in zs.iter().enumerate().filter(|(_, &v)| v != 0) {
                        // Tap (kx, ky) of output pixel (x - kx + 1, y - ky + 1) reads voxel (x, y, z).
                        for kx in 0..3 {
                            let Some(ox) = (x + 1).checked_sub(kx).filter(|o| (x0..x1).contains(o))
                            else {
                                continue;
                            };
                            let dst_row = row(ox);
                            for ky in 0..3 {
                                let Some(oy) = (y + 1).checked_sub(ky).filter(|&o| o < ny) else {
                                    continue;
                                };
                                let w = &self.packed[(z * 9 + kx * 3 + ky) * c..][..c];
                                add::<S>(&mut dst_row[oy * c..][..c], w);
                            }
                        }
                    }
                }
            }
            for x in x0..x1 {
                for (p, &m) in row(x).chunks_exact_mut(c).zip(&near[(x - x0) * ny..][..ny]) {
                    if m != 0 {
                        relu::<S>(p);
                    }
                }
            }
        }
    }

    /// The stem's output where no voxel is within reach: `relu(bias)`.
    pub fn constant(&self) -> Vec<f32> {
        self.bias.iter().map(|b| b.max(0.0)).collect()
    }
}

#[inline(always)]
unsafe fn copy<S: Simd>(dst: &mut [f32], src: &[f32]) {
    // SAFETY: `src` holds at least `dst.len()` floats (caller), and `k + LANES <= dst.len()` because the
    // length is a multiple of `LANES`.
    unsafe {
        if !dst.len().is_multiple_of(S::LANES) {
            return dst.copy_from_slice(src);
        }
        for k in (0..dst.len()).step_by(S::LANES) {
            S::store(dst.as_mut_ptr().add(k), S::load(src.as_ptr().add(k)));
        }
    }
}

#[inline(always)]
unsafe fn add<S: Simd>(dst: &mut [f32], src: &[f32]) {
    // SAFETY: `src` holds at least `dst.len()` floats (caller), and `k + LANES <= dst.len()` because the
    // length is a multiple of `LANES`.
    unsafe {
        if !dst.len().is_multiple_of(S::LANES) {
            return dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
        }
        for k in (0..dst.len()).step_by(S::LANES) {
            let p = dst.as_mut_ptr().add(k);
            S::store(p, S::add(S::load(p), S::load(src.as_ptr().add(k))));
        }
    }
}

#[inline(always)]
unsafe fn relu<S: Simd>(v: &mut [f32]) {
    // SAFETY: `k + LANES <= v.len()` because the length is a multiple of `LANES`.
    unsafe {
        if !v.len().is_multiple_of(S::LANES) {
            return v.iter_mut().for_each(|x| *x = x.max(0.0));
        }
        for k in (0..v.len()).step_by(S::LANES) {
            let p = v.as_mut_ptr().add(k);
            S::store(p, S::relu(S::load(p)));
        }
    }
}

/// The output pointers the bands share; they write disjoint rows.
#[derive(Clone, Copy)]
struct Shared {
    plane: *mut f32,
    occupied: *mut u8,
}
// SAFETY: the pointers are only dereferenced by `band_body`, where each band writes its own rows.
unsafe impl Send for Shared {}
// SAFETY: as for `Send`; no band reads what another writes.
unsafe impl Sync for Shared {}
#[cfg(test)]
mod tests {
    use super::super::reference::conv2d_relu;
    use super::*;
    use ndarray::Array3;

    #[test]
    fn scatter_equals_dense_convolution() {
        let (nx, ny, nz, c) = (7, 5, 4, 3);
        let mut seed = 3u32;
        let mut rnd = || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let w = ConvWeights {
            shape: vec![c, nz, 3, 3],
            weight: (0..c * nz * 9).map(|_| rnd()).collect(),
            bias: (0..c).map(|_| rnd() * 0.1).collect(),
        };
        // Dense in the lower rows, empty above, so both pixel kinds occur.
        let occ = Array3::from_shape_fn((nx, ny, nz), |(x, y, z)| {
            (x < 3 && (x * 3 + y * 5 + z * 7) % 4 == 0) as u8
        });
        eprintln!("{}", crate::native::simd::coverage_line());
        for isa in Isa::available() {
            let stem = Stem::new(&w, nz, isa).unwrap();
            let mut plane = Plane::zeros(c, nx, ny).unwrap();
            let mut occupied = vec![9; nx * ny];
            // A full grid first: the second run must leave nothing of it behind.
            let full = Array3::from_elem((nx, ny, nz), 1u8);
            stem.run(full.view(), &mut plane, &mut occupied).unwrap();
            stem.run(occ.view(), &mut plane, &mut occupied).unwrap();
            let mut out = vec![0.0; c * nx * ny];
            plane.to_channel_major(&mut out).unwrap();
            for x in 0..nx {
                for y in 0..ny {
                    let any = (0..nz).any(|z| occ[[x, y, z]] != 0);
                    assert_eq!(occupied[x * ny + y], u8::from(any), "column ({x},{y})");
                }
            }
            // The occupancy as a channel-major map, heights as channels.
            let occ_cm: Vec<f32> = (0..nz * nx * ny)
                .map(|k| occ[[k / ny % nx, k % ny, k / (nx * ny)]] as f32)
                .collect();
            let want = conv2d_relu(&occ_cm, &w, [nz, nx, ny]);
            for (k, (g, e)) in out.iter().zip(&want).enumerate() {
                assert!((g - e).abs() < 1e-5, "{isa:?} [{k}]: {g} vs {e}");
            }
            // The zero margin survives, so the next convolution reads zero padding.
            for x in 0..nx + 2 {
                for y in 0..ny + 2 {
                    if x == 0 || y == 0 || x == nx + 1 || y == ny + 1 {
                        let p = (x * (ny + 2) + y) * c;
                        assert!(
                            plane.data()[p..p + c].iter().all(|&v| v == 0.0),
                            "{isa:?} margin ({x},{y})"
                        );
                    }
                }
            }
        }
    }
}
