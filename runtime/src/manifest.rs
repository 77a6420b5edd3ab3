//! `manifest.json`, the index of a models directory: written by the trainer's exporter, read by the
//! engine. One definition for both sides, so they cannot drift apart.

use crate::error::{bail, ensure, rejected, Context, Result};
use crate::fsutil::write_atomic;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const MANIFEST_NAME: &str = "manifest.json";
/// The manifest format written and the only one read.
pub const MANIFEST_FORMAT: u32 = 1;
/// A manifest far larger than this is not ours; refuse it before reading it into memory.
const MAX_MANIFEST_BYTES: u64 = 1 << 20;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    /// "LMSCNet" or "LMSCNet-SS".
    pub model: String,
    pub grid_dims: [usize; 3],
    pub num_classes: usize,
    /// Coarsest scale first.
    pub graphs: Vec<ManifestGraph>,
    /// The checkpoint the graphs came from; relative paths are relative to the models directory.
    #[serde(default)]
    pub checkpoint: Option<PathBuf>,
    /// How the heads' 3D convolutions were lowered ("native" or "as-conv2d").
    #[serde(default)]
    pub conv3d: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestGraph {
    pub scale: String,
    /// Relative to the models directory.
    pub file: PathBuf,
    /// Trainable parameters on this scale's inference path (the paper's per-scale count).
    #[serde(default)]
    pub params: Option<u64>,
    /// 2 x multiply-accumulates for one sample.
    #[serde(default)]
    pub gflops: Option<f64>,
    /// Of the graph file, so a copied models directory can be verified.
    #[serde(default)]
    pub sha256: Option<String>,
}

/// Whether `s` is a sha256 digest as hex: 64 ASCII hex digits (either case).
pub fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

/// The digest `manifest.json` records per graph, lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Refuses a manifest far larger than ours before it is read or parsed.
fn check_len(len: u64, path: &Path) -> Result<()> {
    ensure!(
        len <= MAX_MANIFEST_BYTES,
        rejected!("{} is {len} bytes; an LMSC manifest is a few hundred bytes: is this the right directory?",
        path.display()));
    Ok(())
}

impl Manifest {
    /// Reads and checks `dir/manifest.json`.
    pub fn read(dir: &Path) -> Result<Manifest> {
        let path = dir.join(MANIFEST_NAME);
        let len = std::fs::metadata(&path)
            .with_context(|| format!("cannot read {}", path.display()))?
            .len();
        check_len(len, &path)?;
        let bytes =
            std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        Manifest::parse(&bytes, &path)
    }

    /// [`Manifest::read`] on the file's bytes in memory; `path` labels them in errors.
    pub fn parse(bytes: &[u8], path: &Path) -> Result<Manifest> {
        check_len(bytes.len() as u64, path)?;
        let m: Manifest = serde_json::from_slice(bytes).with_context(|| {
            format!(
                "{} is not an LMSC manifest (expected {{\"format\": 1, \"grid_dims\": [..], \"graphs\": [..]}})",
                path.display()
            )
        })?;
        ensure!(
            m.format == MANIFEST_FORMAT,
            rejected!("{}: manifest format {} is not supported (this runtime reads format {MANIFEST_FORMAT}); re-export \
             the models or update lmsc-runtime",
            path.display(),
            m.format));
        ensure!(
            !m.graphs.is_empty(),
            rejected!("{}: the manifest lists no graphs", path.display())
        );
        // Checked before any use, so a digest is only ever compared or printed as 64 ASCII hex digits.
        for g in &m.graphs {
            if let Some(d) = g.sha256.as_deref().filter(|d| !is_sha256_hex(d)) {
                let shown: String = d.chars().take(16).collect();
                let more = if d.chars().count() > 16 { "..." } else { "" };
                bail!(rejected!(
                    "{}: the sha256 of {} ({shown:?}{more}) is not 64 hexadecimal digits: the manifest \
                     was edited or damaged; restore it or re-export the models",
                    path.display(),
                    g.file.display()
                ));
            }
        }
        Ok(m)
    }

    /// Writes `dir/manifest.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let mut json = serde_json::to_vec_pretty(self).context("serializing the manifest")?;
        json.push(b'\n');
        write_atomic(&dir.join(MANIFEST_NAME), &json)
    }

    /// The checkpoint path, resolved against the models directory when relative.
    pub fn checkpoint_in(&self, dir: &Path) -> Option<PathBuf> {
        self.checkpoint.as_ref().map(|c| {
            if c.is_absolute() {
                c.clone()
            } else {
                dir.join(c)
            }
        })
    }
}
