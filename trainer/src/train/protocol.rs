//! The real-data protocol: folds by sequence, never by frame (consecutive scans of a sequence are nearly
//! the same place). Each fold fine-tunes from the same pre-trained weights on the other folds' training
//! frames and scores its own sequences' evaluation frames, built the SemanticKITTI way; the last epoch
//! is scored (choosing an epoch on the held-out frames would leak them). The report gives, per scale,
//! IoU, precision, recall, mIoU and per-class IoU as mean and spread over folds, and pooled over every
//! held-out frame, all with the runtime's `evaluate_completion.py` metrics.

use super::checkpoint;
use super::evaluate::evaluate_into;
use super::fit;
use super::loss::LovaszClasses;
use super::options::{MixData, TrainOptions};
use super::run_log::RunPaths;
use crate::data::dataset::Dataset;
use crate::data::real::RealData;
use anyhow::{ensure, Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::metrics::{Confusion, Report};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One split: `test` sequences are scored, `train` sequences fine-tune; the two never share a sequence.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Fold {
    pub index: usize,
    pub train: Vec<String>,
    pub test: Vec<String>,
}

/// `k` folds over the sorted sequences, as contiguous groups whose sizes differ by at most one
/// (10 sequences, k = 5: 00+01, 02+03, 04+05, 06+07, 09+10). k = the number of sequences is
/// leave-one-sequence-out.
pub fn folds(sequences: &[String], k: usize) -> Result<Vec<Fold>> {
    let mut seqs = sequences.to_vec();
    seqs.sort();
    seqs.dedup();
    ensure!(
        k >= 2 && k <= seqs.len(),
        "{k} folds over {} sequences: need 2 <= folds <= sequences",
        seqs.len()
    );
    let n = seqs.len();
    Ok((0..k)
        .map(|i| {
            let (lo, hi) = (i * n / k, (i + 1) * n / k);
            Fold {
                index: i + 1,
                test: seqs[lo..hi].to_vec(),
                train: seqs[..lo].iter().chain(&seqs[hi..]).cloned().collect(),
            }
        })
        .collect())
}

/// The fine-tuning schedule, shared by the folds and the final model.
#[derive(Clone, Debug, Serialize)]
pub struct FineTune {
    /// Pre-trained weights every run starts from.
    pub init: PathBuf,
    pub epochs: usize,
    /// Of `epochs`, the first this many train the coarse heads only.
    #[serde(default)]
    pub coarse_epochs: usize,
    pub batch: usize,
    pub crop: usize,
    /// [`TrainOptions::observed_loss`].
    #[serde(default)]
    pub observed_loss: bool,
    /// [`TrainOptions::lovasz`].
    #[serde(default)]
    pub lovasz: f64,
    /// [`TrainOptions::lovasz_classes`].
    #[serde(default)]
    pub lovasz_classes: LovaszClasses,
    /// [`TrainOptions::head_window`].
    #[serde(default)]
    pub head_window: Option<usize>,
    /// Random crops drawn per sample, the most labelled kept.
    pub crop_candidates: usize,
    /// What makes one candidate crop better.
    #[serde(default)]
    pub crop_focus: crate::data::augment::CropFocus,
    /// Yaw, pitch and dropped beams per sample.
    pub sensor: crate::data::sensor::SensorAugment,
    pub class_weights: super::loss::ClassWeighting,
    pub lr: f64,
    pub lr_decay: f64,
    /// Each real frame this many times per epoch.
    pub repeat: usize,
    /// Simulated frames mixed into every epoch.
    pub mix: Option<MixData>,
    pub seed: u64,
    pub threads: Option<usize>,
    #[serde(skip)]
    pub progress: bool,
}

impl FineTune {
    /// Training options for one run: real training frames of `train`, validation on `val`.
    pub fn options(
        &self,
        real: &RealData,
        out: &Path,
        train: &[String],
        val_root: &Path,
        val: &[String],
        max_val: Option<usize>,
    ) -> TrainOptions {
        TrainOptions {
            epochs: self.epochs,
            batch: self.batch,
            crop: Some(self.crop),
            crop_candidates: self.crop_candidates,
            crop_focus: self.crop_focus,
            sensor: self.sensor,
            class_weights: self.class_weights,
            lr: self.lr,
            lr_decay: self.lr_decay,
            seed: self.seed,
            train_sequences: train.to_vec(),
            val_sequences: val.to_vec(),
            max_val,
            threads: self.threads,
            init: Some(self.init.clone()),
            val_data: Some(val_root.to_path_buf()),
            repeat: self.repeat,
            mix: self.mix.clone(),
            coarse_epochs: self.coarse_epochs,
            observed_loss: self.observed_loss,
            lovasz: self.lovasz,
            lovasz_classes: self.lovasz_classes,
            head_window: self.head_window,
            progress: self.progress,
            ..TrainOptions::new(real.train_root.clone(), out)
        }
    }
}

/// Trains `opts` unless its run already completed `opts.epochs`; returns the last checkpoint.
pub fn train_or_reuse(opts: TrainOptions) -> Result<PathBuf> {
    let paths = RunPaths::new(&opts.out);
    let done = checkpoint::read_meta(&paths.last).is_ok_and(|m| m.epoch >= opts.epochs);
    if done {
        eprintln!("reusing the completed run {}", opts.out.display());
    } else {
        let resume = paths.last.exists();
        fit::train(opts, resume)?;
    }
    Ok(paths.last)
}

/// A fold's scores on its held-out evaluation frames.
#[derive(Clone, Debug, Serialize)]
pub struct FoldResult {
    pub fold: Fold,
    pub frames: usize,
    pub scales: Vec<ScaleResult>,
    /// 1:1 predictions (raw ids) in `sequences/NN/predictions/FRAME.label`, for `lmsc-runtime eval`.
    pub predictions: PathBuf,
}

#[derive(Clone, Debug, Serialize)]
pub struct ScaleResult {
    pub scale: String,
    pub report: Report,
    #[serde(skip)]
    pub confusion: Confusion,
}

/// The whole protocol's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct ProtocolReport {
    pub folds: Vec<FoldResult>,
    pub schedule: FineTune,
}

