//! The pixel-major bird's-eye map the native 2D kernels pass between them.

use crate::error::{ensure, rejected};

/// `[X + 2][Y + 2][C]` floats: channels contiguous per pixel, with a one-pixel zero margin so a 3x3
/// convolution reads its padding like any other pixel. The margin is written once, at allocation.
/// The fields are private so the buffer always holds `(X + 2) * (Y + 2) * C` floats: the kernels
/// index it unchecked on the strength of `dims()`.
pub struct Plane {
    c: usize,
    nx: usize,
    ny: usize,
    data: Vec<f32>,
}

impl Plane {
    pub fn zeros(c: usize, nx: usize, ny: usize) -> Plane {
        Plane {
            c,
            nx,
            ny,
            data: vec![0.0; (nx + 2) * (ny + 2) * c],
        }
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
    pub fn to_channel_major(&self, out: &mut [f32]) {
        self.channels_to_channel_major(self.c, out)
    }

    /// Copies the first `k` channels of the interior out channel-major, `[k][X][Y]` (planes whose
    /// channel count is padded to a vector width hold zeros beyond the real ones).
    pub fn channels_to_channel_major(&self, k: usize, out: &mut [f32]) {
        let (nx, ny, c) = (self.nx, self.ny, self.c);
        assert!(k <= c, "{k} channels asked of a plane of {c}");
        assert_eq!(
            out.len(),
            k * nx * ny,
            "channel-major buffer of the wrong size"
        );
        for x in 0..nx {
            let row = &self.data[self.at(x, 0)..][..ny * c];
            for o in 0..k {
                let dst = &mut out[(o * nx + x) * ny..][..ny];
                for (y, d) in dst.iter_mut().enumerate() {
                    *d = row[y * c + o];
                }
            }
        }
    }

    /// Writes a channel-major `[k][X][Y]` map into the first `k` channels of the interior; the other
    /// channels and the margin keep what they hold (zeros, for a plane only this fills).
    pub fn fill_from_channel_major(&mut self, k: usize, src: &[f32]) {
        let (nx, ny, c) = (self.nx, self.ny, self.c);
        assert!(k <= c, "{k} channels written to a plane of {c}");
        assert_eq!(
            src.len(),
            k * nx * ny,
            "channel-major buffer of the wrong size"
        );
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
    }

    /// Copies the first `k` channels of `src` (same `[X, Y]`) into channels `at..at + k` of this
    /// plane's interior: a channel concatenation.
    pub fn copy_channels(&mut self, at: usize, src: &Plane, k: usize) -> crate::Result<()> {
        ensure!(
            src.nx == self.nx && src.ny == self.ny && k <= src.c && at + k <= self.c,
            rejected!(
                "channel copy of {k} channels from {:?} to channel {at} of {:?}",
                src.dims(),
                self.dims()
            )
        );
        for x in 0..self.nx {
            let (d0, s0) = (self.at(x, 0), src.at(x, 0));
            let (dc, sc) = (self.c, src.c);
            let dst = &mut self.data[d0..d0 + self.ny * dc];
            let from = &src.data[s0..s0 + self.ny * sc];
            for (d, s) in dst.chunks_exact_mut(dc).zip(from.chunks_exact(sc)) {
                d[at..at + k].copy_from_slice(&s[..k]);
            }
        }
        Ok(())
    }
}
