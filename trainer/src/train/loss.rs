//! The reference loss: per scale a class-weighted cross-entropy (ignore 255, weighted mean over the
//! batch's valid voxels); the total is the mean over the trained scales. Optionally, per scale, a
//! Lovász-softmax term beside it ([`lovasz_softmax`]).

use anyhow::{ensure, Result};
use lmsc_runtime::grid::IGNORE_LABEL;
use lmsc_runtime::labels::VOXEL_COUNTS;
use serde::{Deserialize, Serialize};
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

/// How the per-class loss weights are chosen.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum ClassWeighting {
    /// The reference: `1 / ln(count)` of SemanticKITTI's voxel counts (0.045 to 0.086, nearly flat).
    #[default]
    Reference,
    /// ENet's `1 / ln(1.02 + p_c)` of the training frames' own class shares `p_c` (empty ~1.4, rare
    /// classes up to ~50): ground truth built from few scans is ~97% empty, and flat weights then
    /// teach the network to predict little.
    Enet,
    /// The square root of [`ClassWeighting::Enet`]: halfway, in log terms.
    EnetSqrt,
    /// Empty against occupied as the reference weighs them; among the occupied classes, ENet's
    /// `1 / ln(1.02 + q_c)` of each class's share `q_c` of the labelled voxels. The other weightings are
    /// all nearly flat among the occupied classes (every class is < 3% of few-scan ground truth), so
    /// they balance occupancy, not semantics.
    Semantic,
}

/// Weights from class voxel counts (valid voxels only), scaled so empty weighs 1.
pub fn weights_from_counts(counts: &[u64; 20], w: ClassWeighting) -> [f64; 20] {
    let total = counts.iter().sum::<u64>().max(1) as f64;
    let enet = counts.map(|c| 1.0 / (1.02 + c as f64 / total).ln());
    let raw = match w {
        ClassWeighting::Reference => class_weights(),
        ClassWeighting::Enet => enet,
        ClassWeighting::EnetSqrt => enet.map(f64::sqrt),
        ClassWeighting::Semantic => return semantic_weights(counts),
    };
    raw.map(|x| x / raw[0])
}

/// [`ClassWeighting::Semantic`]: empty weighs 1, the occupied classes `s / ln(1.02 + q_c)` with `s` set
/// so that their labelled-voxel-weighted mean equals the reference's (the reference's empty-vs-occupied
/// balance, which decides completion IoU, is kept).
fn semantic_weights(counts: &[u64; 20]) -> [f64; 20] {
    let reference = class_weights().map(|x| x / class_weights()[0]);
    let occupied = counts[1..].iter().sum::<u64>().max(1) as f64;
    let q = |c: usize| counts[c] as f64 / occupied;
    let raw: Vec<f64> = (1..20).map(|c| 1.0 / (1.02 + q(c)).ln()).collect();
    let want: f64 = (1..20).map(|c| q(c) * reference[c]).sum();
    let have: f64 = (1..20).map(|c| q(c) * raw[c - 1]).sum();
    let s = if have > 0.0 { want / have } else { 1.0 };
    let mut w = [1.0; 20];
    for (wc, r) in w[1..].iter_mut().zip(&raw) {
        *wc = s * r;
    }
    w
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

/// Which classes the Lovász-softmax term averages over.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LovaszClasses {
    /// Every class, empty included.
    #[default]
    All,
    /// The 19 semantic classes only, the ones mIoU averages: empty's own Jaccard term, which
    /// rewards calling more voxels occupied to cover its huge class, is left out.
    Semantic,
}

impl LovaszClasses {
    fn first(self) -> i64 {
        match self {
            LovaszClasses::All => 0,
            LovaszClasses::Semantic => 1,
        }
    }
}

/// The Lovász-softmax term of a loss: its weight (0 = off) and its classes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Lovasz {
    pub weight: f64,
    pub classes: LovaszClasses,
}

impl Lovasz {
    /// No Lovász term: the reference loss.
    pub const OFF: Lovasz = Lovasz {
        weight: 0.0,
        classes: LovaszClasses::All,
    };
}