/// Where fold `index`'s fine-tuning run lives.
pub fn fold_dir(out: &Path, index: usize) -> PathBuf {
    out.join(format!("fold_{index}"))
}

/// Each fold's training run in `out/fold_K`, in the order of `folds`.
pub fn fold_options(
    real: &RealData,
    folds: &[Fold],
    schedule: &FineTune,
    out: &Path,
) -> Vec<TrainOptions> {
    folds
        .iter()
        .map(|fold| {
            // No validation while training: the fold is scored once, on its last epoch.
            schedule.options(
                real,
                &fold_dir(out, fold.index),
                &fold.train,
                &real.eval_root,
                &fold.test,
                Some(0),
            )
        })
        .collect()
}

/// Runs (or resumes) every fold in `out/fold_K` and scores it.
pub fn run_protocol(
    real: &RealData,
    k: usize,
    schedule: &FineTune,
    out: &Path,
) -> Result<ProtocolReport> {
    let mut results = Vec::new();
    let folds = folds(&real.sequences, k)?;
    for (fold, opts) in folds.iter().zip(fold_options(real, &folds, schedule, out)) {
        eprintln!(
            "\n-- fold {}/{k}: fine-tune on {}, score {}",
            fold.index,
            fold.train.join(","),
            fold.test.join(",")
        );
        let dir = opts.out.clone();
        let last = train_or_reuse(opts)?;
        let r = score_fold(real, fold.clone(), &last, &dir)?;
        if let Some(x) = r.scales.first() {
            eprintln!(
                "fold {}: {} IoU {:.1} (precision {:.1}, recall {:.1}), mIoU {:.1}",
                r.fold.index,
                x.scale,
                100.0 * x.report.iou_completion,
                100.0 * x.report.precision,
                100.0 * x.report.recall,
                100.0 * x.report.miou
            );
        }
        results.push(r);
    }
    Ok(ProtocolReport {
        folds: results,
        schedule: schedule.clone(),
    })
}

