//! Checkpoints: `NAME.safetensors` (every parameter and buffer under its reference state-dict key)
//! plus `NAME.json` beside it (model config and training state). Both are written atomically through
//! `lmsc_runtime::fsutil` (unique temporary, fsync of file and directory), the weights first, so a
//! reader that finds the JSON always finds complete weights.

use crate::model::{Fusion, ModelConfig, Net};
use anyhow::{anyhow, bail, Context, Result};
use lmsc_runtime::fsutil::{write_atomic, write_atomic_via};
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
    /// Coarse heads fused into the 1:1 output of the deployed network ([`crate::model::fusion`]);
    /// [`load`] applies it. Absent in training checkpoints.
    #[serde(default, skip_serializing_if = "Fusion::is_identity")]
    pub fusion: Fusion,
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
    let mut named: Vec<(String, Tensor)> = net.vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.extend(extra.iter().map(|(n, t)| (n.clone(), t.shallow_clone())));
    // A temporary name of its own (two runs in one directory never share one), fsynced, renamed, the
    // directory fsynced: after a kill or a power cut the weights are the old ones or the new ones.
    write_atomic_via(weights, |tmp| {
        Tensor::write_safetensors(&named, tmp)
            .with_context(|| format!("writing checkpoint weights {}", tmp.display()))
    })?;
    let json = serde_json::to_vec_pretty(meta)?;
    Ok(write_atomic(&meta_path(weights), &json)?)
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

/// Refuses, in one line, a file that is not safetensors: libtorch would otherwise answer with a
/// C++ backtrace.
fn ensure_safetensors(weights: &Path) -> Result<()> {
    let bytes = std::fs::read(weights)
        .with_context(|| format!("cannot read checkpoint {}", weights.display()))?;
    safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| {
        anyhow!(
            "{} is not a safetensors checkpoint ({e}); pass the NAME.safetensors file the trainer \
             wrote (NAME.json sits beside it)",
            weights.display()
        )
    })?;
    Ok(())
}

/// libtorch's messages carry a C++ backtrace after the first line; a user needs the first.
fn short(e: tch::TchError) -> anyhow::Error {
    let text = e.to_string();
    anyhow!("{}", text.lines().next().unwrap_or("libtorch error").trim())
}

/// Loads a checkpoint written by [`save`] (or converted from a reference `.pth` by
/// `scripts/convert_reference_checkpoint.py`).
pub fn load(weights: &Path, device: Device) -> Result<(Net, CheckpointMeta)> {
    ensure_safetensors(weights)?;
    let meta = read_meta(weights)?;
    let mut net = Net::new(meta.model, device)?;
    net.vs.load(weights).map_err(short).with_context(|| {
        format!(
            "loading {} into a {} network: the weights do not match",
            weights.display(),
            meta.model.variant.name()
        )
    })?;
    net.set_fusion(meta.fusion.clone())
        .with_context(|| format!("{}: the fusion it names", meta_path(weights).display()))?;
    Ok((net, meta))
}

/// Every tensor in a checkpoint file by name (weights and any extra state).
pub fn read_tensors(weights: &Path) -> Result<HashMap<String, Tensor>> {
    ensure_safetensors(weights)?;
    Ok(Tensor::read_safetensors(weights)
        .map_err(short)
        .with_context(|| format!("reading {}", weights.display()))?
        .into_iter()
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The deployed network's fusion travels with its weights, and a checkpoint without one loads
    /// plain.
    #[test]
    fn a_checkpoint_keeps_its_fusion() {
        use crate::model::Variant;
        use lmsc_runtime::grid::{GridDims, Scale};
        let dir = tempfile::tempdir().unwrap();
        let cfg = ModelConfig {
            grid: GridDims::new(16, 16, 8),
            num_classes: 20,
            variant: Variant::Multiscale,
        };
        let net = Net::new(cfg, Device::Cpu).unwrap();
        let fusion = Fusion::new(&[(Scale::S1_2, 1.5), (Scale::S1_4, 0.5)]);
        let mut meta = CheckpointMeta {
            format: FORMAT,
            model: cfg,
            epoch: 1,
            lr: 1e-3,
            best_miou: 0.0,
            best_epoch: 0,
            run: serde_json::Value::Null,
            fusion: fusion.clone(),
        };
        let fused = dir.path().join("fused.safetensors");
        save(&net, &fused, &meta, &[]).unwrap();
        let (back, m) = load(&fused, Device::Cpu).unwrap();
        assert_eq!((back.fusion(), &m.fusion), (&fusion, &fusion));
        assert_ne!(back.graph.nodes.len(), net.graph.nodes.len());
        meta.fusion = Fusion::default();
        let plain = dir.path().join("plain.safetensors");
        save(&net, &plain, &meta, &[]).unwrap();
        let text = std::fs::read_to_string(meta_path(&plain)).unwrap();
        assert!(!text.contains("fusion"), "{text}");
        assert!(load(&plain, Device::Cpu).unwrap().0.fusion().is_identity());
    }

    #[test]
    fn a_file_that_is_not_safetensors_is_refused_in_one_line() {
        let dir = tempfile::tempdir().unwrap();
        let weights = dir.path().join("x.safetensors");
        std::fs::write(&weights, br#"{"not": "weights"}"#).unwrap();
        std::fs::write(meta_path(&weights), b"{}").unwrap();
        let json = dir.path().join("run.json");
        std::fs::write(&json, br#"{"format": 1}"#).unwrap();
        for err in [
            load(&weights, Device::Cpu).err().unwrap(),
            read_tensors(&weights).err().unwrap(),
            load(&json, Device::Cpu).err().unwrap(),
        ] {
            let text = format!("{err:#}");
            assert!(text.contains("is not a safetensors checkpoint"), "{text}");
            assert_eq!(text.lines().count(), 1, "{text}");
        }
    }
}
