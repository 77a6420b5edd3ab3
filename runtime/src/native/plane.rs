//! The pixel-major bird's-eye map the native 2D kernels pass between them.

use super::alloc;
use crate::error::{ensure, invalid, rejected, Result};
use crate::native::par::*;

/// `[X + 2][Y + 2][C]` floats: channels contiguous per pixel, with a one-pixel zero margin so a 3x3
/// convolution reads its padding like any other pixel. The margin is written once, at allocation.
/// The fields are private and [`Plane::zeros`] checks the size, so the buffer always holds exactly
/// `(X + 2) * (Y + 2) * C` floats and that product fits in `usize`: the kernels index it unchecked
/// on the strength of `dims()`, and no index they compute from the dims can overflow.
pub struct Plane {
    c: usize,
    nx: usize,
    ny: usize,
    data: Vec<f32>,
}

impl Plane {
    /// A zeroed `[X + 2][Y + 2][C]` plane; dims whose size overflows `usize`, or memory that cannot
    /// be had, are an error (so no plane's buffer is shorter than its dims say).
    pub fn zeros(c: usize, nx: usize, ny: usize) -> Result<Plane> {
        let what = "pixel-major plane";
        let len = alloc::product(
            what,
            &[alloc::sum(what, nx, 2)?, alloc::sum(what, ny, 2)?, c],
        )?;
        Ok(Plane {
            c,
            nx,
            ny,
            data: alloc::zeroed(len, what)?,
        })
    }

