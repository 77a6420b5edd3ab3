//! Scoring a network on full-size frames at every scale, with the runtime's metrics (the same
//! confusion matrices `lmsc-runtime eval` builds), and the tensor conversions training shares with it.

use super::loss::class_weight_tensor;
use super::run_log::ScaleMetrics;
use crate::data::dataset::{Dataset, Sample};
use crate::data::loader::{EpochLoader, LoaderOptions};
use crate::data::sensor::SensorAugment;
use crate::model::{Net, Variant};
use anyhow::{ensure, Context, Result};
use lmsc_runtime::grid::Scale;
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

/// Eval-mode forward over a dataset at full size, scored with the runtime's metrics.
pub fn evaluate(
    net: &Net,
    ds: &Dataset,
    limit: Option<usize>,
    batch: usize,
    progress: bool,
) -> Result<EvalResult> {
    evaluate_into(net, ds, limit, batch, progress, None)
}

/// [`evaluate`], also writing each frame's 1:1 prediction as `PRED/sequences/NN/predictions/FRAME.label`
/// (raw ids, the layout `lmsc-runtime eval` and `evaluate_completion.py` read) when `predictions` is set.
pub fn evaluate_into(
    net: &Net,
    ds: &Dataset,
    limit: Option<usize>,
    batch: usize,
    progress: bool,
    predictions: Option<&Path>,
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
            let pred = to_u8(&logits.argmax(1, false))?;
            let gt = to_u8(target)?;
            confs[i].add(&pred, &gt, None)?;
            if let (Some(root), Scale::S1_1) = (predictions, scales[i]) {
                let per = pred.len() / b.len();
                for (k, p) in pred.chunks(per).enumerate() {
                    let f = &ds.frames[n + k];
                    let dir = root.join("sequences").join(&f.sequence).join("predictions");
                    std::fs::create_dir_all(&dir)
                        .with_context(|| format!("creating {}", dir.display()))?;
                    let raw = lmsc_runtime::labels::to_raw(p)?;
                    lmsc_runtime::formats::voxel::write_labels_raw(
                        &dir.join(format!("{}.label", f.id)),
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

/// Full-size frames in dataset order, unaugmented: what every evaluation reads.
pub fn eval_loader(ds: &Dataset, limit: Option<usize>, batch: usize) -> EpochLoader {
    let opts = LoaderOptions {
        batch,
        shuffle: false,
        flips: false,
        crop: None,
        crop_candidates: 1,
        crop_scores: None,
        sensor: SensorAugment::default(),
        seed: 0,
        workers: 2,
        limit,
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
