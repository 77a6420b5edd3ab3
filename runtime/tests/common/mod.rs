//! Shared helpers for the runtime's integration tests and benches: the gzip-compressed SemanticKITTI fixture.
#![allow(dead_code)]

use std::io::Read;
use std::path::{Path, PathBuf};

pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/semantickitti")
}

/// Decompressed bytes of `tests/fixtures/semantickitti/<name>.gz`.
pub fn fixture_bytes(name: &str) -> Vec<u8> {
    let path = fixture_dir().join(format!("{name}.gz"));
    let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(file)
        .read_to_end(&mut out)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    out
}

/// Decompresses a fixture into `dir` under its plain name and returns the path.
pub fn fixture_file(dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, fixture_bytes(name)).unwrap();
    path
}
