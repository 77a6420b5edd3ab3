//! A finished job's folds as the runtime would run them: each fold's last checkpoint with what the job
//! chose for it *nested* (the coarse heads' logit adjustment and the fusion candidate the other folds
//! picked) exported as a 1:1 graph, and its held-out frames read as `lmsc-runtime eval` reads them.
//! The checks that score the runtime on the protocol (`trainer gate-check`, `trainer tta-check`)
//! start from here, so they score the same graphs the job's nested figure describes.

use super::PipelineArgs;
use crate::data::real::{self, RealData, RealOptions};
use crate::export::{export_net, ExportOptions, Provenance};
use crate::train::checkpoint;
use crate::train::fusion_choice::FusionChoice;
use crate::train::logit_adjust::{self, Adjustment};
use crate::train::protocol::{self, Fold};
use crate::train::run_log::RunPaths;
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::eval::{list_frames, load_ground_truth};
use lmsc_runtime::formats::voxel::{read_packed, Release};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::kitti::Sequence;
use std::path::{Path, PathBuf};

/// The job's folds and the choices it made for each.
pub struct FoldGraphs {
    /// `RUN/real`, where the folds, `adjust.json` and `fusion.json` are.
    pub dir: PathBuf,
    pub data: RealData,
    pub folds: Vec<Fold>,
    pub adj: Adjustment,
    pub fc: FusionChoice,
    run: PathBuf,
}

/// One held-out frame: the input occupancy and the 1:1 ground truth, both in file layout.
pub struct HeldOutFrame {
    pub grid: Vec<u8>,
    pub gt: Vec<u8>,
}

impl FoldGraphs {
    /// Reads what job `a` wrote; an error names the file and the run that makes it.
    pub fn load(a: &PipelineArgs) -> Result<FoldGraphs> {
        let Some(src) = super::real_source(a) else {
            bail!(
                "no real labelled scans: pass --real ROOT (the job's), or put ../shared beside the project"
            );
        };
        let dir = a.run.join("real");
        let adj: Adjustment = read_stage(&dir, "adjust")?;
        let fc: FusionChoice = read_stage(&dir, "fusion")?;
        let work = a.data.with_file_name("real");
        let data = real::prepare(&src, &work, &RealOptions::default(), true)?;
        let folds = protocol::folds(&data.sequences, a.folds)?;
        ensure!(
            fc.nested_choice.len() == folds.len() && fc.nested.len() == folds.len(),
            "{} holds {} folds but --folds {} makes {}: pass the job's --folds (or rerun its fusion stage)",
            dir.join("fusion.json").display(),
            fc.nested_choice.len(),
            a.folds,
            folds.len()
        );
        Ok(FoldGraphs {
            dir,
            data,
            folds,
            adj,
            fc,
            run: a.run.clone(),
        })
    }

    /// Exports fold `k`'s 1:1 graph into `out`, with the coarse heads' nested settings, its nested
    /// fusion candidate and that candidate's 1:1 setting folded in.
    pub fn export(&self, k: usize, out: &Path) -> Result<()> {
        let f = &self.folds[k];
        let ckpt = RunPaths::new(&protocol::fold_dir(&self.dir, f.index)).last;
        ensure!(
            ckpt.is_file(),
            "{} is missing: run the job first (`trainer pipeline` with the same --out {})",
            ckpt.display(),
            self.run.display()
        );
        let (mut net, meta) = checkpoint::load(&ckpt, tch::Device::Cpu)
            .with_context(|| format!("loading {}", ckpt.display()))?;
        let cand = self.fc.nested_choice[k];
        net.set_fusion(cand.fusion())?;
        let q =
            logit_adjust::occupied_shares(&logit_adjust::training_counts(&self.data, &f.train)?);
        for scale in [Scale::S1_2, Scale::S1_4, Scale::S1_8] {
            let s = self
                .adj
                .scales
                .iter()
                .find(|c| c.scale == scale.name())
                .and_then(|c| c.nested_setting.get(k))
                .with_context(|| {
                    format!(
                        "adjust.json has no nested {scale} setting for fold {}",
                        f.index
                    )
                })?;
            logit_adjust::apply(&net, scale, &s.bias(&q))?;
        }
        logit_adjust::apply(&net, Scale::S1_1, &cand.fine.bias(&q))?;
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let opts = ExportOptions {
            scales: Some(vec![Scale::S1_1]),
            ..ExportOptions::default()
        };
        export_net(&net, &Provenance::of_checkpoint(&ckpt, &meta), out, &opts)?;
        Ok(())
    }

    /// Fold `k`'s held-out frames; an error if it has none.
    pub fn frames(&self, k: usize) -> Result<Vec<HeldOutFrame>> {
        let dims = GridDims::SEMANTIC_KITTI;
        let mut frames = Vec::new();
        for seq in &self.folds[k].test {
            let s = Sequence::in_root(&self.data.eval_root, seq);
            for id in list_frames(&s.voxels())? {
                let grid = read_packed(&s.voxel_file(&id, "bin"), dims)?;
                let (gt, _) =
                    load_ground_truth(&s.voxels(), &id, Scale::S1_1, Release::V1_1, dims)?;
                frames.push(HeldOutFrame { grid, gt });
            }
        }
        ensure!(
            !frames.is_empty(),
            "fold {} has no held-out frames",
            self.folds[k].index
        );
        Ok(frames)
    }
}

/// A stage's `NAME.json` in `dir`; an error says which run makes it.
pub(crate) fn read_stage<T: serde::de::DeserializeOwned>(dir: &Path, name: &str) -> Result<T> {
    let path = dir.join(format!("{name}.json"));
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "reading {}: run the job first (`trainer pipeline` with the same --out), then this",
            path.display()
        )
    })?;
    serde_json::from_slice(&bytes).with_context(|| {
        format!(
            "{} is not this build's: run the job's choices again (`trainer pipeline` with the same --out)",
            path.display()
        )
    })
}

/// An (IoU, mIoU) pair of fractions as the checks' tables print it, in percent.
pub fn pct((iou, miou): (f64, f64)) -> String {
    format!("{:.2} / {:.2}", 100.0 * iou, 100.0 * miou)
}

/// `a - b` of two (IoU, mIoU) pairs, signed, in percent points.
pub fn delta(a: (f64, f64), b: (f64, f64)) -> String {
    format!("{:+.2} / {:+.2}", 100.0 * (a.0 - b.0), 100.0 * (a.1 - b.1))
}

/// The mean over rows of a per-row (IoU, mIoU).
pub fn mean<R>(rows: &[R], f: impl Fn(&R) -> (f64, f64)) -> (f64, f64) {
    let n = rows.len().max(1) as f64;
    (
        rows.iter().map(|r| f(r).0).sum::<f64>() / n,
        rows.iter().map(|r| f(r).1).sum::<f64>() / n,
    )
}
