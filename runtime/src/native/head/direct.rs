//! The head as direct convolutions, the reference path (and the default on AVX-512).
//!
//! Each convolution reads a zero-margined channel-major volume directly: 2 x 16 output voxels along y
//! stay in registers for all 8 output channels while the 216 input taps stream past, so the only
//! memory traffic is the input rows (L1/L2 resident) and one write per output.

use super::gate::{any, Sets};
use super::volume::{Volume, PAD, TAPS};
use super::{Ptr, Store, PLANES};
use crate::error::{ensure, rejected, Result};
use crate::native::par::*;
use crate::native::simd::{Isa, IsaKind, Portable, Simd};
use crate::native::ConvWeights;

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
            w.shape == [oc, ic, 3, 3, 3]
                && w.bias.len() == oc
                && Some(w.weight.len()) == oc.checked_mul(ic * TAPS),
            rejected!("head convolution has weight shape {:?}, {} weights and {} biases, expected [{oc}, {ic}, 3, 3, 3] and {oc}",
            w.shape,
            w.weight.len(),
            w.bias.len()));
        ensure!(
            (1..=PAD).contains(&dilation),
            rejected!("head dilation {dilation} outside 1..={PAD}")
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

/// The head's weights, repacked for the direct kernels.
pub(super) struct Direct {
    conv0: Conv,
    branches: Vec<(Conv, Conv)>,
    classes: Conv,
}

/// The volumes between the direct convolutions (~3 x 83 MB at 1:1).
pub(super) struct Buffers {
    x0: Volume,
    t: Volume,
    sum: Volume,
}

impl Direct {
    pub(super) fn new(
        conv0: &ConvWeights,
        conv1: &[ConvWeights],
        conv2: &[ConvWeights],
        classes: &ConvWeights,
        dilations: &[usize],
    ) -> Result<Direct> {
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
        Ok(Direct {
            conv0: Conv::new(conv0, 1, 1, PLANES)?,
            branches,
            classes: Conv::new(
                classes,
                1,
                PLANES,
                classes.shape.first().copied().unwrap_or(0),
            )?,
        })
    }

    pub(super) fn buffers(dims: [usize; 3]) -> Result<Buffers> {
        Ok(Buffers {
            x0: Volume::zeros(PLANES, dims)?,
            t: Volume::zeros(PLANES, dims)?,
            sum: Volume::zeros(PLANES, dims)?,
        })
    }

    /// The head on `input` (channel 0 filled), `labels` and `logits` of the sizes [`super::Head::run`]
    /// checked.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run(
        &self,
        isa: Isa,
        input: &Volume,
        bufs: &mut Buffers,
        labels: &mut [u8],
        logits: Option<&mut [f32]>,
        hit: Option<&[u8]>,
        prior: Option<super::PriorPtr>,
        gate: Option<&Sets>,
    ) -> Result<()> {
        let dims = input.dims;
        let Buffers { x0, t, sum } = bufs;
        ensure!(
            [&*x0, &*t, &*sum]
                .iter()
                .all(|v| v.dims == dims && v.c == PLANES),
            rejected!("scratch buffers were made for another head")
        );
        let x0_ptr = Ptr(x0.data.as_mut_ptr());
        let t_ptr = Ptr(t.data.as_mut_ptr());
        let sum_ptr = Ptr(sum.data.as_mut_ptr());
        let [nz, nx, _] = dims;
        ensure!(
            gate.is_none_or(|g| g.nz == nz
                && g.nx == nx
                && [&g.x0, &g.sum, &g.classes]
                    .into_iter()
                    .chain(&g.t)
                    .all(|s| s.len() == nz * nx)
                && g.t.len() == self.branches.len()),
            rejected!("the gate's sets were made for another head")
        );
        let conv = |c: &Conv, input: &Volume, store: Store, rows: Option<&[u64]>| {
            // SAFETY: every volume has the input's geometry (checked above), so tap offsets computed on
            // the input address the margin-padded interior of each; each call reads one buffer and
            // writes another (or the same voxel it read, for the in-place residual sum); the label and
            // logit buffers hold what `Head::run` checked; the gate's rows hold `nz * nx` masks.
            unsafe { convolve(isa, dims, c, input, store, rows) }
        };
        conv(
            &self.conv0,
            input,
            Store::Volume {
                out: x0_ptr,
                addend: None,
                relu: true,
            },
            gate.map(|g| &g.x0[..]),
        );
        let last = self.branches.len() - 1;
        for (b, (c1, c2)) in self.branches.iter().enumerate() {
            conv(
                c1,
                x0,
                Store::Volume {
                    out: t_ptr,
                    addend: None,
                    relu: true,
                },
                gate.map(|g| &g.t[b][..]),
            );
            let addend = if b == 0 { x0_ptr } else { sum_ptr };
            conv(
                c2,
                t,
                Store::Volume {
                    out: sum_ptr,
                    addend: Some(addend),
                    relu: b == last,
                },
                gate.map(|g| &g.sum[..]),
            );
        }
        conv(
            &self.classes,
            sum,
            Store::Classes {
                labels: Ptr(labels.as_mut_ptr()),
                logits: logits.map(|l| Ptr(l.as_mut_ptr())),
                // Only read (`Store::Classes`).
                hit: hit.map(|h| Ptr(h.as_ptr().cast_mut())),
                prior,
            },
            gate.map(|g| &g.classes[..]),
        );
        Ok(())
    }
}

