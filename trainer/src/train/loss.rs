//! The reference loss: per scale a class-weighted cross-entropy (ignore 255, weighted mean over the
//! batch's valid voxels); the total is the mean over the trained scales.

use anyhow::{ensure, Result};
use lmsc_runtime::grid::IGNORE_LABEL;
use lmsc_runtime::labels::VOXEL_COUNTS;
use tch::{Device, Kind, Reduction, Tensor};

/// `1 / ln(count + 0.001)` in float64, as the reference computes them (nearly flat: 0.045 to 0.086).
pub fn class_weights() -> [f64; 20] {
    VOXEL_COUNTS.map(|c| 1.0 / (c + 0.001).ln())
}

pub fn class_weight_tensor(num_classes: usize, device: Device) -> Result<Tensor> {
    ensure!(
        num_classes == VOXEL_COUNTS.len(),
        "class weights are defined for {} classes, the model has {num_classes}",
        VOXEL_COUNTS.len()
    );
    Ok(Tensor::from_slice(&class_weights())
        .to_kind(Kind::Float)
        .to_device(device))
}

/// Weighted cross-entropy of logits `[B, K, ...]` against int64 targets `[B, ...]`.
pub fn scale_loss(logits: &Tensor, target: &Tensor, weights: &Tensor) -> Tensor {
    logits.cross_entropy_loss(
        target,
        Some(weights),
        Reduction::Mean,
        IGNORE_LABEL as i64,
        0.0,
    )
}

/// Mean of the per-scale losses; also returns each scale's value for logging.
pub fn total_loss(
    logits: &[Tensor],
    targets: &[Tensor],
    weights: &Tensor,
) -> Result<(Tensor, Vec<f64>)> {
    ensure!(
        !logits.is_empty() && logits.len() == targets.len(),
        "one target per output scale"
    );
    let parts: Vec<Tensor> = logits
        .iter()
        .zip(targets)
        .map(|(l, t)| scale_loss(l, t, weights))
        .collect();
    let values = parts.iter().map(|p| p.double_value(&[])).collect();
    let total = Tensor::stack(&parts, 0).mean(Kind::Float);
    Ok((total, values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_match_the_reference_table() {
        let w = class_weights();
        assert!((w[0] - 0.044617).abs() < 1e-6);
        assert!((w[2] - 0.085200).abs() < 1e-6);
        assert!((w[15] - 0.052964).abs() < 1e-6);
    }

    #[test]
    fn loss_equals_a_hand_computed_weighted_mean() {
        // 2 classes are enough to check the formula; pad the weights to 20 classes.
        let k = 20;
        let w = class_weight_tensor(k, Device::Cpu).unwrap();
        let logits = Tensor::randn([1, k as i64, 3], (Kind::Float, Device::Cpu));
        let target = Tensor::from_slice(&[0i64, 5, 255]).view([1, 3]);
        let got = scale_loss(&logits, &target, &w).double_value(&[]);
        let lp: Vec<Vec<f64>> = (0..3)
            .map(|n| {
                let col: Vec<f64> = (0..k)
                    .map(|c| logits.double_value(&[0, c as i64, n]))
                    .collect();
                let m = col.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let lse = m + col.iter().map(|v| (v - m).exp()).sum::<f64>().ln();
                col.iter().map(|v| v - lse).collect()
            })
            .collect();
        let cw = class_weights();
        // Voxel 2 is ignored: weighted mean over voxels 0 and 1 only.
        let want = (cw[0] * -lp[0][0] + cw[5] * -lp[1][5]) / (cw[0] + cw[5]);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        let (total, parts) = total_loss(
            &[logits.shallow_clone(), logits],
            &[target.shallow_clone(), target],
            &w,
        )
        .unwrap();
        assert!((total.double_value(&[]) - want).abs() < 1e-5 && parts.len() == 2);
    }
}
