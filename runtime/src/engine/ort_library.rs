//! Finding and loading `libonnxruntime.so`, once per process.

use super::trust::check_trusted;
use crate::error::{bail, ensure, ort_failed, Result};
use ort::environment::Environment;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

/// The ONNX Runtime environment is process-global (ORT allows exactly one), so it lives here for the
/// life of the process and every engine shares it.
static ENVIRONMENT: OnceLock<(Environment, PathBuf)> = OnceLock::new();
static ENVIRONMENT_INIT: Mutex<()> = Mutex::new(());

/// Loads ONNX Runtime (once per process) and returns the shared environment.
pub fn environment(explicit: Option<&Path>) -> Result<&'static Environment> {
    if let Some((env, _)) = ENVIRONMENT.get() {
        return Ok(env);
    }
    let _guard = ENVIRONMENT_INIT.lock().map_err(|_| {
        ort_failed!("a previous ONNX Runtime initialisation panicked; restart the process")
    })?;
    if let Some((env, _)) = ENVIRONMENT.get() {
        return Ok(env);
    }
    let lib = find_ort_library(explicit)?;
    let builder = ort::init_from(&lib).map_err(|e| {
        ort_failed!(
            "cannot load ONNX Runtime from {}: {e}. Run `bash scripts/setup.sh` in the LMSC workspace or set \
             ORT_DYLIB_PATH to a libonnxruntime.so of version 1.31",
            lib.display()
        )
    })?;
    let env = builder.with_name("lmsc").build().map_err(|e| {
        ort_failed!(
            "cannot create the ONNX Runtime environment ({}): {e}",
            lib.display()
        )
    })?;
    let stored = ENVIRONMENT.get_or_init(|| (env, lib));
    Ok(&stored.0)
}

/// The ONNX Runtime library this process loaded, once an engine has been opened.
pub fn loaded_ort_library() -> Option<&'static Path> {
    ENVIRONMENT.get().map(|(_, p)| p.as_path())
}

/// Where [`locate_ort_library`] found the library.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OrtSource {
    /// `EngineOptions::ort_library` (`--ort-library`, the C option, the nodes' parameter).
    Explicit,
    /// The `ORT_DYLIB_PATH` environment variable.
    Env,
    /// `.lmsc/libonnxruntime.so` in a directory above the running executable (a checkout's build).
    BesideExecutable,
    /// The set-up cache's venv (`$LMSC_CACHE`, `$XDG_CACHE_HOME/lmsc` or `~/.cache/lmsc`).
    Cache,
}

impl OrtSource {
    pub const fn describe(self) -> &'static str {
        match self {
            OrtSource::Explicit => "the ort_library option",
            OrtSource::Env => "ORT_DYLIB_PATH",
            OrtSource::BesideExecutable => ".lmsc/ above the executable",
            OrtSource::Cache => "the LMSC set-up cache",
        }
    }
}

/// Finds `libonnxruntime.so` (see [`locate_ort_library`]), refusing one that others could have written.
pub fn find_ort_library(explicit: Option<&Path>) -> Result<PathBuf> {
    locate_ort_library(explicit).map(|(p, _)| p)
}

/// Finds `libonnxruntime.so` in explicit places only: the explicit path, else `ORT_DYLIB_PATH`, else
/// `.lmsc/libonnxruntime.so` in a directory above the executable (what `scripts/setup.sh` creates in a
/// checkout), else the cached venv (`$LMSC_CACHE`, `$XDG_CACHE_HOME/lmsc` or `~/.cache/lmsc`). Never the
/// working directory or its parents: whoever can write there would choose the code this process runs.
/// The first place found is checked like ssh checks its keys (`trust`): a library, or a directory on its
/// path, that group or others may write is refused, unless `LMSC_ALLOW_UNSAFE_ORT=1`.
pub fn locate_ort_library(explicit: Option<&Path>) -> Result<(PathBuf, OrtSource)> {
    let (p, source) = search(explicit)?;
    check_trusted(&p)?;
    Ok((p, source))
}

fn search(explicit: Option<&Path>) -> Result<(PathBuf, OrtSource)> {
    const FIX: &str =
        "run `bash scripts/setup.sh` in the LMSC workspace (it installs onnxruntime and links \
                       .lmsc/libonnxruntime.so) or set ORT_DYLIB_PATH=/path/to/libonnxruntime.so";
    if let Some(p) = explicit {
        ensure!(
            p.is_file(),
            ort_failed!("ONNX Runtime library {} does not exist; {FIX}", p.display())
        );
        return Ok((p.to_path_buf(), OrtSource::Explicit));
    }
    if let Some(v) = std::env::var_os("ORT_DYLIB_PATH").filter(|v| !v.is_empty()) {
        let p = PathBuf::from(v);
        ensure!(
            p.is_file(),
            ort_failed!(
                "ORT_DYLIB_PATH={} does not exist (a dangling .lmsc link?); {FIX}",
                p.display()
            )
        );
        return Ok((p, OrtSource::Env));
    }
    let mut looked = Vec::new();
    if let Some(start) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        for dir in start.ancestors() {
            let p = dir.join(".lmsc").join("libonnxruntime.so");
            if p.is_file() {
                return Ok((p, OrtSource::BesideExecutable));
            }
        }
        looked.push(format!("{}/**/.lmsc/libonnxruntime.so", start.display()));
    }
    let cache = std::env::var_os("LMSC_CACHE")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("XDG_CACHE_HOME").map(|x| PathBuf::from(x).join("lmsc")))
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache").join("lmsc")));
    if let Some(cache) = cache {
        let lib = cache.join("venv").join("lib");
        if let Some(found) = venv_ort_library(&lib) {
            return Ok((found, OrtSource::Cache));
        }
        looked.push(format!(
            "{}/python*/site-packages/onnxruntime/capi",
            lib.display()
        ));
    }
    bail!(ort_failed!(
        "ONNX Runtime shared library not found (ORT_DYLIB_PATH is not set; looked in {}); {FIX}",
        looked.join(", ")
    ))
}

fn venv_ort_library(lib: &Path) -> Option<PathBuf> {
    let pythons = std::fs::read_dir(lib).ok()?;
    for py in pythons.flatten() {
        let capi = py
            .path()
            .join("site-packages")
            .join("onnxruntime")
            .join("capi");
        let Ok(entries) = std::fs::read_dir(&capi) else {
            continue;
        };
        let mut libs: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("libonnxruntime.so"))
            })
            .collect();
        libs.sort();
        if let Some(p) = libs.pop() {
            return Some(p);
        }
    }
    None
}