/// One convolution over the whole volume, x rows spread over the rayon pool.
///
/// # Safety
/// `input` and the store's buffers have the geometry of `dims` (volumes: `Volume::zeros(_, dims)`;
/// labels `X*Y*Z` bytes, logits `classes` times as many floats); `gate`, when given, holds one row
/// mask per (x, z) (`[X][Z]`): only blocks with an active voxel are computed.
unsafe fn convolve(
    isa: Isa,
    dims: [usize; 3],
    conv: &Conv,
    input: &Volume,
    store: Store,
    gate: Option<&[u64]>,
) {
    let [_, nx, _] = dims;
    let taps = input.taps(conv.dilation);
    let job = RowJob {
        dims,
        isa,
        conv,
        input,
        taps: &taps,
        store,
        gate,
    };
    (0..nx).into_par_iter().for_each(|x| {
        // SAFETY: the caller's contract; `x < nx`, and x rows are disjoint between workers.
        unsafe { job.rows(x) }
    });
}

struct RowJob<'a> {
    dims: [usize; 3],
    isa: Isa,
    conv: &'a Conv,
    input: &'a Volume,
    taps: &'a [isize; TAPS],
    store: Store,
    /// Row masks `[X][Z]` of the voxels to compute ([`Sets`]); `None`: all.
    gate: Option<&'a [u64]>,
}

// SAFETY: shared read-only but for the store pointers, which each worker uses for its own x row.
unsafe impl Sync for RowJob<'_> {}

