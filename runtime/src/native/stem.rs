//! The first 2D convolution (`Encoder_block1.0` + ReLU) as a scatter from occupied voxels.
//!
//! Its input is the binary grid with height as channels, and a single LiDAR scan fills ~0.6% of it, so
//! instead of 9 x Z x C multiply-adds per pixel (0.6 GMAC at 256x256x32) each occupied voxel adds its
//! 3x3 weight columns into the neighbouring pixels: ~3.6 M adds, and no float copy of the input.

use super::ConvWeights;
use anyhow::{ensure, Result};
use ndarray::ArrayView3;
use rayon::prelude::*;

pub struct Stem {
    /// Output channels.
    c: usize,
    /// Input heights (channels of the convolution).
    z: usize,
    /// Weights as `[z][kx][ky][c]`: one contiguous column of output channels per tap.
    packed: Vec<f32>,
    bias: Vec<f32>,
}

impl Stem {
    pub fn new(w: &ConvWeights, grid_z: usize) -> Result<Stem> {
        let c = w.shape.first().copied().unwrap_or(0);
        ensure!(
            w.shape == [c, grid_z, 3, 3] && w.bias.len() == c,
            "stem convolution has weight shape {:?}, expected [C, {grid_z}, 3, 3]",
            w.shape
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
        })
    }

    pub fn channels(&self) -> usize {
        self.c
    }

    /// `relu(conv(occupancy))` for one `[X, Y, Z]` grid (values 0/1), written as `[C][X][Y]` into `out`.
    ///
    /// Works in bands of output rows, in parallel on the current rayon pool: a band's pixel-major
    /// accumulator (each scatter one contiguous C-wide add) stays in L2 until it is transposed out.
    pub fn run(&self, occ: ArrayView3<'_, u8>, out: &mut [f32]) -> Result<()> {
        let (nx, ny, nz) = occ.dim();
        let c = self.c;
        ensure!(
            nz == self.z && out.len() == c * nx * ny,
            "stem: grid {nx}x{ny}x{nz} and an output of {} values, expected height {} and {} values",
            out.len(),
            self.z,
            c * nx * ny
        );
        let occ = occ.as_standard_layout();
        let Some(cells) = occ.as_slice() else {
            anyhow::bail!("stem: the occupancy grid is not contiguous after copying");
        };
        const BAND: usize = 8;
        let out = OutPtr(out.as_mut_ptr());
        (0..nx.div_ceil(BAND)).into_par_iter().for_each(|b| {
            let x0 = b * BAND;
            let x1 = (x0 + BAND).min(nx);
            // SAFETY: each band writes only its own rows x0..x1 of every channel plane.
            unsafe { self.band(cells, [nx, ny, nz], x0, x1, out) };
        });
        Ok(())
    }

    unsafe fn band(
        &self,
        cells: &[u8],
        [nx, ny, nz]: [usize; 3],
        x0: usize,
        x1: usize,
        out: OutPtr,
    ) {
        let c = self.c;
        let mut acc = vec![0.0f32; (x1 - x0) * ny * c];
        for p in acc.chunks_exact_mut(c) {
            p.copy_from_slice(&self.bias);
        }
        // Input rows x0-1 ..= x1 reach this band's output rows through the 3-wide kernel.
        for x in x0.saturating_sub(1)..(x1 + 1).min(nx) {
            for y in 0..ny {
                let zs = &cells[(x * ny + y) * nz..][..nz];
                // Most columns are empty: test 8 heights at a time.
                if zs.chunks(8).all(|w| w.iter().fold(0u8, |a, &v| a | v) == 0) {
                    continue;
                }
                for (z, _) in zs.iter().enumerate().filter(|(_, &v)| v != 0) {
                    // Tap (kx, ky) of output pixel (x - kx + 1, y - ky + 1) reads voxel (x, y, z).
                    for kx in 0..3 {
                        let Some(ox) = (x + 1).checked_sub(kx).filter(|o| (x0..x1).contains(o))
                        else {
                            continue;
                        };
                        for ky in 0..3 {
                            let Some(oy) = (y + 1).checked_sub(ky).filter(|&o| o < ny) else {
                                continue;
                            };
                            let w = &self.packed[(z * 9 + kx * 3 + ky) * c..][..c];
                            let dst = &mut acc[((ox - x0) * ny + oy) * c..][..c];
                            for (d, &wv) in dst.iter_mut().zip(w) {
                                *d += wv;
                            }
                        }
                    }
                }
            }
        }
        // ReLU and transpose to the channel-major layout ORT takes, in tiles of pixels so that each
        // channel's writes are contiguous.
        const TILE: usize = 64;
        let plane = nx * ny;
        let first = x0 * ny;
        for (t, tile) in acc.chunks(TILE * c).enumerate() {
            let p0 = first + t * TILE;
            let n = tile.len() / c;
            for o in 0..c {
                let dst = std::slice::from_raw_parts_mut(out.0.add(o * plane + p0), n);
                for (p, d) in dst.iter_mut().enumerate() {
                    *d = tile[p * c + o].max(0.0);
                }
            }
        }
    }
}

/// The output pointer the bands share; they write disjoint rows.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

#[cfg(test)]
mod tests {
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
        let occ = Array3::from_shape_fn((nx, ny, nz), |(x, y, z)| {
            ((x * 3 + y * 5 + z * 7) % 4 == 0) as u8
        });
        let stem = Stem::new(&w, nz).unwrap();
        let mut out = vec![0.0; c * nx * ny];
        stem.run(occ.view(), &mut out).unwrap();
        for o in 0..c {
            for x in 0..nx {
                for y in 0..ny {
                    let mut s = w.bias[o];
                    for z in 0..nz {
                        for kx in 0..3 {
                            for ky in 0..3 {
                                let (ix, iy) =
                                    (x as isize + kx as isize - 1, y as isize + ky as isize - 1);
                                if ix < 0 || iy < 0 || ix >= nx as isize || iy >= ny as isize {
                                    continue;
                                }
                                let v = occ[[ix as usize, iy as usize, z]] as f32;
                                s += v * w.weight[((o * nz + z) * 3 + kx) * 3 + ky];
                            }
                        }
                    }
                    let got = out[(o * nx + x) * ny + y];
                    assert!(
                        (got - s.max(0.0)).abs() < 1e-5,
                        "({o},{x},{y}): {got} vs {}",
                        s.max(0.0)
                    );
                }
            }
        }
    }
}
