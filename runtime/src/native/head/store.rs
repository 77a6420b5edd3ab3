//! What the head's kernels share: where a convolution stores its results, the coarse prior added
//! to the logits, the fused arg-max, and the raw pointer the worker threads write through.

/// Where a convolution's results go (both head algorithms; all volumes share one geometry).
#[derive(Clone, Copy)]
pub(super) enum Store {
    /// `out = [relu](conv + addend)`, 8 channels into a volume; `addend` may be `out` itself (each
    /// voxel is read, then written).
    Volume {
        out: Ptr<f32>,
        addend: Option<Ptr<f32>>,
        relu: bool,
    },
    /// Arg-max over the classes into `labels[x][y][z]`, and the logits `[c][x][y][z]` when asked.
    /// Where `hit[x][y][z]` is non-zero (the observed-voxel rule, [`crate::observed`]), over the
    /// non-empty classes only. `hit` is only read.
    Classes {
        labels: Ptr<u8>,
        logits: Option<Ptr<f32>>,
        hit: Option<Ptr<u8>>,
        prior: Option<PriorPtr>,
    },
}

/// Scores added to the head's logits before the arg-max (the logits it writes include them):
/// `values` `[X/f][Y/f][Z/f][C]`, each voxel's classes added to the `f^3` voxels it covers. Classes
/// last, so a fine voxel reads one cache line pair, not `C` lines a class plane apart. The fused coarse heads
/// of the 1:1 graph ([`crate::native::NativeSpec::fused`]).
#[derive(Clone, Copy)]
pub struct Prior<'a> {
    pub values: &'a [f32],
    pub factor: usize,
}

/// A [`Prior`] the head's kernels read, its size checked by [`super::Head::run`].
#[derive(Clone, Copy)]
pub(super) struct PriorPtr {
    pub(super) values: Ptr<f32>,
    pub(super) factor: usize,
    /// `log2(factor)` when the factor is a power of two (every shipped graph's is 2): the arg-max
    /// of every computed voxel looks its prior up, so shifts replace three divisions there (not
    /// timed on its own).
    pub(super) shift: Option<u32>,
    /// `[X/f, Y/f, Z/f]`.
    pub(super) dims: [usize; 3],
    pub(super) classes: usize,
}

impl PriorPtr {
    /// Adds the prior of voxel `(x, y, z)` to its class scores.
    ///
    /// # Safety
    /// `(x, y, z)` lies in the grid [`super::Head::run`] checked this prior against.
    #[inline(always)]
    pub(super) unsafe fn add_to(&self, x: usize, y: usize, z: usize, classes: &mut [f32]) {
        let [_, py, pz] = self.dims;
        let (cx, cy, cz) = match self.shift {
            Some(s) => (x >> s, y >> s, z >> s),
            None => (x / self.factor, y / self.factor, z / self.factor),
        };
        let at = ((cx * py + cy) * pz + cz) * self.classes;
        for (c, v) in classes.iter_mut().enumerate().take(self.classes) {
            // SAFETY: `Head::run` checked `values` holds `classes` values per `[X/f][Y/f][Z/f]`
            // voxel, and the caller that `(x, y, z)` is inside the head's grid.
            *v += unsafe { *self.values.0.add(at + c) };
        }
    }
}

/// The arg-max over `classes` from class `from` (1 for a voxel the scan hit: the observed-voxel
/// rule); strictly greater, so the first maximum wins as in ONNX ArgMax.
#[inline(always)]
pub(super) fn arg_max_from(classes: &[f32], from: usize) -> u8 {
    // The best value kept in a register: comparing against `classes[best]` made every step wait for
    // a load whose address the previous step chose (`perf annotate`: a fifth of the class stores).
    let Some(&first) = classes.get(from) else {
        return from as u8;
    };
    let (mut best, mut top) = (from, first);
    for (c, &l) in classes.iter().enumerate().skip(from + 1) {
        if l > top {
            (best, top) = (c, l);
        }
    }
    best as u8
}

/// A raw pointer the worker threads share; every thread writes a disjoint set of x rows.
#[derive(Clone, Copy)]
pub(super) struct Ptr<T>(pub(super) *mut T);
// SAFETY: only the head's kernels dereference it, each worker within its own x row.
unsafe impl<T> Send for Ptr<T> {}
// SAFETY: as for `Send`.
unsafe impl<T> Sync for Ptr<T> {}
