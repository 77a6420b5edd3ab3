//! The 3D segmentation head (spec §2.3) as hand-written direct convolutions.
//!
//! Why not ONNX Runtime: the head is 88% of the 1:1 compute, and its 8-channel 3x3x3 convolutions fit
//! neither of ORT's CPU paths (vol2col + SGEMM moves 27x the data; NCHWc wants 16-channel blocks). Here
//! each convolution reads a zero-margined channel-major volume directly: 2 x 16 output voxels along y
//! stay in registers for all 8 output channels while the 216 input taps stream past, so the only
//! memory traffic is the input rows (L1/L2 resident) and one write per output. BatchNorm is already
//! folded into the weights by the exporter; ReLU, the residual sum and the final arg-max are fused into
//! the convolutions' stores, so the 20-class logits never exist unless asked for.

use super::simd::{Isa, IsaKind, Portable, Simd};
use super::winograd::{self, HeadAlgo};
use super::ConvWeights;
use anyhow::{ensure, Result};
use rayon::prelude::*;

/// Every buffer keeps this zero margin on each side of z, x and y: the largest dilation (3).
const PAD: usize = 3;
/// Rows are padded to whole blocks of this many voxels, the widest block any ISA computes at once.
const BLOCK: usize = 32;
const TAPS: usize = 27;

/// A channel-major volume `[C][Z][X][Y]` with a zero margin of `PAD` voxels around z, x and y.
/// Kernels read neighbours without bounds checks; only the interior is ever written, so the margin
/// (and the row tail past `y`) stays zero across calls and the buffer can be reused.
pub struct Volume {
    c: usize,
    dims: [usize; 3],
    row: usize,
    plane: usize,
    chan: usize,
    data: Vec<f32>,
}

