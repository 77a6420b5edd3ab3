//! Scoring a network on full-size frames at every scale, with the runtime's metrics (the same
//! confusion matrices `lmsc-runtime eval` builds), and the tensor conversions training shares with it.

use super::loss::class_weight_tensor;
use super::run_log::ScaleMetrics;
use crate::data::dataset::{Dataset, Sample};
use crate::data::loader::{EpochLoader, LoaderOptions};
use crate::model::{Net, Variant};
use anyhow::{ensure, Context, Result};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::kitti::Sequence;
use lmsc_runtime::metrics::{Confusion, Report};
use std::path::Path;
use std::sync::Arc;
use tch::{Device, Kind, Tensor};

/// Converts samples to the network's input `[B, X, Y, Z]` float and int64 targets per scale.
pub fn batch_tensors(
    batch: &[Sample],
    scales: &[Scale],
    device: Device,
) -> Result<(Tensor, Vec<Tensor>)> {
    ensure!(!batch.is_empty(), "empty batch");
    let d = batch[0].dims;
    ensure!(
        batch.iter().all(|s| s.dims == d),
        "samples of one batch differ in size"
    );
    let b = batch.len() as i64;
    let occ: Vec<u8> = batch
        .iter()
        .flat_map(|s| s.occupancy.iter().copied())
        .collect();
    let x = Tensor::from_slice(&occ)
        .view([b, d.x as i64, d.y as i64, d.z as i64])
        .to_kind(Kind::Float)
        .to_device(device);
    let mut targets = Vec::new();
    for scale in scales {
        let i = Scale::ALL
            .iter()
            .position(|s| s == scale)
            .context("unknown scale")?;
        let cd = d.at(*scale)?;
        let lab: Vec<u8> = batch
            .iter()
            .flat_map(|s| s.labels[i].iter().copied())
            .collect();
        let t = Tensor::from_slice(&lab)
            .view([b, cd.x as i64, cd.y as i64, cd.z as i64])
            .to_kind(Kind::Int64);
        targets.push(t.to_device(device));
    }
    Ok((x, targets))
}

/// Scales trained and validated for a variant, finest first.
pub fn trained_scales(variant: Variant) -> Vec<Scale> {
    match variant {
        Variant::Multiscale => Scale::ALL.to_vec(),
        Variant::SingleScale => vec![Scale::S1_1],
    }
}

pub struct EvalResult {
    pub per_scale: Vec<(Scale, f64, Report)>,
    /// The confusion matrix behind each report, same order (merged across folds by the protocol).
    pub confusions: Vec<Confusion>,
}

impl EvalResult {
    pub fn metrics(&self) -> Vec<ScaleMetrics> {
        self.per_scale
            .iter()
            .map(|(s, loss, r)| ScaleMetrics {
                scale: s.name().into(),
                loss: *loss,
                iou: r.iou_completion,
                miou: r.miou,
            })
            .collect()
    }

    pub fn table(&self) -> String {
        let mut s = String::from("scale    loss     IoU    mIoU\n");
        for (scale, loss, r) in &self.per_scale {
            s += &format!(
                "1:{:<5} {:>6.4} {:>7.2} {:>7.2}\n",
                scale.factor(),
                loss,
                100.0 * r.iou_completion,
                100.0 * r.miou
            );
        }
        s
    }
}

/// Eval-mode forward over a dataset at full size, scored with the runtime's metrics, labels as the
/// runtime gives them by default (the observed-voxel rule on).
pub fn evaluate(
    net: &Net,
    ds: &Dataset,
    limit: Option<usize>,
    batch: usize,
    progress: bool,
) -> Result<EvalResult> {
    evaluate_into(net, ds, limit, batch, progress, None, true)
}

/// [`evaluate`], also writing each frame's 1:1 prediction as `PRED/sequences/NN/predictions/FRAME.label`
/// (raw ids, the layout `lmsc-runtime eval` and `evaluate_completion.py` read) when `predictions` is set.
///
/// With `observed`, every voxel the input scan hit is labelled with its best non-empty class
/// ([`observed_labels`]).
pub fn evaluate_into(
    net: &Net,
    ds: &Dataset,
    limit: Option<usize>,
    batch: usize,
    progress: bool,
    predictions: Option<&Path>,
    observed: bool,
) -> Result<EvalResult> {
    let scales = trained_scales(net.config.variant);
    let weights = class_weight_tensor(net.config.num_classes, net.device())?;
    let loader = eval_loader(ds, limit, batch);
    let bar = super::progress_bar(loader.len_samples() as u64, "validate", progress);
    let mut confs: Vec<Confusion> = scales.iter().map(|_| Confusion::new()).collect();
    let mut losses = vec![0.0; scales.len()];
    let mut n = 0usize;
    for b in loader {
        let b = b?;
        let (x, targets) = batch_tensors(&b, &scales, net.device())?;
        let outs = tch::no_grad(|| net.forward(&x, &scales, false))?;
        for (i, (logits, target)) in outs.iter().zip(&targets).enumerate() {
            losses[i] += super::loss::scale_loss(logits, target, &weights).double_value(&[])
                * b.len() as f64;
            let pred = match observed {
                true => to_u8(&observed_labels(logits, &x, scales[i])?)?,
                false => to_u8(&logits.argmax(1, false))?,
            };
            let gt = to_u8(target)?;
            confs[i].add(&pred, &gt, None)?;
            if let (Some(root), Scale::S1_1) = (predictions, scales[i]) {
                let per = pred.len() / b.len();
                for (k, p) in pred.chunks(per).enumerate() {
                    let f = &ds.frames[n + k];
                    let seq = Sequence::in_root(root, &f.sequence);
                    let dir = seq.predictions();
                    std::fs::create_dir_all(&dir)
                        .with_context(|| format!("creating {}", dir.display()))?;
                    let raw = lmsc_runtime::labels::to_raw(p)?;
                    lmsc_runtime::formats::voxel::write_labels_raw(
                        &seq.prediction(&f.id),
                        &raw,
                        ds.dims,
                    )?;
                }
            }
        }
        n += b.len();
        bar.inc(b.len() as u64);
    }
    bar.finish_and_clear();
    ensure!(n > 0, "no validation frames");
    Ok(EvalResult {
        per_scale: scales
            .iter()
            .zip(&confs)
            .zip(losses)
            .map(|((s, c), l)| (*s, l / n as f64, c.report()))
            .collect(),
        confusions: confs,
    })
}

