//! Crash-safe file writing shared by every writer in the project.
//!
//! A reader (or a crash) must never see half a file: data goes to a temporary file in the destination's
//! directory (same filesystem, so the final `rename` is atomic), is fsynced, and only then renamed over the
//! destination.

use crate::error::{bail, invalid, Context, Result};
use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| {
        w.write_all(bytes)
            .with_context(|| format!("writing {} bytes", bytes.len()))
    })
}

/// Streams a file to `path` atomically: `fill` writes the contents; the file appears only if it succeeds.
pub fn write_atomic_with<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    let dir = parent_dir(path);
    if !dir.is_dir() {
        bail!(invalid!(
            "cannot write {}: directory {} does not exist (create it first)",
            path.display(),
            dir.display()
        ));
    }
    let tmp = temp_path(path, &dir)?;
    let result = write_and_rename(path, &tmp, fill);
    if result.is_err() {
        // Best effort: never leave the temporary file behind; the original error is what matters.
        let _ = fs::remove_file(&tmp);
    }
    result
}

fn write_and_rename<F>(path: &Path, tmp: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    let file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(tmp)
        .with_context(|| {
            format!(
                "cannot create a temporary file {} to write {}: check that the directory is writable",
                tmp.display(),
                path.display()
            )
        })?;
    let mut w = BufWriter::new(file);
    fill(&mut w).with_context(|| format!("writing {}", path.display()))?;
    let file = w
        .into_inner()
        .map_err(|e| e.into_error())
        .with_context(|| format!("flushing {}", path.display()))?;
    file.sync_all()
        .with_context(|| format!("syncing {} to disk", path.display()))?;
    drop(file);
    fs::rename(tmp, path).with_context(|| {
        format!(
            "renaming {} to {} (is the destination a directory or read-only?)",
            tmp.display(),
            path.display()
        )
    })?;
    Ok(())
}

fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// A name unique within this process and across processes (pid), hidden so globs over the directory skip it.
fn temp_path(path: &Path, dir: &Path) -> Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = path
        .file_name()
        .ok_or_else(|| invalid!("cannot write {}: the path has no file name", path.display()))?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp_name = format!(
        ".{}.tmp.{}.{}",
        name.to_string_lossy(),
        std::process::id(),
        n
    );
    Ok(dir.join(tmp_name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_and_replaces() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        write_atomic(&p, b"hello").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"hello");
        write_atomic(&p, b"bye").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"bye");
        // No temporary files left behind.
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn failed_fill_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.bin");
        write_atomic(&p, b"old").unwrap();
        let err = write_atomic_with(&p, |w| {
            w.write_all(b"partial")?;
            bail!(invalid!("boom"))
        })
        .unwrap_err();
        assert!(format!("{err:#}").contains("boom"));
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn missing_dir_names_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("nope").join("c.bin");
        let err = format!("{:#}", write_atomic(&p, b"x").unwrap_err());
        assert!(
            err.contains("c.bin") && err.contains("does not exist"),
            "{err}"
        );
    }
}