impl Volume {
    pub fn zeros(c: usize, [z, x, y]: [usize; 3]) -> Volume {
        let row = y.div_ceil(BLOCK) * BLOCK + 2 * PAD;
        let plane = row * (x + 2 * PAD);
        let chan = plane * (z + 2 * PAD);
        let data = vec![0.0; c * chan];
        advise_huge_pages(&data);
        Volume {
            c,
            dims: [z, x, y],
            row,
            plane,
            chan,
            data,
        }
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
    fn fill_channel0(&mut self, src: &[f32]) {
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

/// One convolution, its weights repacked `[ic][tap][oc]` so the inner loop reads the output channels of
/// one tap contiguously.
struct Conv {
    ic: usize,
    dilation: usize,
    packed: Vec<f32>,
    bias: Vec<f32>,
}

impl Conv {
    fn new(w: &ConvWeights, dilation: usize, ic: usize, oc: usize) -> Result<Conv> {
        ensure!(
            w.shape == [oc, ic, 3, 3, 3] && w.bias.len() == oc,
            "head convolution has weight shape {:?} and {} biases, expected [{oc}, {ic}, 3, 3, 3] and {oc}",
            w.shape,
            w.bias.len()
        );
        ensure!(
            (1..=PAD).contains(&dilation),
            "head dilation {dilation} outside 1..={PAD}"
        );
        let mut packed = vec![0.0; ic * TAPS * oc];
        for o in 0..oc {
            for i in 0..ic {
                for t in 0..TAPS {
                    packed[(i * TAPS + t) * oc + o] = w.weight[(o * ic + i) * TAPS + t];
                }
            }
        }
        Ok(Conv {
            ic,
            dilation,
            packed,
            bias: w.bias.clone(),
        })
    }
}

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
    Classes {
        labels: Ptr<u8>,
        logits: Option<Ptr<f32>>,
    },
}

/// A raw pointer the worker threads share; every thread writes a disjoint set of x rows.
#[derive(Clone, Copy)]
pub(super) struct Ptr<T>(pub(super) *mut T);
// SAFETY: only the head's kernels dereference it, each worker within its own x row.
unsafe impl<T> Send for Ptr<T> {}
// SAFETY: as for `Send`.
unsafe impl<T> Sync for Ptr<T> {}

/// The whole head with its weights, for one output grid `[Z][X][Y]`.
pub struct Head {
    dims: [usize; 3],
    classes: usize,
    conv0: Conv,
    branches: Vec<(Conv, Conv)>,
    conv_classes: Conv,
    isa: Isa,
    /// The same weights for [`HeadAlgo::Winograd`].
    wino: winograd::Plan,
    algo: HeadAlgo,
}

/// The head's working buffers (~4 x 83 MB at 1:1), kept between calls.
pub struct Scratch {
    input: Volume,
    bufs: Buffers,
}

/// The volumes between the convolutions, in the layout of the algorithm they were made for.
enum Buffers {
    Direct { x0: Volume, t: Volume, sum: Volume },
    Winograd(winograd::Buffers),
}

pub const PLANES: usize = 8;

impl Head {
    pub fn new(
        dims: [usize; 3],
        conv0: &ConvWeights,
        conv1: &[ConvWeights],
        conv2: &[ConvWeights],
        classes: &ConvWeights,
        dilations: &[usize],
        isa: Isa,
    ) -> Result<Head> {
        ensure!(
            conv1.len() == dilations.len()
                && conv2.len() == dilations.len()
                && !dilations.is_empty(),
            "head: {} conv1, {} conv2 and {} dilations; expected one of each per branch",
            conv1.len(),
            conv2.len(),
            dilations.len()
        );
        let nc = classes.shape.first().copied().unwrap_or(0);
        ensure!(
            nc == crate::grid::NUM_CLASSES,
            "head predicts {nc} classes; the native kernels are built for {}",
            crate::grid::NUM_CLASSES
        );
        let branches = conv1
            .iter()
            .zip(conv2)
            .zip(dilations)
            .map(|((a, b), &d)| {
                Ok((
                    Conv::new(a, d, PLANES, PLANES)?,
                    Conv::new(b, d, PLANES, PLANES)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let wino = winograd::Plan::new(dims, conv0, conv1, conv2, classes, dilations)?;
        Ok(Head {
            wino,
            algo: HeadAlgo::from_env(isa)?,
            dims,
            classes: nc,
            conv0: Conv::new(conv0, 1, 1, PLANES)?,
            branches,
            conv_classes: Conv::new(classes, 1, PLANES, nc)?,
            isa,
        })
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Which algorithm [`Head::run`] uses: [`HeadAlgo::from_env`] unless set with [`Head::with_algo`].
    pub fn algo(&self) -> HeadAlgo {
        self.algo
    }

    /// This head computing with `algo` (scratch made for the other algorithm is then refused).
    pub fn with_algo(mut self, algo: HeadAlgo) -> Head {
        self.algo = algo;
        self
    }

    pub fn scratch(&self) -> Scratch {
        let bufs = match self.algo {
            HeadAlgo::Direct => Buffers::Direct {
                x0: Volume::zeros(PLANES, self.dims),
                t: Volume::zeros(PLANES, self.dims),
                sum: Volume::zeros(PLANES, self.dims),
            },
            HeadAlgo::Winograd => Buffers::Winograd(self.wino.buffers()),
        };
        Scratch {
            input: Volume::zeros(1, self.dims),
            bufs,
        }
    }

    /// Runs the head on one `[Z][X][Y]` map: labels `[X][Y][Z]`, and logits `[C][X][Y][Z]` when given.
    pub fn run(
        &self,
        map: &[f32],
        scratch: &mut Scratch,
        labels: &mut [u8],
        logits: Option<&mut [f32]>,
    ) -> Result<()> {
        let [z, x, y] = self.dims;
        let n = z * x * y;
        ensure!(
            map.len() == n && labels.len() == n,
            "head input holds {} values and the label buffer {}, expected {n} ({z}x{x}x{y})",
            map.len(),
            labels.len()
        );
        if let Some(l) = &logits {
            ensure!(
                l.len() == n * self.classes,
                "logits buffer holds {} values, expected {}",
                l.len(),
                n * self.classes
            );
        }
        ensure!(
            scratch.input.dims == self.dims && scratch.input.c == 1,
            "scratch buffers were made for another head"
        );
        scratch.input.fill_channel0(map);
        let (input, x0, t, sum) = match (&mut scratch.bufs, self.algo) {
            (Buffers::Direct { x0, t, sum }, HeadAlgo::Direct) => (&scratch.input, x0, t, sum),
            (Buffers::Winograd(b), HeadAlgo::Winograd) => {
                return self.wino.run(self.isa, &scratch.input, b, labels, logits)
            }
            _ => anyhow::bail!("scratch buffers were made for the other head algorithm"),
        };
        ensure!(
            [&*x0, &*t, &*sum]
                .iter()
                .all(|v| v.dims == self.dims && v.c == PLANES),
            "scratch buffers were made for another head"
        );
        let x0_ptr = Ptr(x0.data.as_mut_ptr());
        let t_ptr = Ptr(t.data.as_mut_ptr());
        let sum_ptr = Ptr(sum.data.as_mut_ptr());
        // SAFETY (all calls below): every volume has the same geometry, so tap offsets computed on the
        // input address the margin-padded interior of each; each call reads one buffer and writes
        // another (or the same voxel it read, for the in-place residual sum).
        unsafe {
            self.conv(
                &self.conv0,
                input,
                Store::Volume {
                    out: x0_ptr,
                    addend: None,
                    relu: true,
                },
            );
            let last = self.branches.len() - 1;
            for (b, (c1, c2)) in self.branches.iter().enumerate() {
                self.conv(
                    c1,
                    x0,
                    Store::Volume {
                        out: t_ptr,
                        addend: None,
                        relu: true,
                    },
                );
                let addend = if b == 0 { x0_ptr } else { sum_ptr };
                self.conv(
                    c2,
                    t,
                    Store::Volume {
                        out: sum_ptr,
                        addend: Some(addend),
                        relu: b == last,
                    },
                );
            }
            self.conv(
                &self.conv_classes,
                sum,
                Store::Classes {
                    labels: Ptr(labels.as_mut_ptr()),
                    logits: logits.map(|l| Ptr(l.as_mut_ptr())),
                },
            );
        }
        Ok(())
    }

    /// One convolution over the whole volume, x rows spread over the rayon pool.
    unsafe fn conv(&self, conv: &Conv, input: &Volume, store: Store) {
        let [_, nx, _] = self.dims;
        let taps = input.taps(conv.dilation);
        let job = RowJob {
            head: self,
            conv,
            input,
            taps: &taps,
            store,
        };
        (0..nx).into_par_iter().for_each(|x| {
            // SAFETY: the caller (`run`) gives volumes and store buffers of this head's geometry;
            // `x < nx`, and x rows are disjoint between workers.
            unsafe { job.rows(x) }
        });
    }
}

struct RowJob<'a> {
    head: &'a Head,
    conv: &'a Conv,
    input: &'a Volume,
    taps: &'a [isize; TAPS],
    store: Store,
}

// SAFETY: shared read-only but for the store pointers, which each worker uses for its own x row.
unsafe impl Sync for RowJob<'_> {}

impl RowJob<'_> {
    /// All (z, y) outputs of one x row, with the kernel instantiated for the detected ISA.
    unsafe fn rows(&self, x: usize) {
        // SAFETY: `isa` was made by CPU detection (an `Isa` cannot be made otherwise), so the CPU runs the
        // kernel this dispatches to; the rest of the caller's contract carries over.
        unsafe {
            match self.head.isa.kind() {
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx512 => self.rows_avx512(x),
                #[cfg(target_arch = "x86_64")]
                IsaKind::Avx2 => self.rows_avx2(x),
                _ => self.rows_generic::<Portable, 1>(x),
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn rows_avx512(&self, x: usize) {
        // SAFETY: this function enables exactly the features `S` is written for; the caller's contract
        // carries over.
        unsafe { self.rows_generic::<super::simd::Avx512, 2>(x) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_avx2(&self, x: usize) {
        // SAFETY: this function enables exactly the features `S` is written for; the caller's contract
        // carries over.
        unsafe { self.rows_generic::<super::simd::Avx2, 1>(x) }
    }

    #[inline(always)]
    unsafe fn rows_generic<S: Simd, const NV: usize>(&self, x: usize) {
        // SAFETY: `x < nx` (caller) and every block starts at an interior voxel `(z, x, y0)` with
        // `y0 < ny`; a block's `step <= BLOCK` lanes may run past `ny` only into the row's padding,
        // which the kernels read but never store to (they store `valid` lanes).
        unsafe {
            let [nz, _, ny] = self.head.dims;
            let step = NV * S::LANES;
            for z in 0..nz {
                let mut y0 = 0;
                while y0 < ny {
                    let valid = (ny - y0).min(step);
                    match self.store {
                        Store::Volume { .. } => self.block8::<S, NV>(z, x, y0, valid),
                        // 20 accumulators per vector: one vector per block keeps them all in registers.
                        Store::Classes { .. } => {
                            let mut y1 = y0;
                            while y1 < y0 + valid {
                                let v = (y0 + valid - y1).min(S::LANES);
                                self.block_classes::<S>(z, x, y1, v);
                                y1 += S::LANES;
                            }
                        }
                    }
                    y0 += step;
                }
            }
        }
    }

    /// Accumulates `OC` output channels for `NV` vectors starting at input index `base`.
    #[inline(always)]
    unsafe fn accumulate<S: Simd, const OC: usize, const NV: usize>(
        &self,
        base: usize,
    ) -> [[S::V; NV]; OC] {
        // SAFETY: `base` indexes an interior voxel of channel 0 (caller); tap offsets reach at most
        // `dilation <= PAD` voxels along each axis (`Conv::new` checks it) and `NV * LANES <= BLOCK`, so
        // every load stays inside the channel's margin; `packed` holds `ic * 27 * OC` weights and `bias`
        // `OC`, as `Conv::new` built them for this `OC`.
        unsafe {
            let conv = self.conv;
            let mut acc = [[S::zero(); NV]; OC];
            for (o, a) in acc.iter_mut().enumerate() {
                let b = S::splat(*conv.bias.get_unchecked(o));
                *a = [b; NV];
            }
            let src = self.input.data.as_ptr();
            let mut w = conv.packed.as_ptr();
            for ic in 0..conv.ic {
                let p = src.add(ic * self.input.chan + base);
                for &off in self.taps {
                    let q = p.offset(off);
                    let mut v = [S::zero(); NV];
                    for (j, vj) in v.iter_mut().enumerate() {
                        *vj = S::load(q.add(j * S::LANES));
                    }
                    for a in acc.iter_mut() {
                        let wv = S::splat(*w);
                        w = w.add(1);
                        for j in 0..NV {
                            a[j] = S::fma(v[j], wv, a[j]);
                        }
                    }
                }
            }
            acc
        }
    }

    #[inline(always)]
    unsafe fn block8<S: Simd, const NV: usize>(&self, z: usize, x: usize, y0: usize, valid: usize) {
        // SAFETY: `accumulate`'s contract, and the output volume has the input's geometry (`run`):
        // `o * chan + base + lane0` with `lane0 < valid` addresses an interior voxel of this worker's x row.
        unsafe {
            let base = self.input.at(0, z, x, y0);
            let acc = self.accumulate::<S, PLANES, NV>(base);
            let Store::Volume { out, addend, relu } = self.store else {
                return;
            };
            let chan = self.input.chan;
            for (o, a) in acc.iter().enumerate() {
                for (j, &aj) in a.iter().enumerate() {
                    let lane0 = j * S::LANES;
                    if lane0 >= valid {
                        break;
                    }
                    let at = o * chan + base + lane0;
                    let mut v = aj;
                    if let Some(add) = addend {
                        v = S::add(v, S::load(add.0.add(at)));
                    }
                    if relu {
                        v = S::relu(v);
                    }
                    let n = (valid - lane0).min(S::LANES);
                    if n == S::LANES {
                        S::store(out.0.add(at), v);
                    } else {
                        // The row tail: the lanes past `valid` belong to the zero margin.
                        let mut tmp = [0.0f32; 16];
                        S::store(tmp.as_mut_ptr(), v);
                        std::ptr::copy_nonoverlapping(tmp.as_ptr(), out.0.add(at), n);
                    }
                }
            }
        }
    }

    #[inline(always)]
    unsafe fn block_classes<S: Simd>(&self, z: usize, x: usize, y0: usize, valid: usize) {
        // SAFETY: `accumulate`'s contract; `labels` holds `nx * ny * nz` bytes and `logits` `C` times as
        // many floats (`run` checks both), and `first + l * nz` with `l < valid` is voxel `(x, y0 + l, z)`
        // of this worker's x row.
        unsafe {
            let base = self.input.at(0, z, x, y0);
            let acc = self.accumulate::<S, { crate::grid::NUM_CLASSES }, 1>(base);
            let Store::Classes { labels, logits } = self.store else {
                return;
            };
            let [nz, nx, ny] = self.head.dims;
            let mut best = acc[0][0];
            let mut index = S::zero();
            for (c, a) in acc.iter().enumerate().skip(1) {
                (best, index) = S::argmax_step(best, index, a[0], S::splat(c as f32));
            }
            let mut idx = [0.0f32; 16];
            S::store(idx.as_mut_ptr(), index);
            // Output layout [X][Y][Z]: consecutive y are Z apart.
            let first = (x * ny + y0) * nz + z;
            for (l, &i) in idx.iter().take(valid).enumerate() {
                *labels.0.add(first + l * nz) = i as u8;
            }
            if let Some(lg) = logits {
                let per_class = nx * ny * nz;
                let mut vals = [0.0f32; 16];
                for (c, a) in acc.iter().enumerate() {
                    S::store(vals.as_mut_ptr(), a[0]);
                    for (l, &v) in vals.iter().take(valid).enumerate() {
                        *lg.0.add(c * per_class + first + l * nz) = v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// A direct, obviously-correct Conv3d (zero padding = dilation) on dense [C][Z][X][Y].
    pub(crate) fn conv3d_ref(
        input: &[f32],
        ic: usize,
        dims: [usize; 3],
        w: &ConvWeights,
        d: usize,
    ) -> Vec<f32> {
        let [nz, nx, ny] = dims;
        let oc = w.shape[0];
        let n = nz * nx * ny;
        let mut out = vec![0.0f32; oc * n];
        for o in 0..oc {
            for z in 0..nz {
                for x in 0..nx {
                    for y in 0..ny {
                        let mut s = w.bias[o] as f64;
                        for i in 0..ic {
                            for kz in 0..3 {
                                for kx in 0..3 {
                                    for ky in 0..3 {
                                        let zz = z as isize + (kz as isize - 1) * d as isize;
                                        let xx = x as isize + (kx as isize - 1) * d as isize;
                                        let yy = y as isize + (ky as isize - 1) * d as isize;
                                        if zz < 0
                                            || xx < 0
                                            || yy < 0
                                            || zz >= nz as isize
                                            || xx >= nx as isize
                                            || yy >= ny as isize
                                        {
                                            continue;
                                        }
                                        let v = input[i * n
                                            + (zz as usize * nx + xx as usize) * ny
                                            + yy as usize];
                                        s += (v * w.weight
                                            [(((o * ic + i) * 3 + kz) * 3 + kx) * 3 + ky])
                                            as f64;
                                    }
                                }
                            }
                        }
                        out[o * n + (z * nx + x) * ny + y] = s as f32;
                    }
                }
            }
        }
        out
    }

    pub(crate) fn weights(oc: usize, ic: usize, seed: &mut u64) -> ConvWeights {
        let mut next = || {
            *seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((*seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.6
        };
        ConvWeights {
            shape: vec![oc, ic, 3, 3, 3],
            weight: (0..oc * ic * 27).map(|_| next()).collect(),
            bias: (0..oc).map(|_| next()).collect(),
        }
    }

    /// The head from the closed form in spec §2.3, on the reference convolution.
    fn head_ref(
        map: &[f32],
        dims: [usize; 3],
        c0: &ConvWeights,
        c1: &[ConvWeights],
        c2: &[ConvWeights],
        cc: &ConvWeights,
    ) -> Vec<f32> {
        let relu = |v: Vec<f32>| v.into_iter().map(|x| x.max(0.0)).collect::<Vec<_>>();
        let x0 = relu(conv3d_ref(map, 1, dims, c0, 1));
        let mut sum = x0.clone();
        for (d, (a, b)) in c1.iter().zip(c2).enumerate() {
            let t = relu(conv3d_ref(&x0, 8, dims, a, d + 1));
            let u = conv3d_ref(&t, 8, dims, b, d + 1);
            for (s, v) in sum.iter_mut().zip(u) {
                *s += v;
            }
        }
        conv3d_ref(&relu(sum), 8, dims, cc, 1)
    }

    /// Runs the head with `algo` on `isa` against the reference; returns the worst logit difference
    /// `|a - b| / (1 + |a|)`, and the labels and logits (`[C][X][Y][Z]`).
    pub(crate) fn check(
        dims: [usize; 3],
        isa: Isa,
        algo: HeadAlgo,
        tolerance: f32,
    ) -> (f32, Vec<u8>, Vec<f32>) {
        let mut seed = 7u64;
        let c0 = weights(8, 1, &mut seed);
        let c1: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
        let c2: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
        let cc = weights(20, 8, &mut seed);
        let [nz, nx, ny] = dims;
        let n = nz * nx * ny;
        let map: Vec<f32> = (0..n)
            .map(|i| ((i * 7919 % 13) as f32 - 6.0) / 4.0)
            .collect();
        let want = head_ref(&map, dims, &c0, &c1, &c2, &cc);
        let head = Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], isa)
            .unwrap()
            .with_algo(algo);
        let mut scratch = head.scratch();
        let mut labels = vec![0u8; n];
        let mut logits = vec![0.0f32; 20 * n];
        // Twice: the second call reuses the scratch and must not see the first call's values.
        for _ in 0..2 {
            head.run(&map, &mut scratch, &mut labels, Some(&mut logits))
                .unwrap();
        }
        let mut worst = 0.0f32;
        for c in 0..20 {
            for z in 0..nz {
                for x in 0..nx {
                    for y in 0..ny {
                        let a = want[c * n + (z * nx + x) * ny + y];
                        let b = logits[c * n + (x * ny + y) * nz + z];
                        worst = worst.max((a - b).abs() / (1.0 + a.abs()));
                    }
                }
            }
        }
        assert!(
            worst < tolerance,
            "{isa:?} {algo:?} {dims:?}: logits differ by {worst}"
        );
        for z in 0..nz {
            for x in 0..nx {
                for y in 0..ny {
                    let l = labels[(x * ny + y) * nz + z] as usize;
                    let got = logits[l * n + (x * ny + y) * nz + z];
                    let max = (0..20)
                        .map(|c| logits[c * n + (x * ny + y) * nz + z])
                        .fold(f32::NEG_INFINITY, f32::max);
                    assert_eq!(got, max, "label is not the arg-max at {z},{x},{y}");
                }
            }
        }
        (worst, labels, logits)
    }

    #[test]
    fn matches_reference_convolution_on_every_isa() {
        eprintln!("{}", crate::native::simd::coverage_line());
        let isas = Isa::available();
        // Row lengths below, at and above a block, with a ragged tail.
        for dims in [[4, 5, 3], [8, 6, 37], [5, 3, 64]] {
            for &isa in &isas {
                check(dims, isa, HeadAlgo::Direct, 1e-4);
            }
        }
    }
}