/// Scores a fold's last checkpoint on its evaluation frames (labels as the runtime gives them: the
/// observed-voxel rule on) and writes its 1:1 predictions.
pub fn score_fold(real: &RealData, fold: Fold, ckpt: &Path, dir: &Path) -> Result<FoldResult> {
    let (net, _) = checkpoint::load(ckpt, tch::Device::cuda_if_available())
        .with_context(|| format!("loading {}", ckpt.display()))?;
    let ds = Dataset::open(
        &real.eval_root,
        &fold.test,
        GridDims::SEMANTIC_KITTI,
        "v1.1".parse()?,
    )?;
    let predictions = dir.join("predictions");
    let eval = evaluate_into(&net, &ds, None, 1, false, Some(&predictions), true)?;
    Ok(FoldResult {
        frames: ds.len(),
        scales: eval
            .per_scale
            .iter()
            .zip(&eval.confusions)
            .map(|((s, _, r), c)| ScaleResult {
                scale: s.name().to_string(),
                report: r.clone(),
                confusion: c.clone(),
            })
            .collect(),
        fold,
        predictions,
    })
}

/// Mean and (population) standard deviation.
pub(crate) fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

impl ProtocolReport {
    /// The pooled report of one scale: every fold's confusion matrix summed.
    pub fn pooled(&self, scale: Scale) -> Option<Report> {
        let mut c = Confusion::new();
        let mut any = false;
        for f in &self.folds {
            for s in f.scales.iter().filter(|s| s.scale == scale.name()) {
                c.merge(&s.confusion);
                any = true;
            }
        }
        any.then(|| c.report())
    }

    fn of_scale(&self, scale: Scale) -> Vec<&Report> {
        self.folds
            .iter()
            .filter_map(|f| f.scales.iter().find(|s| s.scale == scale.name()))
            .map(|s| &s.report)
            .collect()
    }

    /// Mean over folds of the 1:1 (IoU, mIoU), fractions.
    pub fn mean_1_1(&self) -> (f64, f64) {
        let r = self.of_scale(Scale::S1_1);
        let iou: Vec<f64> = r.iter().map(|r| r.iou_completion).collect();
        let miou: Vec<f64> = r.iter().map(|r| r.miou).collect();
        (mean_sd(&iou).0, mean_sd(&miou).0)
    }

    /// Markdown: folds, the per-scale table (mean ± sd over folds, pooled), per-fold 1:1 and
    /// per-class IoU.
    pub fn markdown(&self) -> String {
        let pm = |v: &[f64]| {
            let (m, sd) = mean_sd(v);
            format!("{:.1} ± {:.1}", 100.0 * m, 100.0 * sd)
        };
        let mut s = String::from(
            "Folds (by sequence; the held-out sequences' frames 0 and 5, future scans only):\n\n",
        );
        s += "| fold | trains on | scored on | frames |\n|---|---|---|---|\n";
        for f in &self.folds {
            s += &format!(
                "| {} | {} | {} | {} |\n",
                f.fold.index,
                f.fold.train.join(", "),
                f.fold.test.join(", "),
                f.frames
            );
        }
        s += "\nPer scale, % (mean ± sd over folds; pooled = every held-out frame in one confusion matrix):\n\n";
        s += "| scale | IoU | precision | recall | mIoU | pooled IoU | pooled mIoU |\n|---|---|---|---|---|---|---|\n";
        for scale in Scale::ALL {
            let r = self.of_scale(scale);
            if r.is_empty() {
                continue;
            }
            let col = |f: fn(&Report) -> f64| pm(&r.iter().map(|x| f(x)).collect::<Vec<_>>());
            let p = self.pooled(scale);
            s += &format!(
                "| 1:{} | {} | {} | {} | {} | {:.1} | {:.1} |\n",
                scale.factor(),
                col(|x| x.iou_completion),
                col(|x| x.precision),
                col(|x| x.recall),
                col(|x| x.miou),
                p.as_ref().map_or(0.0, |p| 100.0 * p.iou_completion),
                p.as_ref().map_or(0.0, |p| 100.0 * p.miou),
            );
        }
        s += "\n1:1 by fold, %:\n\n| fold | IoU | precision | recall | mIoU |\n|---|---|---|---|---|\n";
        for f in &self.folds {
            if let Some(x) = f.scales.iter().find(|x| x.scale == Scale::S1_1.name()) {
                let r = &x.report;
                s += &format!(
                    "| {} ({}) | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                    f.fold.index,
                    f.fold.test.join(","),
                    100.0 * r.iou_completion,
                    100.0 * r.precision,
                    100.0 * r.recall,
                    100.0 * r.miou
                );
            }
        }
        let r = self.of_scale(Scale::S1_1);
        if let (Some(first), Some(p)) = (r.first(), self.pooled(Scale::S1_1)) {
            s += "\n1:1 per-class IoU, % (mean ± sd over folds; a class absent from a fold's frames scores 0 there, as in `evaluate_completion.py`):\n\n| class | folds | pooled |\n|---|---|---|\n";
            for (c, (name, _)) in first.per_class.0.iter().enumerate() {
                let v: Vec<f64> = r.iter().map(|x| x.per_class.0[c].1).collect();
                s += &format!(
                    "| {name} | {} | {:.1} |\n",
                    pm(&v),
                    100.0 * p.per_class.0[c].1
                );
            }
        }
        s
    }

