//! `manifest.json`: the index of an export directory, read by `lmsc_runtime::engine::Manifest`.

use anyhow::{Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

pub const MANIFEST_NAME: &str = "manifest.json";
pub const MANIFEST_FORMAT: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    /// "LMSCNet" or "LMSCNet-SS".
    pub model: String,
    pub grid_dims: [usize; 3],
    pub num_classes: usize,
    /// Coarsest scale first.
    pub graphs: Vec<ManifestGraph>,
    /// The checkpoint the graphs came from (absolute), when exported from a file.
    pub checkpoint: Option<String>,
    /// How the heads' 3D convolutions were lowered ("native" or "as-conv2d").
    pub conv3d: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestGraph {
    pub scale: String,
    pub file: String,
    /// Trainable parameters on this scale's inference path (the paper's per-scale count).
    pub params: usize,
    /// 2 x multiply-accumulates for one sample.
    pub gflops: f64,
    /// Of the graph file, so a copied models directory can be verified.
    pub sha256: String,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl Manifest {
    pub fn write(&self, dir: &Path) -> Result<()> {
        let mut json = serde_json::to_vec_pretty(self).context("serializing the manifest")?;
        json.push(b'\n');
        write_atomic(&dir.join(MANIFEST_NAME), &json)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_known_input() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
