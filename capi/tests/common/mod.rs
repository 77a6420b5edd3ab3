//! Shared by the C API tests: the real fixture scan, the committed models and a padded PointCloud2 layout.
#![allow(dead_code)]

use std::io::Read;
use std::path::{Path, PathBuf};

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The committed default graphs.
pub fn models() -> PathBuf {
    repo().join("models")
}

/// The tiny 16x16x8 contract graphs of the runtime's tests.
pub fn contract() -> PathBuf {
    repo().join("runtime/tests/fixtures/contract")
}

/// Bytes of a real SemanticKITTI scan (`000000` or `000005`): f32 LE x, y, z, remission per point.
pub fn scan_bytes(frame: &str) -> Vec<u8> {
    let path = repo().join(format!(
        "runtime/tests/fixtures/semantickitti/{frame}.bin.gz"
    ));
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(std::fs::File::open(&path).unwrap())
        .read_to_end(&mut out)
        .unwrap();
    out
}

pub fn scan(frame: &str) -> Vec<[f32; 4]> {
    scan_bytes(frame)
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap());
            [f(0), f(1), f(2), f(3)]
        })
        .collect()
}

/// The layout the C++ example uses: x, y, z float32, 4 bytes padding, intensity float32 at 16, ring
/// uint16 at 20, 32-byte points (a Velodyne ROS driver's shape).
pub const POINT_STEP: usize = 32;

pub fn padded_cloud(points: &[[f32; 4]]) -> Vec<u8> {
    let mut data = vec![0u8; points.len() * POINT_STEP];
    for (p, out) in points.iter().zip(data.chunks_exact_mut(POINT_STEP)) {
        for (i, o) in [0usize, 4, 8].into_iter().enumerate() {
            out[o..o + 4].copy_from_slice(&p[i].to_le_bytes());
        }
        out[16..20].copy_from_slice(&p[3].to_le_bytes());
        out[20..22].copy_from_slice(&7u16.to_le_bytes());
    }
    data
}
