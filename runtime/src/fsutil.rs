//! Crash-safe file writing shared by every writer in the project.
//!
//! A reader (or a crash) must never see half a file: data goes to a temporary file in the destination's
//! directory (same filesystem, so the final `rename` is atomic) under a name no other writer picks (pid,
//! counter, random), is fsynced, and only then renamed over the destination; the directory is fsynced
//! after the rename, so after a power cut the new name is there too (a rename lives in the directory).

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

/// For writers that insist on writing a path themselves (libtorch's safetensors, ONNX Runtime's
/// optimized graph): `write` fills a unique temporary path in `path`'s directory, which is then fsynced,
/// renamed over `path`, and the directory fsynced. On failure the temporary file is removed.
pub fn write_atomic_via<E: From<crate::Error>>(
    path: &Path,
    write: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let dir = parent_dir(path);
    let tmp = temp_path(path, &dir)?;
    let done = write(&tmp).and_then(|()| {
        File::open(&tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("syncing {} to disk", tmp.display()))?;
        fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
        Ok(sync_dir(&dir)?)
    });
    if done.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    done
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
    sync_dir(&parent_dir(path))
}

/// Fsyncs a directory, making a rename or a new name in it durable.
pub fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("syncing directory {} to disk", dir.display()))
}

fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// A name unique within this process (counter) and across processes (pid, and a random part for pid
/// namespaces: two containers' pid 1 may share a directory), hidden so globs over the directory skip it.
/// `create_new` refuses a name that exists all the same.
pub fn temp_path(path: &Path, dir: &Path) -> Result<PathBuf> {
    use std::hash::{BuildHasher, Hasher};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = path
        .file_name()
        .ok_or_else(|| invalid!("cannot write {}: the path has no file name", path.display()))?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    // RandomState is seeded from the OS per process and advanced per instance.
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(n);
    let tmp_name = format!(
        ".{}.tmp.{}.{}.{:016x}",
        name.to_string_lossy(),
        std::process::id(),
        n,
        h.finish()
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
    fn temporary_names_differ_between_calls() {
        let dir = Path::new("/d");
        let a = temp_path(Path::new("/d/x.bin"), dir).unwrap();
        let b = temp_path(Path::new("/d/x.bin"), dir).unwrap();
        assert_ne!(a, b);
        let name = a.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            name.starts_with(".x.bin.tmp.") && name.contains(&std::process::id().to_string()),
            "{name}"
        );
    }

    #[test]
    fn many_threads_write_one_file_and_it_is_always_whole() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("shared.bin");
        std::thread::scope(|s| {
            for t in 0..4u8 {
                let p = &p;
                s.spawn(move || {
                    for _ in 0..20 {
                        write_atomic(p, &[t; 4096]).unwrap();
                    }
                });
            }
        });
        let got = fs::read(&p).unwrap();
        assert_eq!(got.len(), 4096);
        assert!(got.iter().all(|&b| b == got[0]));
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_writer_of_its_own_path_gets_a_fresh_temporary_and_the_rename() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        write_atomic_via(&p, |tmp| {
            assert_ne!(tmp, p.as_path());
            assert!(!tmp.exists());
            fs::write(tmp, b"weights").context("test write")
        })
        .unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"weights");
        let err = write_atomic_via(&p, |tmp| -> Result<()> {
            fs::write(tmp, b"half").context("test write")?;
            bail!(invalid!("killed"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("killed"));
        assert_eq!(fs::read(&p).unwrap(), b"weights");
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