    /// The floats, margin included, `[X + 2][Y + 2][C]`.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    pub fn dims(&self) -> [usize; 3] {
        [self.c, self.nx, self.ny]
    }

    /// Index of channel 0 of pixel `(x, y)` (unpadded coordinates; -1 and `nx`/`ny` are the margin).
    #[inline(always)]
    pub fn at(&self, x: usize, y: usize) -> usize {
        ((x + 1) * (self.ny + 2) + y + 1) * self.c
    }

    /// Floats between vertically adjacent pixels.
    pub fn row_stride(&self) -> usize {
        (self.ny + 2) * self.c
    }

    /// Copies the interior out channel-major, `[C][X][Y]`, as ONNX Runtime takes it.
    pub fn to_channel_major(&self, out: &mut [f32]) -> Result<()> {
        self.channels_to_channel_major(self.c, out)
    }

    /// Copies the first `k` channels of the interior out channel-major, `[k][X][Y]` (planes whose
    /// channel count is padded to a vector width hold zeros beyond the real ones).
    pub fn channels_to_channel_major(&self, k: usize, out: &mut [f32]) -> Result<()> {
        let (nx, ny, c) = (self.nx, self.ny, self.c);
        self.check_channel_major(k, out.len())?;
        if nx * ny == 0 {
            return Ok(());
        }
        // One x row per job, each writing its `ny` floats in every channel's block (a job per
        // channel instead would read the whole plane once per channel).
        let mut by_x: Vec<Vec<&mut [f32]>> = (0..nx).map(|_| Vec::with_capacity(k)).collect();
        for block in out.chunks_exact_mut(nx * ny) {
            for (x, dst) in block.chunks_exact_mut(ny).enumerate() {
                by_x[x].push(dst);
            }
        }
        by_x.into_par_iter().enumerate().for_each(|(x, dsts)| {
            let row = &self.data[self.at(x, 0)..][..ny * c];
            for (o, dst) in dsts.into_iter().enumerate() {
                for (y, d) in dst.iter_mut().enumerate() {
                    *d = row[y * c + o];
                }
            }
        });
        Ok(())
    }

    /// `k <= C` and `len == k * X * Y` (no overflow: `k * X * Y <= C * (X + 2) * (Y + 2)`).
    fn check_channel_major(&self, k: usize, len: usize) -> Result<()> {
        let (nx, ny, c) = (self.nx, self.ny, self.c);
        ensure!(
            k <= c && len == k * nx * ny,
            invalid!(
                "a channel-major buffer of {len} floats for {k} channels of a {c}-channel \
                 {nx}x{ny} plane; expected at most {c} channels of {} floats",
                nx * ny
            )
        );
        Ok(())
    }

    /// Writes a channel-major `[k][X][Y]` map into the first `k` channels of the interior; the other
    /// channels and the margin keep what they hold (zeros, for a plane only this fills).
    pub fn fill_from_channel_major(&mut self, k: usize, src: &[f32]) -> Result<()> {
        let (nx, ny, c) = (self.nx, self.ny, self.c);
        self.check_channel_major(k, src.len())?;
        for x in 0..nx {
            let at = self.at(x, 0);
            let row = &mut self.data[at..][..ny * c];
            for o in 0..k {
                let s = &src[(o * nx + x) * ny..][..ny];
                for (y, v) in s.iter().enumerate() {
                    row[y * c + o] = *v;
                }
            }
        }
        Ok(())
    }

    /// Copies the first `k` channels of `src` (same `[X, Y]`) into channels `at..at + k` of this
    /// plane's interior: a channel concatenation.
    pub fn copy_channels(&mut self, at: usize, src: &Plane, k: usize) -> Result<()> {
        ensure!(
            src.nx == self.nx
                && src.ny == self.ny
                && k <= src.c
                && at.checked_add(k).is_some_and(|end| end <= self.c),
            rejected!(
                "channel copy of {k} channels from {:?} to channel {at} of {:?}",
                src.dims(),
                self.dims()
            )
        );
        let (ny, dc, sc) = (self.ny, self.c, src.c);
        // Nothing to copy; a source without channels (`k == 0`) has no pixels to step over.
        if self.nx * ny * dc == 0 || k == 0 {
            return Ok(());
        }
        // Row by row on the pool (the concatenations before the 1:1 head move ~16 MB): padded row
        // `x + 1` of each plane, its interior `ny` pixels after the one-pixel margin.
        let (ds, ss) = (self.row_stride(), src.row_stride());
        let rows = &mut self.data[ds..(self.nx + 1) * ds];
        rows.par_chunks_mut(ds).enumerate().for_each(|(x, row)| {
            let from = &src.data[(x + 1) * ss + sc..][..ny * sc];
            let dst = &mut row[dc..][..ny * dc];
            for (d, s) in dst.chunks_exact_mut(dc).zip(from.chunks_exact(sc)) {
                d[at..at + k].copy_from_slice(&s[..k]);
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(c: usize, nx: usize, ny: usize, salt: f32) -> Plane {
        let mut p = Plane::zeros(c, nx, ny).unwrap();
        for x in 0..nx {
            for y in 0..ny {
                let at = p.at(x, y);
                for k in 0..c {
                    p.data[at + k] = salt + (x * 1000 + y * 10 + k) as f32;
                }
            }
        }
        p
    }

    /// The row-parallel copies against their per-element definitions, on planes
    /// whose channel counts differ, and the margins stay zero.
    #[test]
    fn concatenation_and_channel_major_copies_match_their_definition() {
        let (nx, ny) = (5, 7);
        let src = plane(3, nx, ny, 0.5);
        let mut dst = plane(8, nx, ny, -1.0);
        let before = dst.data.clone();
        dst.copy_channels(4, &src, 2).unwrap();
        for x in 0..nx {
            for y in 0..ny {
                for k in 0..8 {
                    let want = if (4..6).contains(&k) {
                        src.data[src.at(x, y) + k - 4]
                    } else {
                        before[dst.at(x, y) + k]
                    };
                    assert_eq!(dst.data[dst.at(x, y) + k], want, "({x}, {y}) channel {k}");
                }
            }
        }
        let nonzero_margin = dst
            .data
            .iter()
            .enumerate()
            .filter(|&(i, v)| {
                let (px, py) = (i / 8 / (ny + 2), i / 8 % (ny + 2));
                (px == 0 || px == nx + 1 || py == 0 || py == ny + 1) && *v != 0.0
            })
            .count();
        assert_eq!(nonzero_margin, 0, "a margin was written");
        let mut out = vec![0.0; 5 * nx * ny];
        dst.channels_to_channel_major(5, &mut out).unwrap();
        for o in 0..5 {
            for x in 0..nx {
                for y in 0..ny {
                    assert_eq!(out[(o * nx + x) * ny + y], dst.data[dst.at(x, y) + o]);
                }
            }
        }
    }
}