/// `[B, X/s, Y/s, Z/s]` bool: whether any of a voxel's `s^3` fine voxels of `occupancy` `[B, X, Y, Z]`
/// holds a return (the observed-voxel rule's mask).
pub fn hit_mask(occupancy: &Tensor, scale: Scale) -> Result<Tensor> {
    let s = scale.factor() as i64;
    ensure!(
        occupancy.dim() == 4,
        "occupancy must be [B, X, Y, Z], got {:?}",
        occupancy.size()
    );
    Ok(tch::no_grad(|| {
        occupancy
            .unsqueeze(1)
            .to_kind(Kind::Float)
            .max_pool3d([s, s, s], [s, s, s], [0, 0, 0], [1, 1, 1], false)
            .squeeze_dim(1)
            .gt(0.5)
    }))
}

/// Arg-max labels `[B, X/s, Y/s, Z/s]` in which no voxel the scan hit is empty: where `occupancy`
/// `[B, X, Y, Z]` has a return inside the voxel (any of its `s^3` fine voxels), the best non-empty class.
///
/// Why: a LiDAR return is a surface, and SemanticKITTI's ground truth aggregates the scan itself, so
/// every voxel it hit is labelled (coarse labels pool with "any semantic wins"); yet the fine-tuned
/// networks call 69% of the car voxels, and 29% of the vegetation voxels, that the scan hit empty.
pub fn observed_labels(logits: &Tensor, occupancy: &Tensor, scale: Scale) -> Result<Tensor> {
    let s = scale.factor() as i64;
    let size = logits.size();
    ensure!(
        size.len() == 5 && size[1] >= 2,
        "logits must be [B, C, X, Y, Z] with at least two classes, got {size:?}"
    );
    let hit = hit_mask(occupancy, scale)?;
    ensure!(
        hit.size() == [size[0], size[2], size[3], size[4]],
        "occupancy {:?} does not pool to the 1:{s} logits {size:?}",
        occupancy.size()
    );
    Ok(tch::no_grad(|| {
        let semantic = logits.narrow(1, 1, size[1] - 1).argmax(1, false) + 1;
        logits
            .argmax(1, false)
            .where_self(&hit.logical_not(), &semantic)
    }))
}

/// Full-size frames in dataset order, unaugmented: what every evaluation reads.
pub fn eval_loader(ds: &Dataset, limit: Option<usize>, batch: usize) -> EpochLoader {
    let opts = LoaderOptions {
        batch,
        limit,
        ..LoaderOptions::default()
    };
    EpochLoader::new(Arc::new(ds.clone()), opts, 0)
}

pub(crate) fn labels_of(logits: &Tensor) -> Tensor {
    tch::no_grad(|| logits.argmax(1, false))
}

/// A label tensor (any integer kind, any device) as bytes in memory order.
pub fn to_u8(t: &Tensor) -> Result<Vec<u8>> {
    Ok(Vec::<u8>::try_from(
        t.to_kind(Kind::Uint8).flatten(0, -1).to_device(Device::Cpu),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Logits `[1, 3, 2, 2, 2]`: empty wins everywhere, class 2 is second at voxel 0, class 1 elsewhere.
    fn logits() -> Tensor {
        let mut v = vec![0f32; 3 * 8];
        for i in 0..8 {
            v[i] = 2.0; // empty
            v[8 + i] = 1.0;
            v[16 + i] = if i == 0 { 1.5 } else { 0.5 };
        }
        Tensor::from_slice(&v).view([1, 3, 2, 2, 2])
    }

    #[test]
    fn a_hit_voxel_takes_its_best_non_empty_class_and_the_rest_keep_the_arg_max() {
        let mut occ = vec![0f32; 8];
        occ[0] = 1.0;
        occ[7] = 1.0;
        let occ = Tensor::from_slice(&occ).view([1, 2, 2, 2]);
        let l = observed_labels(&logits(), &occ, Scale::S1_1).unwrap();
        let got = to_u8(&l).unwrap();
        assert_eq!(got, vec![2, 0, 0, 0, 0, 0, 0, 1]);
        assert_eq!(to_u8(&logits().argmax(1, false)).unwrap(), vec![0; 8]);
    }

    #[test]
    fn a_coarse_voxel_counts_as_hit_when_any_of_its_fine_voxels_is() {
        // A 4x4x4 grid pools to 2x2x2 at 1:2; one return in the last fine voxel hits coarse voxel 7.
        let mut occ = vec![0f32; 64];
        occ[63] = 1.0;
        let occ = Tensor::from_slice(&occ).view([1, 4, 4, 4]);
        let l = observed_labels(&logits(), &occ, Scale::S1_2).unwrap();
        assert_eq!(to_u8(&l).unwrap(), vec![0, 0, 0, 0, 0, 0, 0, 1]);
        // The wrong scale for these logits is an error, not a silent broadcast.
        assert!(observed_labels(&logits(), &occ, Scale::S1_1).is_err());
    }
}
