//! Readers and writers for the SemanticKITTI files this project touches. Every reader checks the file size
//! against what the caller expects *before* allocating, so a wrong or hostile file gives a clear error
//! instead of garbage or an out-of-memory abort; every writer goes through [`crate::fsutil`].
//!
//! Each reader is a `parse_*` function on bytes in memory (a message, a fuzzer's input) with a
//! `read_*` beside it that checks the file's size, reads it and calls the same parser; `name`
//! arguments only label the bytes in error messages.

pub mod npy;
pub mod pcd;
pub mod pointcloud2;
pub mod poses;
pub mod velodyne;
pub mod voxel;

use crate::error::{bail, invalid, Context, Result};
use std::fmt::Display;
use std::fs::File;
use std::io::Read;
use std::path::Path;

/// Size of a file in bytes, with an error that names it.
pub(crate) fn file_len(path: &Path) -> Result<u64> {
    let meta = std::fs::metadata(path)
        .with_context(|| format!("cannot open {}: does the file exist?", path.display()))?;
    if !meta.is_file() {
        bail!(invalid!("{} is not a regular file", path.display()));
    }
    Ok(meta.len())
}

/// Checks that `found` bytes (of a file, or of bytes in memory named `name`) are the `expected`;
/// `what` completes "expected N bytes for ...".
pub(crate) fn check_size(
    name: &Path,
    found: u64,
    expected: usize,
    what: impl Display,
) -> Result<()> {
    if found != expected as u64 {
        bail!(invalid!(
            "{}: expected {expected} bytes for {what}, found {found}",
            name.display()
        ));
    }
    Ok(())
}

/// Reads a whole file that must be exactly `expected` bytes; `what` completes "expected N bytes for ...".
pub(crate) fn read_exact_size(path: &Path, expected: usize, what: impl Display) -> Result<Vec<u8>> {
    check_size(path, file_len(path)?, expected, what)?;
    read_all(path, expected)
}

/// Reads a file whose size the caller has already validated.
pub(crate) fn read_all(path: &Path, len: usize) -> Result<Vec<u8>> {
    let mut f = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut buf = Vec::with_capacity(len);
    f.read_to_end(&mut buf)
        .with_context(|| format!("reading {}", path.display()))?;
    if buf.len() != len {
        bail!(invalid!(
            "{}: file changed while reading (expected {len} bytes, read {})",
            path.display(),
            buf.len()
        ));
    }
    Ok(buf)
}
