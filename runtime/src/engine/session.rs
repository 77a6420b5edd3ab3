//! Creating ONNX Runtime sessions: the builder settings from [`EngineOptions`], and the optimized-model
//! cache ([`EngineOptions::optimized_cache_dir`]) that lets later runs skip graph optimization, keyed by
//! the source graph's sha256 and checked against the digest stored beside each entry.

use super::graph_bytes::GraphBytes;
use super::ort_library::environment;
use super::{display_name, EngineOptions, Optimization};
use crate::error::{ort_failed, rejected, Context, Result};
use crate::fsutil::write_atomic;
use ort::session::builder::SessionBuilder;
use ort::session::Session;
use std::path::{Path, PathBuf};

pub(super) fn configure(
    path: &Path,
    options: &EngineOptions,
    level: Optimization,
) -> Result<SessionBuilder> {
    let env = environment(options.ort_library.as_deref())?;
    let name = display_name(path);
    let fail = |what: &str, e: String| {
        ort_failed!("{name}: cannot set {what} on the ONNX Runtime session: {e}")
    };
    let mut b = Session::builder(env).map_err(|e| fail("up a builder", e.to_string()))?;
    b = b
        .with_optimization_level(level.to_ort())
        .map_err(|e| fail("the optimization level", e.to_string()))?;
    if let Some(t) = options.threads {
        b = b
            .with_intra_threads(t)
            .map_err(|e| fail("the thread count", e.to_string()))?;
    }
    if let Some(spin) = options.spinning {
        b = b
            .with_intra_op_spinning(spin)
            .map_err(|e| fail("thread spinning", e.to_string()))?;
    }
    Ok(b)
}

/// Creates one session from the verified bytes, through the optimized-model cache when one is
/// configured.
pub(super) fn create_session(
    path: &Path,
    graph: &GraphBytes,
    options: &EngineOptions,
) -> Result<Session> {
    let name = display_name(path);
    let commit = |mut b: SessionBuilder, bytes: &[u8], what: &Path| {
        b.commit_from_memory(bytes)
            .map_err(|e| rejected!("ONNX Runtime cannot load {}: {e}", what.display()))
    };
    let Some(dir) = &options.optimized_cache_dir else {
        return commit(
            configure(path, options, options.optimization)?,
            &graph.bytes,
            path,
        );
    };
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the optimized-model cache {}", dir.display()))?;
    let cached = dir.join(cache_name(path, &graph.sha256, options.optimization));
    if let Some(bytes) = read_cached(&cached) {
        // Already optimized offline: optimizing again would only cost start-up time.
        return commit(
            configure(path, options, Optimization::Disable)?,
            &bytes,
            &cached,
        );
    }
    // ORT writes the optimized file itself, non-atomically; give it a private name, then store it and
    // its digest through `fsutil` (fsynced, renamed).
    let tmp = dir.join(format!(
        ".{}.tmp.{}",
        cached
            .file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default(),
        std::process::id()
    ));
    let b = configure(path, options, options.optimization)?
        .with_optimized_model_path(&tmp)
        .map_err(|e| ort_failed!("{name}: cannot set the optimized model path: {e}"))?;
    let session = commit(b, &graph.bytes, path);
    let stored = match (&session, std::fs::read(&tmp)) {
        (Ok(_), Ok(optimized)) => store_cached(&cached, &optimized),
        _ => Ok(()),
    };
    let _ = std::fs::remove_file(&tmp);
    stored?;
    session
}

/// The digest file beside a cached graph.
fn digest_path(cached: &Path) -> PathBuf {
    let mut name = cached.as_os_str().to_os_string();
    name.push(".sha256");
    PathBuf::from(name)
}

/// A cached optimized graph whose bytes match the digest stored beside it; anything else (missing,
/// cut short, edited, no digest) is a miss and is rebuilt.
fn read_cached(cached: &Path) -> Option<Vec<u8>> {
    let bytes = std::fs::read(cached).ok()?;
    let want = std::fs::read_to_string(digest_path(cached)).ok()?;
    (crate::manifest::sha256_hex(&bytes) == want.trim()).then_some(bytes)
}

fn store_cached(cached: &Path, optimized: &[u8]) -> Result<()> {
    let digest = crate::manifest::sha256_hex(optimized);
    write_atomic(cached, optimized)
        .with_context(|| format!("cannot store the optimized graph as {}", cached.display()))?;
    write_atomic(&digest_path(cached), format!("{digest}\n").as_bytes())
        .with_context(|| format!("cannot store the digest of {}", cached.display()))
}

/// Names a cached optimized graph after its source's stem, its optimization level and the sha256 of the
/// source's bytes, so a re-exported or swapped graph never picks up another graph's entry.
fn cache_name(path: &Path, sha256: &str, level: Optimization) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy())
        .unwrap_or_default();
    format!("{stem}.{}.{sha256}.opt.onnx", level.name())
}
