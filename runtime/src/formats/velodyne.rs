//! KITTI LiDAR scans (`velodyne/*.bin`: f32 LE x, y, z, remission) and SemanticKITTI per-point labels
//! (`labels/*.label`: u32 LE, semantic id in the low 16 bits, instance id in the high 16).

use super::{check_size, file_len, read_all, read_exact_size};
use crate::error::{bail, invalid, Result};
use crate::fsutil::write_atomic_with;
use std::io::Write;
use std::path::Path;

/// Bytes per point record in a scan file.
pub const POINT_BYTES: usize = 16;

/// Refuses a scan length that is not whole points or more points than the configured cap.
fn check_scan_len(len: u64, name: &Path) -> Result<()> {
    if !len.is_multiple_of(POINT_BYTES as u64) {
        bail!(invalid!(
            "{}: {len} bytes is not a multiple of {POINT_BYTES} (x, y, z, intensity as f32); \
             is this a KITTI velodyne .bin file?",
            name.display()
        ));
    }
    crate::limits::check_points(len / POINT_BYTES as u64, name.display())
}

/// Reads a scan as `[x, y, z, intensity]` per point.
pub fn read_scan(path: &Path) -> Result<Vec<[f32; 4]>> {
    let len = file_len(path)?;
    check_scan_len(len, path)?;
    parse_scan(&read_all(path, len as usize)?, path)
}

/// [`read_scan`] on the file's bytes in memory; `name` labels them in errors.
pub fn parse_scan(bytes: &[u8], name: &Path) -> Result<Vec<[f32; 4]>> {
    check_scan_len(bytes.len() as u64, name)?;
    Ok(bytes
        .chunks_exact(POINT_BYTES)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect())
}

/// Writes a scan in KITTI layout.
pub fn write_scan(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    write_atomic_with(path, |w| {
        for p in points {
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        Ok(())
    })
}

/// Bytes of `points` labels (u32 each), or an error when that does not fit in memory.
fn label_bytes(points: usize, name: &Path) -> Result<usize> {
    points.checked_mul(4).ok_or_else(|| {
        invalid!(
            "{}: {points} point labels do not fit in memory",
            name.display()
        )
    })
}

/// Reads per-point labels; the file must hold exactly one u32 per point of the matching scan.
pub fn read_point_labels(path: &Path, expected_points: usize) -> Result<Vec<u32>> {
    let what = format_args!("{expected_points} point labels (u32 each, one per scan point)");
    let bytes = read_exact_size(path, label_bytes(expected_points, path)?, what)?;
    parse_point_labels(&bytes, expected_points, path)
}

/// [`read_point_labels`] on the file's bytes in memory; `name` labels them in errors.
pub fn parse_point_labels(bytes: &[u8], expected_points: usize, name: &Path) -> Result<Vec<u32>> {
    let what = format_args!("{expected_points} point labels (u32 each, one per scan point)");
    check_size(
        name,
        bytes.len() as u64,
        label_bytes(expected_points, name)?,
        what,
    )?;
    Ok(bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Writes per-point labels.
pub fn write_point_labels(path: &Path, labels: &[u32]) -> Result<()> {
    write_atomic_with(path, |w| {
        for l in labels {
            w.write_all(&l.to_le_bytes())?;
        }
        Ok(())
    })
}

/// Raw semantic id of a point label (the instance id is dropped).
#[inline]
pub const fn semantic(label: u32) -> u16 {
    (label & 0xFFFF) as u16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_and_labels_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let pts = vec![[1.0, -2.5, 0.25, 0.5], [f32::MAX, 0.0, -0.0, 1.0]];
        let p = dir.path().join("s.bin");
        write_scan(&p, &pts).unwrap();
        assert_eq!(std::fs::metadata(&p).unwrap().len(), 32);
        assert_eq!(read_scan(&p).unwrap(), pts);
        let labs = vec![(7u32 << 16) | 10, 252];
        let q = dir.path().join("s.label");
        write_point_labels(&q, &labs).unwrap();
        assert_eq!(read_point_labels(&q, 2).unwrap(), labs);
        assert_eq!(semantic(labs[0]), 10);
        let e = format!("{:#}", read_point_labels(&q, 3).unwrap_err());
        assert!(
            e.contains("s.label") && e.contains("expected 12 bytes") && e.contains("found 8"),
            "{e}"
        );
    }

    #[test]
    fn scan_size_must_be_multiple_of_16() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.bin");
        std::fs::write(&p, [0u8; 20]).unwrap();
        let e = format!("{:#}", read_scan(&p).unwrap_err());
        assert!(e.contains("bad.bin") && e.contains("multiple of 16"), "{e}");
    }
}
