//! Shared helpers for the runtime's integration tests and benches: the gzip-compressed SemanticKITTI fixture,
//! the contract graphs and synthetic grids for them.
#![allow(dead_code)]

use std::io::Read;
use std::path::{Path, PathBuf};

pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/fixtures/semantickitti")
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

/// Times `f` `runs` times after a warm-up: `(median, min)` in ms. On a shared, loaded machine the
/// minimum is the closer estimate of the unloaded time. For the benches.
pub fn time_ms(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut wall: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let start = std::time::Instant::now();
            f();
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    wall.sort_by(f64::total_cmp);
    (wall[wall.len() / 2], wall[0])
}

/// Decompresses a fixture into `dir` under its plain name and returns the path.
pub fn fixture_file(dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, fixture_bytes(name)).unwrap();
    path
}

/// The tiny contract graphs written by `fixtures/make_contract_graph.py` (16x16x8 grid, every scale).
pub fn contract() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/fixtures/contract")
}

/// Voxels of the contract graphs' input grid.
pub const CONTRACT_GRID_LEN: usize = 16 * 16 * 8;

/// Deterministic packed 16x16x8 occupancy (256 bytes), roughly 10% occupied.
pub fn packed_grid(seed: u32) -> Vec<u8> {
    let mut x = seed.wrapping_mul(2_654_435_761) | 1;
    (0..CONTRACT_GRID_LEN / 8)
        .map(|_| {
            let mut b = 0u8;
            for bit in 0..8 {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                if x.is_multiple_of(10) {
                    b |= 1 << bit;
                }
            }
            b
        })
        .collect()
}

/// Every file below `dir`, recursively.
pub fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            v.extend(walk(&p));
        } else {
            v.push(p);
        }
    }
    v
}
