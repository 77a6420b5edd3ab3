//! Checkpoints: `NAME.safetensors` (every parameter and buffer under its reference state-dict key)
//! plus `NAME.json` beside it (model config and training state). Both are written atomically, the
//! weights first, so a reader that finds the JSON always finds complete weights.

use crate::model::{ModelConfig, Net};
use anyhow::{bail, Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: u32,
    pub model: ModelConfig,
    /// Epochs completed when this was written.
    pub epoch: usize,
    /// Learning rate for the next epoch.
    pub lr: f64,
    /// Best validation 1:1 mIoU so far, and the epoch it was reached.
    pub best_miou: f64,
    pub best_epoch: usize,
    /// Free-form description of the run (data, schedule, metrics), copied into exported graphs.
    #[serde(default)]
    pub run: serde_json::Value,
}

pub const FORMAT: u32 = 1;

/// The JSON path that belongs to a weights path (`x/best.safetensors` -> `x/best.json`).
pub fn meta_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// Writes weights (plus `extra` tensors such as the optimizer state, in the same file) and the JSON.
pub fn save(
    net: &Net,
    weights: &Path,
    meta: &CheckpointMeta,
    extra: &[(String, Tensor)],
) -> Result<()> {
    let tmp = weights.with_extension("safetensors.tmp");
    let mut named: Vec<(String, Tensor)> = net.vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.extend(extra.iter().map(|(n, t)| (n.clone(), t.shallow_clone())));
    Tensor::write_safetensors(&named, &tmp)
        .with_context(|| format!("writing checkpoint weights {}", tmp.display()))?;
    std::fs::rename(&tmp, weights)
        .with_context(|| format!("renaming {} into place", tmp.display()))?;
    let json = serde_json::to_vec_pretty(meta)?;
    write_atomic(&meta_path(weights), &json)
}

pub fn read_meta(weights: &Path) -> Result<CheckpointMeta> {
    let mp = meta_path(weights);
    let text = std::fs::read(&mp).with_context(|| {
        format!(
            "reading {} (every checkpoint .safetensors needs its .json beside it)",
            mp.display()
        )
    })?;
    let meta: CheckpointMeta = serde_json::from_slice(&text)
        .with_context(|| format!("{} is not a trainer checkpoint state", mp.display()))?;
    if meta.format != FORMAT {
        bail!(
            "{}: checkpoint format {} but this trainer reads format {FORMAT}",
            mp.display(),
            meta.format
        );
    }
    Ok(meta)
}

/// Loads a checkpoint written by [`save`] (or converted from a reference `.pth` by
/// `scripts/convert_reference_checkpoint.py`).
pub fn load(weights: &Path, device: Device) -> Result<(Net, CheckpointMeta)> {
    let meta = read_meta(weights)?;
    let mut net = Net::new(meta.model, device)?;
    net.vs.load(weights).with_context(|| {
        format!(
            "loading {} into a {} network: the weights do not match",
            weights.display(),
            meta.model.variant.name()
        )
    })?;
    Ok((net, meta))
}

/// Every tensor in a checkpoint file by name (weights and any extra state).
pub fn read_tensors(weights: &Path) -> Result<HashMap<String, Tensor>> {
    Ok(Tensor::read_safetensors(weights)
        .with_context(|| format!("reading {}", weights.display()))?
        .into_iter()
        .collect())
}