/// Lovász-softmax (Berman, Rannen Triki and Blaschko, CVPR 2018) of logits `[B, K, ...]` against int64
/// targets `[B, ...]`: per class of `classes` present in the batch, the Lovász extension of its Jaccard
/// loss at the voxels' errors `|[t = c] - p_c|`, averaged over those classes; 255 is ignored. It is a
/// convex surrogate of `1 - IoU_c` (exact on hard predictions), so it scores what the benchmark scores,
/// every class alike, where the cross-entropy rewards accuracy and so the large classes.
pub fn lovasz_softmax(logits: &Tensor, target: &Tensor, classes: LovaszClasses) -> Result<Tensor> {
    let k = logits.size()[1];
    let probs = logits
        .f_softmax(1, Kind::Float)?
        .f_movedim([1i64], [-1i64])?
        .f_reshape([-1, k])?;
    let t = target.f_reshape([-1])?;
    let keep = t.f_ne(IGNORE_LABEL as i64)?.f_nonzero()?.f_squeeze_dim(1)?;
    let (probs, t) = (probs.f_index_select(0, &keep)?, t.f_index_select(0, &keep)?);
    let mut parts = Vec::new();
    for c in classes.first()..k {
        let fg = t.f_eq(c)?.to_kind(Kind::Float);
        if fg.f_sum(Kind::Float)?.double_value(&[]) == 0.0 {
            continue;
        }
        let errors = (&fg - probs.f_select(1, c)?).f_abs()?;
        let (sorted, order) = errors.f_sort(0, true)?;
        let grad = lovasz_grad(&fg.f_index_select(0, &order)?)?;
        parts.push(sorted.f_dot(&grad)?);
    }
    Ok(match parts.is_empty() {
        // Nothing labelled: no term, but keep the graph so backward still runs.
        true => logits.f_sum(Kind::Float)? * 0.0,
        false => Tensor::stack(&parts, 0).f_mean(Kind::Float)?,
    })
}

/// The Lovász extension's weights for ground truth sorted by decreasing error: the increments of the
/// Jaccard loss as the sorted voxels are added to the mispredicted set one by one.
fn lovasz_grad(fg_sorted: &Tensor) -> Result<Tensor> {
    let gts = fg_sorted.f_sum(Kind::Float)?;
    let intersection = &gts - fg_sorted.f_cumsum(0, Kind::Float)?;
    let union = &gts + (fg_sorted.f_ones_like()? - fg_sorted).f_cumsum(0, Kind::Float)?;
    let jaccard = intersection.f_div(&union)?.f_neg()? + 1.0;
    let n = jaccard.size()[0];
    if n < 2 {
        return Ok(jaccard);
    }
    let steps = jaccard.f_narrow(0, 1, n - 1)? - jaccard.f_narrow(0, 0, n - 1)?;
    Ok(Tensor::f_cat(&[jaccard.f_narrow(0, 0, 1)?, steps], 0)?)
}

