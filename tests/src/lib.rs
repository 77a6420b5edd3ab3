//! Shared helpers for the end-to-end tests (`tests/tests/`) and the golden examples (`tests/examples/`):
//! models with non-trivial weights, tch reference outputs and the golden comparison.

use anyhow::{ensure, Context, Result};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_trainer::bench::random_occupancy;
use lmsc_trainer::model::{ModelConfig, Net, Variant};
use lmsc_trainer::train::evaluate::trained_scales;
use lmsc_trainer::train::loss::{class_weight_tensor, total_loss, Lovasz};
use lmsc_trainer::train::optim::Adam;
use ndarray::{Array4, Array5, ArrayView4, ArrayView5, Axis};
use tch::{Device, Kind, Tensor};

/// The golden tolerance: `max |diff| <= 1e-4 * (1 + max |logit|)`.
pub const REL_TOL: f64 = 1e-4;
/// Minimum fraction of voxels whose arg-max class must agree.
pub const MIN_AGREEMENT: f64 = 0.9999;

/// A freshly initialised network (reference initialisation), seeded.
pub fn random_net(grid: GridDims, variant: Variant, seed: i64) -> Result<Net> {
    tch::manual_seed(seed);
    Net::new(
        ModelConfig {
            grid,
            num_classes: 20,
            variant,
        },
        Device::Cpu,
    )
}

/// A few Adam steps (lr 1e-2) on random occupancy and random labels with BatchNorm in training mode, so
/// weights move away from their initialisation and running statistics are no longer 0 / 1.
pub fn briefly_train(net: &Net, steps: usize, batch: usize, seed: i64) -> Result<()> {
    let grid = net.config.grid;
    let scales = trained_scales(net.config.variant);
    let weights = class_weight_tensor(net.config.num_classes, Device::Cpu)?;
    let mut adam = Adam::new(net.trainable_named(), 1e-2);
    for step in 0..steps {
        let x = random_occupancy(batch, grid, 0.05, seed + step as i64);
        let targets = scales
            .iter()
            .map(|s| {
                let d = grid.at(*s)?;
                Ok(Tensor::randint(
                    net.config.num_classes as i64,
                    [batch as i64, d.x as i64, d.y as i64, d.z as i64],
                    (Kind::Int64, Device::Cpu),
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let outs = net.forward(&x, &scales, true)?;
        let (loss, _) = total_loss(&outs, &targets, &weights, Lovasz::OFF)?;
        adam.zero_grad();
        loss.backward();
        adam.step();
    }
    Ok(())
}

/// Occupancy in both forms: float for tch, u8 for the runtime (~`fraction` occupied, seeded).
pub fn occupancy(
    batch: usize,
    grid: GridDims,
    fraction: f64,
    seed: i64,
) -> Result<(Tensor, Array4<u8>)> {
    let x = random_occupancy(batch, grid, fraction, seed);
    let bytes = Vec::<u8>::try_from(&x.to_kind(Kind::Uint8).flatten(0, -1))?;
    let arr = Array4::from_shape_vec((batch, grid.x, grid.y, grid.z), bytes)?;
    Ok((x, arr))
}

pub fn to_array5(t: &Tensor) -> Result<Array5<f32>> {
    let s: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
    ensure!(s.len() == 5, "expected a rank-5 tensor, got shape {s:?}");
    let v = Vec::<f32>::try_from(&t.to_kind(Kind::Float).contiguous().flatten(0, -1))?;
    Ok(Array5::from_shape_vec((s[0], s[1], s[2], s[3], s[4]), v)?)
}

/// tch eval-mode logits `[N, K, X/s, Y/s, Z/s]` (file layout).
pub fn tch_logits(net: &Net, x: &Tensor, scale: Scale) -> Result<Array5<f32>> {
    let out = tch::no_grad(|| net.forward(x, &[scale], false))?;
    to_array5(out.first().context("no output")?)
}

/// How closely two logits tensors agree.
#[derive(Clone, Copy, Debug)]
pub struct Agreement {
    pub max_abs_diff: f64,
    pub max_abs_logit: f64,
    /// Fraction of voxels with the same arg-max class.
    pub argmax: f64,
}

impl Agreement {
    pub fn of(reference: ArrayView5<'_, f32>, other: ArrayView5<'_, f32>) -> Result<Agreement> {
        ensure!(
            reference.shape() == other.shape(),
            "logits shapes differ: {:?} vs {:?}",
            reference.shape(),
            other.shape()
        );
        let mut max_abs_diff = 0f64;
        let mut max_abs_logit = 0f64;
        for (a, b) in reference.iter().zip(other.iter()) {
            max_abs_diff = max_abs_diff.max((*a as f64 - *b as f64).abs());
            max_abs_logit = max_abs_logit.max((*a as f64).abs());
        }
        let ra = argmax_classes(reference);
        let oa = argmax_classes(other);
        let same = ra.iter().zip(oa.iter()).filter(|(a, b)| a == b).count();
        Ok(Agreement {
            max_abs_diff,
            max_abs_logit,
            argmax: same as f64 / ra.len().max(1) as f64,
        })
    }

    pub fn tolerance(&self) -> f64 {
        REL_TOL * (1.0 + self.max_abs_logit)
    }

    pub fn passes(&self) -> bool {
        self.max_abs_diff <= self.tolerance() && self.argmax >= MIN_AGREEMENT
    }
}

impl std::fmt::Display for Agreement {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "max |diff| {:.3e} (tolerance {:.3e}, max |logit| {:.3}), arg-max agreement {:.5}%",
            self.max_abs_diff,
            self.tolerance(),
            self.max_abs_logit,
            100.0 * self.argmax
        )
    }
}

/// [`argmax_classes`] under the observed-voxel rule (the engine's default labels): a voxel with a
/// return of `occupancy` `[N, X, Y, Z]` in its block takes its best non-empty class.
pub fn observed_classes(logits: ArrayView5<'_, f32>, occupancy: ArrayView4<'_, u8>) -> Array4<u8> {
    let mut labels = argmax_classes(logits.view());
    lmsc_runtime::observed::relabel_observed_batch(labels.view_mut(), logits, occupancy)
        .expect("logits, labels and occupancy of one batch");
    labels
}

/// Arg-max over the class axis (first index on ties, like torch and the graphs' ArgMax).
pub fn argmax_classes(logits: ArrayView5<'_, f32>) -> Array4<u8> {
    logits.map_axis(Axis(1), |v| {
        let mut best = 0usize;
        for (i, &x) in v.iter().enumerate() {
            if x > v[best] {
                best = i;
            }
        }
        best as u8
    })
}
