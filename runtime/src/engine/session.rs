//! Creating ONNX Runtime sessions: the builder settings from [`EngineOptions`], and the optimized-model
//! cache ([`EngineOptions::optimized_cache_dir`]) that lets later runs skip graph optimization.

use super::ort_library::environment;
use super::{display_name, EngineOptions, Optimization};
use crate::error::{ort_failed, rejected, Context, Result};
use ort::session::builder::SessionBuilder;
use ort::session::Session;
use std::path::Path;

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

/// Creates one session, through the optimized-model cache when one is configured.
pub(super) fn create_session(path: &Path, options: &EngineOptions) -> Result<Session> {
    let name = display_name(path);
    let commit = |mut b: SessionBuilder, file: &Path| {
        b.commit_from_file(file)
            .map_err(|e| rejected!("ONNX Runtime cannot load {}: {e}", file.display()))
    };
    let Some(dir) = &options.optimized_cache_dir else {
        return commit(configure(path, options, options.optimization)?, path);
    };
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the optimized-model cache {}", dir.display()))?;
    let cached = dir.join(cache_name(path, options.optimization)?);
    if cached.is_file() {
        // Already optimized offline: optimizing again would only cost start-up time.
        return commit(configure(path, options, Optimization::Disable)?, &cached);
    }
    // ORT writes the optimized file itself, non-atomically; give it a private name and rename when done.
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
    let session = commit(b, path);
    if session.is_ok() && tmp.is_file() {
        std::fs::rename(&tmp, &cached)
            .with_context(|| format!("cannot store the optimized graph as {}", cached.display()))?;
    } else {
        let _ = std::fs::remove_file(&tmp);
    }
    session
}

/// Names a cached optimized graph after its source file, size, modification time and optimization level, so
/// re-exported graphs never pick up a stale cache entry.
fn cache_name(path: &Path, level: Optimization) -> Result<String> {
    let meta =
        std::fs::metadata(path).with_context(|| format!("cannot stat {}", path.display()))?;
    let mtime = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy())
        .unwrap_or_default();
    Ok(format!(
        "{stem}.{}.{}-{mtime}.opt.onnx",
        level.name(),
        meta.len()
    ))
}
