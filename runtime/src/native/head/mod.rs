//! The 3D segmentation head (spec §2.3) on hand kernels, in one of two algorithms ([`HeadAlgo`]):
//! direct convolutions (`direct.rs`), or [`winograd`] transforms along y (half the multiplies).
//!
//! Why not ONNX Runtime: the head is 88% of the 1:1 compute, and its 8-channel 3x3x3 convolutions fit
//! neither of ORT's CPU paths (vol2col + SGEMM moves 27x the data; NCHWc wants 16-channel blocks).
//! BatchNorm is already folded into the weights by the exporter; ReLU, the residual sum and the final
//! arg-max are fused into the convolutions' stores, so the 20-class logits never exist unless asked for.

mod direct;
pub mod gate;
mod volume;
pub mod winograd;

use super::simd::{Isa, IsaKind};
use super::ConvWeights;
use crate::error::{bail, ensure, rejected, Result};
use volume::Volume;

/// Channels between the head's convolutions.
pub const PLANES: usize = 8;

/// Which algorithm computes the head's 8-channel convolutions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadAlgo {
    /// Direct convolution (`head/direct.rs`), the reference path.
    Direct,
    /// 1D Winograd F(4,3) along y ([`winograd`]): half the multiplies, slightly different rounding.
    Winograd,
}

impl HeadAlgo {
    pub const ALL: [HeadAlgo; 2] = [HeadAlgo::Direct, HeadAlgo::Winograd];