impl RowJob<'_> {
    /// All (z, y) outputs of one x row, with the kernel instantiated for the detected ISA.
    unsafe fn rows(&self, x: usize) {
        // SAFETY: `isa` was made by CPU detection (an `Isa` cannot be made otherwise), so the CPU runs the
        // kernel this dispatches to; the rest of the caller's contract carries over.
        unsafe {
            match self.isa.kind() {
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
        unsafe { self.rows_generic::<crate::native::simd::Avx512, 2>(x) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_avx2(&self, x: usize) {
        // SAFETY: this function enables exactly the features `S` is written for; the caller's contract
        // carries over.
        unsafe { self.rows_generic::<crate::native::simd::Avx2, 1>(x) }
    }

    #[inline(always)]
    unsafe fn rows_generic<S: Simd, const NV: usize>(&self, x: usize) {
        // SAFETY: `x < nx` (caller) and every block starts at an interior voxel `(z, x, y0)` with
        // `y0 < ny`; a block's `step <= BLOCK` lanes may run past `ny` only into the row's padding,
        // which the kernels read but never store to (they store `valid` lanes).
        unsafe {
            let [nz, _, ny] = self.dims;
            let step = NV * S::LANES;
            for z in 0..nz {
                let mask = self.gate.map(|g| g[x * nz + z]);
                if mask == Some(0) {
                    continue;
                }
                let mut y0 = 0;
                while y0 < ny {
                    let valid = (ny - y0).min(step);
                    if mask.is_some_and(|m| !any(m, y0, y0 + valid)) {
                        y0 += step;
                        continue;
                    }
                    match self.store {
                        Store::Volume { .. } => self.block8::<S, NV>(z, x, y0, valid),
                        // 20 accumulators per vector: one vector per block keeps them all in registers.
                        Store::Classes { .. } => {
                            let mut y1 = y0;
                            while y1 < y0 + valid {
                                let v = (y0 + valid - y1).min(S::LANES);
                                if mask.is_none_or(|m| any(m, y1, y1 + v)) {
                                    self.block_classes::<S>(z, x, y1, v);
                                }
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
        // SAFETY: `accumulate`'s contract; `labels` (and `hit`) hold `nx * ny * nz` bytes and `logits`
        // `C` times as many floats (`Head::run` checks them), and `first + l * nz` with `l < valid` is
        // voxel `(x, y0 + l, z)` of this worker's x row.
        unsafe {
            let base = self.input.at(0, z, x, y0);
            let acc = self.accumulate::<S, { crate::grid::NUM_CLASSES }, 1>(base);
            let Store::Classes {
                labels,
                logits,
                hit,
                prior,
            } = self.store
            else {
                return;
            };
            let [nz, nx, ny] = self.dims;
            // Output layout [X][Y][Z]: consecutive y are Z apart.
            let first = (x * ny + y0) * nz + z;
            if let Some(p) = prior {
                // Fused coarse heads: the prior differs per voxel, so the arg-max runs per lane.
                const NC: usize = crate::grid::NUM_CLASSES;
                let mut lanes = [[0.0f32; 16]; NC];
                for (c, a) in acc.iter().enumerate() {
                    S::store(lanes[c].as_mut_ptr(), a[0]);
                }
                let per_class = nx * ny * nz;
                for l in 0..valid {
                    let at = first + l * nz;
                    let mut classes = [0.0f32; NC];
                    for (v, lane) in classes.iter_mut().zip(&lanes) {
                        *v = lane[l];
                    }
                    p.add_to(x, y0 + l, z, &mut classes);
                    let from = usize::from(hit.is_some_and(|h| *h.0.add(at) != 0));
                    *labels.0.add(at) = super::arg_max_from(&classes, from);
                    if let Some(lg) = logits {
                        for (c, &v) in classes.iter().enumerate() {
                            *lg.0.add(c * per_class + at) = v;
                        }
                    }
                }
                return;
            }
            // The best non-empty class first; empty wins where it is at least as high (the first
            // maximum, as before) unless the voxel is hit.
            let mut best = acc[1][0];
            let mut index = S::splat(1.0);
            for (c, a) in acc.iter().enumerate().skip(2) {
                (best, index) = S::argmax_step(best, index, a[0], S::splat(c as f32));
            }
            let (mut idx, mut top, mut empty) = ([0.0f32; 16], [0.0f32; 16], [0.0f32; 16]);
            S::store(idx.as_mut_ptr(), index);
            S::store(top.as_mut_ptr(), best);
            S::store(empty.as_mut_ptr(), acc[0][0]);
            for l in 0..valid {
                let at = first + l * nz;
                let observed = hit.is_some_and(|h| *h.0.add(at) != 0);
                let label = if !observed && empty[l] >= top[l] {
                    0
                } else {
                    idx[l] as u8
                };
                *labels.0.add(at) = label;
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
mod tests {
    use crate::native::head::tests::check;
    use crate::native::head::HeadAlgo;
    use crate::native::simd::Isa;

    #[test]
    fn matches_reference_convolution_on_every_isa() {
        eprintln!("{}", crate::native::simd::coverage_line());
        let isas = Isa::available();
        // Row lengths below, at and above a block, with a ragged tail. Under Miri, where a head call
        // takes minutes, one x row of three z planes of 6 (a ragged portable 8-voxel block each): the
        // smallest grid found where some voxels come out empty, which the observed-voxel rule's check
        // needs; every x tap reads the zero margin there.
        let all: &[[usize; 3]] = &[[4, 5, 3], [8, 6, 37], [5, 3, 64], [3, 1, 6]];
        let dims = if cfg!(miri) { &all[3..] } else { all };
        for &dims in dims {
            for &isa in &isas {
                check(dims, isa, HeadAlgo::Direct, 1e-4);
            }
        }
    }
}
