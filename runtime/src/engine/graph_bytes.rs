//! A graph file's bytes, read once and hashed: what ONNX Runtime and the native kernels get.

use crate::error::{Context, Result};
use std::path::Path;

/// A graph file read once: ONNX Runtime and the native kernels get these very bytes, the ones hashed, so
/// a file swapped after the check never runs.
pub(super) struct GraphBytes {
    pub(super) bytes: Vec<u8>,
    /// Lower-case hex sha256 of `bytes`.
    pub(super) sha256: String,
}

impl GraphBytes {
    pub(super) fn read(file: &Path) -> Result<GraphBytes> {
        let bytes =
            std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
        let sha256 = crate::manifest::sha256_hex(&bytes);
        Ok(GraphBytes { bytes, sha256 })
    }
}