    pub fn name(self) -> &'static str {
        match self {
            HeadAlgo::Direct => "direct",
            HeadAlgo::Winograd => "winograd",
        }
    }

    /// What runs unless [`crate::engine::KernelOverrides::head`] says otherwise, from measurement (runtime/benches/kernels.rs, the
    /// two alternated in one process): on AVX2 (Zen 3) Winograd took 0.71-0.75x the direct head's time
    /// at 1:1 and 1:2 and tied at 1:8, so it runs at every scale. AVX-512 keeps its 16-lane direct
    /// kernel (Winograd runs as AVX2 there, not yet measured against it); portable code keeps direct
    /// too (not measured; the engine runs ORT alone on such CPUs anyway).
    pub fn default_for(isa: Isa) -> HeadAlgo {
        match isa.kind() {
            IsaKind::Avx2 => HeadAlgo::Winograd,
            IsaKind::Avx512 | IsaKind::Portable => HeadAlgo::Direct,
        }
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

/// A [`Prior`] the head's kernels read, its size checked by [`Head::run`].
#[derive(Clone, Copy)]
pub(super) struct PriorPtr {
    values: Ptr<f32>,
    factor: usize,
    /// `[X/f, Y/f, Z/f]`.
    dims: [usize; 3],
    classes: usize,
}

impl PriorPtr {
    /// Adds the prior of voxel `(x, y, z)` to its class scores.
    ///
    /// # Safety
    /// `(x, y, z)` lies in the grid [`Head::run`] checked this prior against.
    #[inline(always)]
    pub(super) unsafe fn add_to(&self, x: usize, y: usize, z: usize, classes: &mut [f32]) {
        let [_, py, pz] = self.dims;
        let f = self.factor;
        let at = (((x / f) * py + y / f) * pz + z / f) * self.classes;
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
    let mut best = from;
    for (c, &l) in classes.iter().enumerate().skip(from + 1) {
        if l > classes[best] {
            best = c;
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

/// The whole head with its weights, for one output grid `[Z][X][Y]`. [`Head::new`] checks that the
/// grid's voxels, logits and every working volume fit in memory sizes, so [`Head::run`] and the
/// kernels need no overflow checks.
pub struct Head {
    dims: [usize; 3],
    /// Voxels, `Z * X * Y` (checked; `voxels * classes` fits too).
    voxels: usize,
    classes: usize,
    isa: Isa,
    direct: direct::Direct,
    wino: winograd::Plan,
    algo: HeadAlgo,
    dilations: Vec<usize>,
    /// Coarse-to-fine gating ([`gate`]), applied when a call brings a [`Prior`].
    gate: Option<gate::GateRule>,
}

/// The head's working buffers (~4 x 83 MB at 1:1), kept between calls.
pub struct Scratch {
    input: Volume,
    bufs: Buffers,
    /// The last call's gate, when it was gated.
    gate: gate::Sets,
    gated: bool,
}

impl Scratch {
    /// The sets the last [`Head::run`] computed, when it was gated.
    pub fn last_gate(&self) -> Option<&gate::Sets> {
        self.gated.then_some(&self.gate)
    }
}

/// The volumes between the convolutions, in the layout of the algorithm they were made for.
enum Buffers {
    Direct(direct::Buffers),
    Winograd(winograd::Buffers),
}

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
            rejected!(
                "head: {} conv1, {} conv2 and {} dilations; expected one of each per branch",
                conv1.len(),
                conv2.len(),
                dilations.len()
            )
        );
        let nc = classes.shape.first().copied().unwrap_or(0);
        ensure!(
            nc == crate::grid::NUM_CLASSES,
            rejected!(
                "head predicts {nc} classes; the native kernels are built for {}",
                crate::grid::NUM_CLASSES
            )
        );
        let voxels = crate::native::alloc::product("head grid", &dims)?;
        crate::native::alloc::product("head logits", &[voxels, nc])?;
        // The direct head's volumes (the Winograd plan checks its own).
        Volume::sizes(PLANES, dims)?;
        Ok(Head {
            dims,
            voxels,
            classes: nc,
            isa,
            direct: direct::Direct::new(conv0, conv1, conv2, classes, dilations)?,
            wino: winograd::Plan::new(dims, conv0, conv1, conv2, classes, dilations)?,
            algo: HeadAlgo::default_for(isa),
            dilations: dilations.to_vec(),
            gate: None,
        })
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Which algorithm [`Head::run`] uses: [`HeadAlgo::default_for`] the ISA unless set with [`Head::with_algo`].
    pub fn algo(&self) -> HeadAlgo {
        self.algo
    }

    /// This head computing with `algo` (scratch made for the other algorithm is then refused).
    pub fn with_algo(mut self, algo: HeadAlgo) -> Head {
        self.algo = algo;
        self
    }

    /// This head gated by `rule` ([`gate`]) on calls that bring a [`Prior`], or never (`None`). A grid
    /// wider than [`gate::MAX_Y`] along y runs ungated.
    pub fn set_gate(&mut self, rule: Option<gate::GateRule>) {
        self.gate = rule.filter(|_| self.dims[2] <= gate::MAX_Y);
    }

    /// The gate [`Head::run`] applies with a prior.
    pub fn gate(&self) -> Option<gate::GateRule> {
        self.gate
    }

    /// The working buffers for [`Head::run`]; an error when memory cannot be had.
    pub fn scratch(&self) -> Result<Scratch> {
        let bufs = match self.algo {
            HeadAlgo::Direct => Buffers::Direct(direct::Direct::buffers(self.dims)?),
            HeadAlgo::Winograd => Buffers::Winograd(self.wino.buffers()?),
        };
        Ok(Scratch {
            input: Volume::zeros(1, self.dims)?,
            bufs,
            gate: gate::Sets::default(),
            gated: false,
        })
    }

    /// Runs the head on one `[Z][X][Y]` map: labels `[X][Y][Z]`, and logits `[C][X][Y][Z]` when given.
    /// With `hit` (`[X][Y][Z]`, from [`crate::observed::hit_mask_into`]) a voxel marked there takes its
    /// best non-empty class: the observed-voxel rule, fused into the arg-max. A `prior` is added to
    /// the logits first; with a prior and [`Head::set_gate`], only the gate's voxels are computed and
    /// the others are empty (logits 0 for empty, [`gate::SKIPPED_LOGIT`] for the other classes).
    pub fn run(
        &self,
        map: &[f32],
        scratch: &mut Scratch,
        labels: &mut [u8],
        logits: Option<&mut [f32]>,
        hit: Option<&[u8]>,
        prior: Option<Prior<'_>>,
    ) -> Result<()> {
        let [z, x, y] = self.dims;
        let n = self.voxels;
        ensure!(
            map.len() == n && labels.len() == n,
            rejected!(
                "head input holds {} values and the label buffer {}, expected {n} ({z}x{x}x{y})",
                map.len(),
                labels.len()
            )
        );
        ensure!(
            hit.is_none_or(|h| h.len() == n),
            rejected!(
                "the hit mask holds {} voxels, expected {n} ({x}x{y}x{z})",
                hit.map_or(0, <[u8]>::len)
            )
        );
        if let Some(l) = &logits {
            ensure!(
                l.len() == n * self.classes,
                rejected!(
                    "logits buffer holds {} values, expected {}",
                    l.len(),
                    n * self.classes
                )
            );
        }
        ensure!(
            scratch.input.dims == self.dims && scratch.input.c == 1,
            rejected!("scratch buffers were made for another head")
        );
        let gate_seed = match (self.gate, &prior) {
            (Some(rule), Some(p)) if p.factor >= 1 && x % p.factor == 0 => {
                Some((rule, p.values, p.factor))
            }
            _ => None,
        };
        let prior = match prior {
            None => None,
            Some(p) => {
                let f = p.factor;
                ensure!(
                    f >= 1 && x % f == 0 && y % f == 0 && z % f == 0,
                    rejected!("a prior at 1:{f} of the head's {x}x{y}x{z} grid does not divide it")
                );
                let dims = [x / f, y / f, z / f];
                ensure!(
                    p.values.len() == self.classes * dims.iter().product::<usize>(),
                    rejected!(
                        "the prior holds {} values, expected {} classes of {dims:?}",
                        p.values.len(),
                        self.classes
                    )
                );
                Some(PriorPtr {
                    // Only read.
                    values: Ptr(p.values.as_ptr().cast_mut()),
                    factor: f,
                    dims,
                    classes: self.classes,
                })
            }
        };
        scratch.input.fill_channel0(map);
        // The prior's size was checked above, so the seed reads it in bounds.
        scratch.gated = false;
        if let Some((rule, values, factor)) = gate_seed {
            let seed = gate::seed(self.dims, values, factor, self.classes, hit, rule.threshold);
            scratch
                .gate
                .build(&seed, self.dims, rule, &self.dilations, self.algo);
            scratch.gated = true;
        }
        let sets = scratch.gated.then_some(&scratch.gate);
        let mut logits = logits;
        match (&mut scratch.bufs, self.algo) {
            (Buffers::Direct(b), HeadAlgo::Direct) => self.direct.run(
                self.isa,
                &scratch.input,
                b,
                labels,
                logits.as_deref_mut(),
                hit,
                prior,
                sets,
            )?,
            (Buffers::Winograd(b), HeadAlgo::Winograd) => self.wino.run(
                self.isa,
                &scratch.input,
                b,
                labels,
                logits.as_deref_mut(),
                hit,
                prior,
                sets,
            )?,
            _ => bail!(rejected!(
                "scratch buffers were made for the other head algorithm"
            )),
        }
        if let Some(sets) = sets {
            gate::clear_skipped(sets, self.dims, labels, logits);
        }
        Ok(())
    }
}

#[cfg(test)]
/// The reference both algorithms are checked against.
pub(crate) mod tests {
    use super::*;
    use crate::native::ConvWeights;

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
        let mut scratch = head.scratch().unwrap();
        let mut labels = vec![0u8; n];
        let mut logits = vec![0.0f32; 20 * n];
        // Twice: the second call reuses the scratch and must not see the first call's values.
        for _ in 0..2 {
            head.run(
                &map,
                &mut scratch,
                &mut labels,
                Some(&mut logits),
                None,
                None,
            )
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
        // The observed-voxel rule: a hit voxel takes its first best non-empty class, the others keep
        // their labels.
        // Every third voxel, and every other one of those the head called empty (the others stay empty).
        let mut empties = 0;
        let hit: Vec<u8> = (0..n)
            .map(|i| {
                let empty = labels[i] == 0;
                empties += usize::from(empty);
                u8::from(i % 3 == 0 || (empty && empties % 2 == 1))
            })
            .collect();
        let mut observed = vec![0u8; n];
        head.run(&map, &mut scratch, &mut observed, None, Some(&hit), None)
            .unwrap();
        let mut relabelled = 0;
        for at in 0..n {
            if hit[at] == 0 {
                assert_eq!(observed[at], labels[at], "a voxel not hit changed at {at}");
                continue;
            }
            let score = |c: usize| logits[c * n + at];
            let best = (2..20).fold(1, |b, c| if score(c) > score(b) { c } else { b });
            assert_eq!(observed[at] as usize, best, "hit voxel {at}");
            relabelled += usize::from(labels[at] == 0);
        }
        assert!(
            relabelled > 0,
            "no hit voxel was empty: the rule went untested"
        );
        // A prior (fused coarse heads) is added to every voxel it covers, before the arg-max and in
        // the logits written; at 1:2 where the grid allows.
        let f = if dims.iter().all(|d| d % 2 == 0) {
            2
        } else {
            1
        };
        let (pz, px, py) = (nz / f, nx / f, ny / f);
        let pn = pz * px * py;
        let values: Vec<f32> = (0..20 * pn)
            .map(|i| ((i * 4099 % 17) as f32 - 8.0) / 3.0)
            .collect();
        let prior = Prior {
            values: &values,
            factor: f,
        };
        let (mut plabels, mut plogits) = (vec![0u8; n], vec![0.0f32; 20 * n]);
        head.run(
            &map,
            &mut scratch,
            &mut plabels,
            Some(&mut plogits),
            Some(&hit),
            Some(prior),
        )
        .unwrap();
        let mut moved = 0;
        for x in 0..nx {
            for y in 0..ny {
                for z in 0..nz {
                    let at = (x * ny + y) * nz + z;
                    let p_at = ((x / f) * py + y / f) * pz + z / f;
                    let want: Vec<f32> = (0..20)
                        .map(|c| logits[c * n + at] + values[p_at * 20 + c])
                        .collect();
                    for (c, w) in want.iter().enumerate() {
                        assert_eq!(
                            plogits[c * n + at],
                            *w,
                            "prior not added at {at}, class {c}"
                        );
                    }
                    let from = usize::from(hit[at] != 0);
                    assert_eq!(plabels[at], arg_max_from(&want, from), "voxel {at}");
                    moved += usize::from(plabels[at] != observed[at]);
                }
            }
        }
        assert!(
            moved > 0,
            "the prior changed no label: the test tests nothing"
        );
        (worst, labels, logits)
    }
}
