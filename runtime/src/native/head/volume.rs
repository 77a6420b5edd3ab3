//! The channel-major volumes the direct head reads and writes, and the huge-page hint for every head
//! buffer.

use crate::error::{ensure, invalid, Result};
use crate::native::alloc;

/// Every buffer keeps this zero margin on each side of z, x and y: the largest dilation (3).
pub(super) const PAD: usize = 3;
/// Rows are padded to whole blocks of this many voxels, the widest block any ISA computes at once.
const BLOCK: usize = 32;
/// Taps of a 3x3x3 convolution.
pub(super) const TAPS: usize = 27;

/// A channel-major volume `[C][Z][X][Y]` with a zero margin of `PAD` voxels around z, x and y.
/// Kernels read neighbours without bounds checks; only the interior is ever written, so the margin
/// (and the row tail past `y`) stays zero across calls and the buffer can be reused. The fields
/// cannot be set from outside the head and [`Volume::zeros`] checks every size, so `data` always
/// holds exactly `c * chan` floats and every offset computed from the dims fits in `usize`.
pub struct Volume {
    pub(super) c: usize,
    pub(super) dims: [usize; 3],
    row: usize,
    plane: usize,
    pub(super) chan: usize,
    pub(super) data: Vec<f32>,
}

impl Volume {
    /// A zeroed volume; dims whose size overflows `usize`, or memory that cannot be had, are an
    /// error.
    pub fn zeros(c: usize, [z, x, y]: [usize; 3]) -> Result<Volume> {
        let [row, plane, chan, len] = Self::sizes(c, [z, x, y])?;
        let data = alloc::zeroed(len, "head volume")?;
        advise_huge_pages(&data);
        Ok(Volume {
            c,
            dims: [z, x, y],
            row,
            plane,
            chan,
            data,
        })
    }

    /// Floats per row, plane, channel and in all, checked: what [`Volume::zeros`] allocates. A
    /// channel is also kept within `isize::MAX` bytes, so the signed tap offsets cannot overflow.
    pub(super) fn sizes(c: usize, [z, x, y]: [usize; 3]) -> Result<[usize; 4]> {
        let what = "head volume";
        let row = alloc::sum(
            what,
            alloc::product(what, &[y.div_ceil(BLOCK), BLOCK])?,
            2 * PAD,
        )?;
        let plane = alloc::product(what, &[row, alloc::sum(what, x, 2 * PAD)?])?;
        let chan = alloc::product(what, &[plane, alloc::sum(what, z, 2 * PAD)?])?;
        ensure!(
            chan <= isize::MAX as usize / std::mem::size_of::<f32>(),
            invalid!("{what}: {z}x{x}x{y} voxels exceed the largest possible allocation")
        );
        Ok([row, plane, chan, alloc::product(what, &[c, chan])?])
    }

    pub(super) fn dims(&self) -> [usize; 3] {
        self.dims
    }

    pub(super) fn data(&self) -> &[f32] {
        &self.data
    }

    /// Input offsets of the 27 taps of a dilation-`d` 3x3x3 convolution relative to the output voxel
    /// (kz, kx, ky order, the order of the Conv3d weight).
    pub(super) fn taps(&self, d: usize) -> [isize; TAPS] {
        let d = d as isize;
        let mut t = [0isize; TAPS];
        let mut n = 0;
        for dz in -1..=1isize {
            for dx in -1..=1isize {
                for dy in -1..=1isize {
                    t[n] = d * (dz * self.plane as isize + dx * self.row as isize + dy);
                    n += 1;
                }
            }
        }
        t
    }

    /// Index of interior voxel (c, z, x, y).
    #[inline]
    pub(super) fn at(&self, c: usize, z: usize, x: usize, y: usize) -> usize {
        c * self.chan + (z + PAD) * self.plane + (x + PAD) * self.row + y + PAD
    }

    /// Copies a dense `[Z][X][Y]` map into channel 0.
    pub(super) fn fill_channel0(&mut self, src: &[f32]) {
        let [z, x, y] = self.dims;
        for k in 0..z {
            for i in 0..x {
                let dst = self.at(0, k, i, 0);
                let s = (k * x + i) * y;
                self.data[dst..dst + y].copy_from_slice(&src[s..s + y]);
            }
        }
    }
}

/// Asks for transparent huge pages on a large, still untouched buffer: each output row reads 72 input
/// rows spread over ~80 MB, which thrashes the TLB with 4 KiB pages. A hint only; errors are ignored.
pub(super) fn advise_huge_pages(data: &[f32]) {
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let start = data.as_ptr() as usize;
        let end = start + std::mem::size_of_val(data);
        let first = start.div_ceil(HUGE) * HUGE;
        let last = end / HUGE * HUGE;
        if last > first {
            // SAFETY: the range lies inside `data`'s allocation; MADV_HUGEPAGE changes no contents.
            unsafe {
                libc::madvise(
                    first as *mut libc::c_void,
                    last - first,
                    libc::MADV_HUGEPAGE,
                );
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = data;
}
