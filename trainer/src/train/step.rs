//! One optimizer step of the training loop: the 1:1 head's random window, the forward pass over the
//! epoch's heads, the loss (with the observed-voxel rule when the run trains for it) and the update.

use super::evaluate::{batch_tensors, labels_of};
use super::loss::{total_loss, Lovasz};
use super::optim::Adam;
use super::options::TrainOptions;
use crate::data::dataset::Sample;
use crate::model::{HeadWindow, Net};
use anyhow::Result;
use lmsc_runtime::grid::Scale;
use rand::Rng;
use tch::Tensor;

/// What a step leaves for the epoch's bookkeeping.
pub(super) struct Step {
    /// The batch's loss (a scalar, after the update).
    pub loss: Tensor,
    /// The finest trained head's arg-max and its targets (windowed like the head).
    pub pred: Tensor,
    pub target: Tensor,
}

/// Trains `net` on one batch at the heads `scales` (finest first), with the class `weights`; the
/// window, when `opts.head_window` asks for one, is drawn from `rng`.
pub(super) fn step(
    net: &Net,
    adam: &mut Adam,
    weights: &Tensor,
    batch: &[Sample],
    scales: &[Scale],
    opts: &TrainOptions,
    rng: &mut impl Rng,
) -> Result<Step> {
    let (x, mut targets) = batch_tensors(batch, scales, net.device())?;
    let window = match opts.head_window {
        Some(side) if scales[0] == Scale::S1_1 => {
            let w = head_window(&x, side, rng);
            targets[0] = targets[0].narrow(1, w.x as i64, w.side as i64).narrow(
                2,
                w.y as i64,
                w.side as i64,
            );
            Some(w)
        }
        _ => None,
    };
    let outs = match window {
        Some(w) => net.forward_windowed(&x, scales, true, w)?,
        None => net.forward(&x, scales, true)?,
    };
    let lovasz = Lovasz {
        weight: opts.lovasz,
        classes: opts.lovasz_classes,
    };
    let (loss, _) = match opts.observed_loss {
        true => {
            let (outs, targets) = observed_targets(&outs, &targets, &x, scales)?;
            total_loss(&outs, &targets, weights, lovasz)?
        }
        false => total_loss(&outs, &targets, weights, lovasz)?,
    };
    adam.zero_grad();
    loss.backward();
    adam.step();
    Ok(Step {
        loss,
        pred: labels_of(&outs[0]),
        target: targets.swap_remove(0),
    })
}

/// [`TrainOptions::observed_loss`]: per scale, the logits with empty pushed out of reach where the
/// input `x` hit the voxel, and the targets with empty there ignored.
fn observed_targets(
    outs: &[Tensor],
    targets: &[Tensor],
    x: &Tensor,
    scales: &[Scale],
) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
    let mut o = Vec::with_capacity(outs.len());
    let mut t = Vec::with_capacity(outs.len());
    for ((logits, target), &scale) in outs.iter().zip(targets).zip(scales) {
        let hit = super::evaluate::hit_mask(x, scale)?;
        let size = logits.size();
        // -1e4 on class 0 (not -inf: the softmax stays finite and its gradient exact zero there).
        let empty = hit.unsqueeze(1).to_kind(logits.kind()) * -1e4;
        let rest = Tensor::zeros(
            [size[0], size[1] - 1, size[2], size[3], size[4]],
            (logits.kind(), logits.device()),
        );
        o.push(logits + Tensor::cat(&[empty, rest], 1));
        let drop = hit.logical_and(&target.eq(0));
        t.push(target.masked_fill(&drop, lmsc_runtime::grid::IGNORE_LABEL as i64));
    }
    Ok((o, t))
}

/// A window of `side` (at most the batch's) at a uniform random place in the batch `x` `[B, X, Y, Z]`.
fn head_window(x: &Tensor, side: usize, rng: &mut impl Rng) -> HeadWindow {
    let size = x.size();
    let (sx, sy) = (size[1] as usize, size[2] as usize);
    let side = side.min(sx).min(sy);
    HeadWindow {
        x: rng.random_range(0..=sx - side),
        y: rng.random_range(0..=sy - side),
        side,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// Where the input hit a voxel, empty is out of the softmax and an empty target ignored; elsewhere
    /// logits and targets are untouched.
    #[test]
    fn observed_loss_leaves_empty_out_only_where_the_scan_hit() {
        let x = Tensor::from_slice(&[1u8, 0, 0, 0, 0, 0, 0, 0]).view([1, 2, 2, 2]);
        let logits = Tensor::zeros([1, 3, 2, 2, 2], (tch::Kind::Float, Device::Cpu));
        // Targets: empty at the hit voxel (0) and at voxel 1; class 2 at voxel 7.
        let target = Tensor::from_slice(&[0i64, 0, 1, 1, 1, 1, 1, 2]).view([1, 2, 2, 2]);
        let (o, t) = observed_targets(
            std::slice::from_ref(&logits),
            std::slice::from_ref(&target),
            &x,
            &[Scale::S1_1],
        )
        .unwrap();
        let empty: Vec<f32> = Vec::try_from(o[0].get(0).get(0).flatten(0, -1)).unwrap();
        assert!(empty[0] < -1e3, "the hit voxel's empty logit {}", empty[0]);
        assert!(empty[1..].iter().all(|&v| v == 0.0), "{empty:?}");
        let rest: Vec<f32> = Vec::try_from(o[0].narrow(1, 1, 2).flatten(0, -1)).unwrap();
        assert!(rest.iter().all(|&v| v == 0.0));
        let t: Vec<i64> = Vec::try_from(t[0].flatten(0, -1)).unwrap();
        assert_eq!(
            t,
            vec![lmsc_runtime::grid::IGNORE_LABEL as i64, 0, 1, 1, 1, 1, 1, 2]
        );
        // At 1:2 the one coarse voxel holds the hit, so its empty target is ignored too.
        let coarse = Tensor::from_slice(&[0i64]).view([1, 1, 1, 1]);
        let small = Tensor::zeros([1, 3, 1, 1, 1], (tch::Kind::Float, Device::Cpu));
        let (_, t) = observed_targets(&[small], &[coarse], &x, &[Scale::S1_2]).unwrap();
        assert_eq!(i64::try_from(t[0].flatten(0, -1).get(0)).unwrap(), 255);
    }
}