/// Mean of the per-scale losses (each the weighted cross-entropy, plus the Lovász-softmax times
/// its weight when positive); also returns each scale's value for logging.
pub fn total_loss(
    logits: &[Tensor],
    targets: &[Tensor],
    weights: &Tensor,
    lovasz: Lovasz,
) -> Result<(Tensor, Vec<f64>)> {
    ensure!(
        !logits.is_empty() && logits.len() == targets.len(),
        "one target per output scale"
    );
    let parts: Vec<Tensor> = logits
        .iter()
        .zip(targets)
        .map(|(l, t)| -> Result<Tensor> {
            let ce = scale_loss(l, t, weights);
            Ok(match lovasz.weight > 0.0 {
                true => ce + lovasz_softmax(l, t, lovasz.classes)? * lovasz.weight,
                false => ce,
            })
        })
        .collect::<Result<_>>()?;
    let values = parts.iter().map(|p| p.double_value(&[])).collect();
    let total = Tensor::stack(&parts, 0).mean(Kind::Float);
    Ok((total, values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enet_weights_lift_rare_classes() {
        let mut counts = [0u64; 20];
        counts[0] = 975_000;
        counts[9] = 20_000;
        counts[1] = 5_000;
        let w = weights_from_counts(&counts, ClassWeighting::Enet);
        assert_eq!(w[0], 1.0);
        assert!(w[1] > w[9] && w[9] > 10.0, "{w:?}");
        // An absent class gets the largest weight, 1 / ln(1.02), relative to empty.
        assert!((w[5] - (1.02f64 + 0.975).ln() / 1.02f64.ln()).abs() < 1e-9);
        let s = weights_from_counts(&counts, ClassWeighting::EnetSqrt);
        assert!((s[1] - w[1].sqrt()).abs() < 1e-9);
        // Semantic: car (5 x rarer than road among occupied voxels) outweighs road, and the occupied
        // classes' mean weight is the reference's.
        let m = weights_from_counts(&counts, ClassWeighting::Semantic);
        assert_eq!(m[0], 1.0);
        assert!(m[1] > 2.0 * m[9] && m[5] > m[1], "{m:?}");
        let refw = class_weights().map(|x| x / class_weights()[0]);
        let mean = |w: &[f64; 20]| (counts[1] as f64 * w[1] + counts[9] as f64 * w[9]) / 25_000.0;
        assert!((mean(&m) - mean(&refw)).abs() < 1e-9);
        let r = weights_from_counts(&counts, ClassWeighting::Reference);
        assert!((r[2] / r[0] - 0.085200 / 0.044617).abs() < 1e-4);
    }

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
            Lovasz::OFF,
        )
        .unwrap();
        assert!((total.double_value(&[]) - want).abs() < 1e-5 && parts.len() == 2);
    }

    /// On hard predictions the Lovász extension is the Jaccard loss itself: the mean over the
    /// classes present of `1 - IoU_c`.
    #[test]
    fn lovasz_on_hard_predictions_is_one_minus_the_mean_iou_of_present_classes() {
        let (k, n) = (20i64, 64usize);
        let mut seed = 7u64;
        let mut draw = |m: u64| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) % m
        };
        let target: Vec<i64> = (0..n)
            .map(|i| match i % 9 {
                8 => 255,
                _ => [0, 1, 9, 15][draw(4) as usize],
            })
            .collect();
        let pred: Vec<i64> = target
            .iter()
            .map(|&t| match draw(3) {
                0 => [0, 1, 9, 11][draw(4) as usize],
                _ if t == 255 => 3,
                _ => t,
            })
            .collect();
        let mut logits = vec![-30f32; k as usize * n];
        for (i, &p) in pred.iter().enumerate() {
            logits[p as usize * n + i] = 30.0;
        }
        let logits = Tensor::from_slice(&logits).view([1, k, n as i64]);
        let t = Tensor::from_slice(&target).view([1, n as i64]);
        let lovasz = |classes| {
            lovasz_softmax(&logits, &t, classes)
                .unwrap()
                .double_value(&[])
        };
        let mut ious = Vec::new();
        for c in 0..k {
            let (mut tp, mut fp, mut fneg) = (0, 0, 0);
            for (&tc, &pc) in target.iter().zip(&pred) {
                if tc == 255 {
                    continue;
                }
                match (tc == c, pc == c) {
                    (true, true) => tp += 1,
                    (false, true) => fp += 1,
                    (true, false) => fneg += 1,
                    _ => {}
                }
            }
            if tp + fneg > 0 {
                ious.push((c, tp as f64 / (tp + fp + fneg) as f64));
            }
        }
        let jaccard = |from: i64| {
            let kept: Vec<f64> = ious.iter().filter(|p| p.0 >= from).map(|p| p.1).collect();
            1.0 - kept.iter().sum::<f64>() / kept.len() as f64
        };
        let (got, want) = (lovasz(LovaszClasses::All), jaccard(0));
        assert!(
            ious.len() == 4 && (got - want).abs() < 1e-5,
            "{got} vs {want} ({ious:?})"
        );
        // Semantic: empty's term left out, so the mean over the three others.
        let (got, want) = (lovasz(LovaszClasses::Semantic), jaccard(1));
        assert!(
            (got - want).abs() < 1e-5 && (want - jaccard(0)).abs() > 1e-3,
            "{got} vs {want}"
        );
        // A perfect prediction costs nothing, and soft logits carry a gradient.
        let mut perfect = vec![-30f32; k as usize * n];
        for (i, &t) in target.iter().enumerate() {
            perfect[(if t == 255 { 0 } else { t }) as usize * n + i] = 30.0;
        }
        let perfect = Tensor::from_slice(&perfect).view([1, k, n as i64]);
        assert!(
            lovasz_softmax(&perfect, &t, LovaszClasses::All)
                .unwrap()
                .double_value(&[])
                < 1e-6
        );
        let soft =
            Tensor::randn([1, k, n as i64], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        lovasz_softmax(&soft, &t, LovaszClasses::Semantic)
            .unwrap()
            .backward();
        assert!(soft.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
        // All ignored: zero, still differentiable.
        let none = Tensor::from_slice(&[255i64; 64]).view([1, 64]);
        let z = lovasz_softmax(&soft, &none, LovaszClasses::All).unwrap();
        assert_eq!(z.double_value(&[]), 0.0);
    }
}