    /// Writes `report.md` and `report.json` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        write_atomic(&dir.join("report.md"), self.markdown().as_bytes())?;
        Ok(write_atomic(
            &dir.join("report.json"),
            &serde_json::to_vec_pretty(self).context("serializing the protocol report")?,
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn folds_split_by_sequence() {
        let seqs = names(&["10", "00", "01", "02", "03", "04", "05", "06", "07", "09"]);
        for k in 2..=seqs.len() {
            let f = folds(&seqs, k).unwrap();
            assert_eq!(f.len(), k);
            let mut tested: Vec<String> = f.iter().flat_map(|f| f.test.clone()).collect();
            tested.sort();
            let mut all = seqs.clone();
            all.sort();
            assert_eq!(
                tested, all,
                "every sequence is scored exactly once (k = {k})"
            );
            for fold in &f {
                assert!(!fold.test.is_empty());
                assert!(
                    fold.test.iter().all(|s| !fold.train.contains(s)),
                    "fold {fold:?} has a sequence on both sides"
                );
                assert_eq!(fold.test.len() + fold.train.len(), seqs.len());
            }
        }
        let f = folds(&seqs, 5).unwrap();
        assert_eq!(f[0].test, names(&["00", "01"]));
        assert_eq!(f[4].test, names(&["09", "10"]));
        assert!(folds(&seqs, 1).is_err());
        assert!(folds(&seqs, 11).is_err());
    }

    #[test]
    fn pooled_is_the_summed_confusion_and_folds_average() {
        let fold = |i: usize, gt: &[u8], pred: &[u8]| {
            let mut c = Confusion::new();
            c.add(pred, gt, None).unwrap();
            FoldResult {
                fold: Fold {
                    index: i,
                    train: vec![],
                    test: vec![format!("{i:02}")],
                },
                frames: 1,
                scales: vec![ScaleResult {
                    scale: Scale::S1_1.name().into(),
                    report: c.report(),
                    confusion: c,
                }],
                predictions: PathBuf::new(),
            }
        };
        let r = ProtocolReport {
            folds: vec![
                fold(1, &[1, 1, 0, 0], &[1, 0, 0, 0]),
                fold(2, &[9, 9], &[9, 9]),
            ],
            schedule: FineTune {
                init: PathBuf::new(),
                epochs: 1,
                coarse_epochs: 0,
                batch: 1,
                crop: 8,
                observed_loss: false,
                lovasz: 0.0,
                lovasz_classes: Default::default(),
                head_window: None,
                crop_candidates: 1,
                crop_focus: Default::default(),
                sensor: Default::default(),
                class_weights: Default::default(),
                lr: 1e-3,
                lr_decay: 1.0,
                repeat: 1,
                mix: None,
                seed: 0,
                threads: None,
                progress: false,
            },
        };
        let (iou, _) = r.mean_1_1();
        assert!((iou - (0.5 + 1.0) / 2.0).abs() < 1e-9);
        let p = r.pooled(Scale::S1_1).unwrap();
        assert!((p.iou_completion - 3.0 / 4.0).abs() < 1e-9);
        assert!(r.markdown().contains("| 1:1 | 75.0 ± 25.0"));
    }
}
