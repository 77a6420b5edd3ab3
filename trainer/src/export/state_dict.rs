//! The weights as a PyTorch `state_dict` in safetensors form: reference key names, float32 parameters
//! and running statistics, plus the int64 `num_batches_tracked` buffer of every BatchNorm, so the
//! reference model loads it with `load_state_dict(strict=True)`.

use crate::model::graph::Op;
use crate::model::Net;
use anyhow::{anyhow, ensure, Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use safetensors::tensor::{Dtype, TensorView};
use std::path::Path;
use tch::Kind;

/// Writes every parameter and buffer of `net` to `path`.
///
/// tch's BatchNorm does not count batches, so `num_batches_tracked` is written as `batches`. PyTorch reads
/// it only when BatchNorm momentum is None (cumulative averaging); the reference uses momentum 0.1.
pub fn write(net: &Net, path: &Path, batches: i64) -> Result<()> {
    let mut blobs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for spec in net.graph.all_params() {
        let t = net.param(&spec.name)?;
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        ensure!(
            shape == spec.shape,
            "parameter {} has shape {shape:?}, the network graph expects {:?}",
            spec.name,
            spec.shape
        );
        let flat = t.flatten(0, -1).to_kind(Kind::Float);
        let values =
            Vec::<f32>::try_from(&flat).with_context(|| format!("reading {}", spec.name))?;
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        blobs.push((spec.name, Dtype::F32, shape, bytes));
    }
    for node in &net.graph.nodes {
        if matches!(node.op, Op::BatchNorm3d { .. }) {
            blobs.push((
                format!("{}.num_batches_tracked", node.name),
                Dtype::I64,
                vec![],
                batches.to_le_bytes().to_vec(),
            ));
        }
    }
    let views = blobs
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.as_str(), v))
                .map_err(|e| anyhow!("{name}: {e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut info = std::collections::HashMap::new();
    info.insert("format".to_string(), "pt".to_string());
    info.insert(
        "lmsc.model".to_string(),
        net.config.variant.name().to_string(),
    );
    let bytes = safetensors::tensor::serialize(views, Some(info))
        .map_err(|e| anyhow!("serializing the state dict for {}: {e}", path.display()))?;
    Ok(write_atomic(path, &bytes)?)
}
