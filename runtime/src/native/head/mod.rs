//! The 3D segmentation head (spec §2.3) on hand kernels, in one of two algorithms ([`HeadAlgo`]):
//! direct convolutions (`direct.rs`), or [`winograd`] transforms along y (half the multiplies).
//!
//! Why not ONNX Runtime: the head is 88% of the 1:1 compute, and its 8-channel 3x3x3 convolutions fit
//! neither of ORT's CPU paths (vol2col + SGEMM moves 27x the data; NCHWc wants 16-channel blocks).
//! BatchNorm is already folded into the weights by the exporter; ReLU, the residual sum and the final
//! arg-max are fused into the convolutions' stores, so the 20-class logits never exist unless asked for.

mod direct;
pub mod gate;
#[cfg(test)]
mod lean_tests;
mod store;
#[cfg(test)]
pub(crate) mod tests;
mod volume;
pub mod winograd;

use super::simd::{Isa, IsaKind};
use super::ConvWeights;
use crate::error::{bail, ensure, rejected, Result};
use gate::occupied_classes_last;
use std::time::{Duration, Instant};
pub use store::Prior;
use store::{arg_max_from, PriorPtr, Ptr, Store};
use volume::Volume;

/// Channels between the head's convolutions.
pub const PLANES: usize = 8;

/// Which algorithm computes the head's 8-channel convolutions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadAlgo {
    /// Direct convolution (`head/direct.rs`), the reference path.
    Direct,
    /// Winograd F(4,3) along y times F(2,3) along x ([`winograd`]): a third of the multiplies,
    /// slightly different rounding.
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
    /// two alternated in one process): on AVX2 (Zen 3, 2026-12-25) Winograd took 0.60-0.62x the direct
    /// head's time at 1:1, 0.56-0.58x at 1:2 and 0.78-0.82x at 1:8, so it runs at every scale. AVX-512
    /// keeps its 16-lane direct kernel (Winograd runs as AVX2 there, not yet measured against it,
    /// although a third of the multiplies may now win there too); portable code keeps direct
    /// too (not measured; the engine runs ORT alone on such CPUs anyway).
    pub fn default_for(isa: Isa) -> HeadAlgo {
        match isa.kind() {
            IsaKind::Avx2 => HeadAlgo::Winograd,
            IsaKind::Avx512 | IsaKind::Portable => HeadAlgo::Direct,
        }
    }
}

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
    /// How long the last call took to build `gate`.
    gate_time: Duration,
}

impl Scratch {
    /// The sets the last [`Head::run`] computed, when it was gated.
    pub fn last_gate(&self) -> Option<&gate::Sets> {
        self.gated.then_some(&self.gate)
    }

    /// How long the last [`Head::run`] spent building its gate (zero when ungated).
    pub fn last_gate_time(&self) -> Duration {
        self.gate_time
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
            gate_time: Duration::ZERO,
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
        self.run_with(map, scratch, labels, logits, hit, prior, None)
    }

    /// As [`Head::run`] without a prior, gated (after [`Head::set_gate`]) by `coarse` and `hit`: a
    /// fused coarse head under the coarser one's output ([`crate::native::fusion`]). Its logits are
    /// then the ungated head's on the gate's set and `0` / [`gate::SKIPPED_LOGIT`] elsewhere.
    pub fn run_seeded(
        &self,
        map: &[f32],
        scratch: &mut Scratch,
        labels: &mut [u8],
        logits: Option<&mut [f32]>,
        hit: Option<&[u8]>,
        coarse: gate::Coarse<'_>,
    ) -> Result<()> {
        self.run_with(map, scratch, labels, logits, hit, None, Some(coarse))
    }

    #[allow(clippy::too_many_arguments)]
    fn run_with(
        &self,
        map: &[f32],
        scratch: &mut Scratch,
        labels: &mut [u8],
        logits: Option<&mut [f32]>,
        hit: Option<&[u8]>,
        prior: Option<Prior<'_>>,
        coarse: Option<gate::Coarse<'_>>,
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
        if let Some(c) = &coarse {
            let f = c.factor;
            ensure!(
                f >= 1 && x % f == 0 && y % f == 0 && z % f == 0,
                rejected!("a gate at 1:{f} of the head's {x}x{y}x{z} grid does not divide it")
            );
            ensure!(
                c.occupied.len() == (x / f) * (y / f) * (z / f),
                rejected!(
                    "the gate's coarse mask holds {} voxels, expected {}",
                    c.occupied.len(),
                    (x / f) * (y / f) * (z / f)
                )
            );
        }
        let mut gate_time = Duration::ZERO;
        // The gate seeds from the prior when no coarser mask is given.
        let from_prior;
        let mut coarse = coarse;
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
                if let (Some(rule), None) = (self.gate, &coarse) {
                    let t = Instant::now();
                    from_prior = occupied_classes_last(p.values, self.classes, rule.threshold);
                    gate_time += t.elapsed();
                    coarse = Some(gate::Coarse {
                        occupied: &from_prior,
                        factor: f,
                    });
                }
                Some(PriorPtr {
                    // Only read.
                    values: Ptr(p.values.as_ptr().cast_mut()),
                    factor: f,
                    shift: f.is_power_of_two().then(|| f.trailing_zeros()),
                    dims,
                    classes: self.classes,
                })
            }
        };
        scratch.input.fill_channel0(map);
        scratch.gated = false;
        scratch.gate_time = Duration::ZERO;
        if let (Some(rule), Some(c)) = (self.gate, coarse) {
            let t = Instant::now();
            let seed = gate::seed(self.dims, c, hit, rule.margin);
            scratch
                .gate
                .build(&seed, self.dims, rule, &self.dilations, self.algo);
            scratch.gated = true;
            scratch.gate_time = gate_time + t.elapsed();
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
