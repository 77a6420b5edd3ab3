//! A run directory's layout and its JSON-lines log: one record per epoch, rewritten atomically after
//! each, so a resumed run and the pipeline's card read the same figures the loop wrote.

use anyhow::{Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::Scale;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

fn scale_1_1() -> String {
    Scale::S1_1.name().to_string()
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ScaleMetrics {
    pub scale: String,
    pub loss: f64,
    pub iou: f64,
    pub miou: f64,
}

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub lr: f64,
    pub train_loss: f64,
    pub train_samples: usize,
    pub train_seconds: f64,
    /// Completion IoU and mIoU of the train-mode outputs over the epoch (as the reference logs), at
    /// `train_scale`: 1:1, or the finest head a coarse epoch trained.
    pub train_iou: f64,
    pub train_miou: f64,
    #[serde(default = "scale_1_1")]
    pub train_scale: String,
    pub val: Vec<ScaleMetrics>,
    pub val_seconds: f64,
}

impl EpochRecord {
    pub fn val_at(&self, scale: Scale) -> Option<&ScaleMetrics> {
        self.val.iter().find(|m| m.scale == scale.name())
    }
}

/// The epoch records of a run's `metrics.jsonl` (none when it does not exist yet).
pub fn read_log(path: &Path) -> Result<Vec<EpochRecord>> {
    if !path.exists() {
        return Ok(vec![]);
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not an epoch record", path.display(), i + 1))
        })
        .collect()
}

pub(crate) fn write_log(path: &Path, records: &[EpochRecord]) -> Result<()> {
    let mut s = String::new();
    for r in records {
        s += &serde_json::to_string(r)?;
        s.push('\n');
    }
    Ok(write_atomic(path, s.as_bytes())?)
}

pub struct RunPaths {
    pub dir: PathBuf,
    pub options: PathBuf,
    pub log: PathBuf,
    pub last: PathBuf,
    pub best: PathBuf,
    pub curve: PathBuf,
}

impl RunPaths {
    pub fn new(dir: &Path) -> RunPaths {
        let ck = dir.join("checkpoints");
        RunPaths {
            dir: dir.to_path_buf(),
            options: dir.join("options.json"),
            log: dir.join("metrics.jsonl"),
            last: ck.join("last.safetensors"),
            best: ck.join("best.safetensors"),
            curve: dir.join("curve.png"),
        }
    }
}
