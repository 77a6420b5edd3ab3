//! KITTI text files: `poses.txt` (one row-major 3x4 `[R | t]` per line) and `calib.txt` (`NAME: v1 .. v12`,
//! of which only `Tr`, velodyne -> cam0, is used here).

use super::file_len;
use crate::error::{bail, invalid, Context, Result};
use crate::fsutil::write_atomic_with;
use std::io::Write;
use std::path::Path;

/// A rigid transform as a homogeneous 4x4 matrix, row-major.
pub type Mat4 = [[f64; 4]; 4];

/// Largest text file we read whole; KITTI's longest `poses.txt` is ~0.5 MB.
const MAX_TEXT_BYTES: u64 = 256 << 20;

/// Calibration of one sequence.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Calib {
    /// Velodyne frame -> left grey camera (cam0) frame.
    pub tr: Mat4,
}

/// A KITTI text file's bytes, read after its size was checked against [`MAX_TEXT_BYTES`].
fn read_text(path: &Path) -> Result<Vec<u8>> {
    check_text_len(file_len(path)?, path)?;
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

fn check_text_len(len: u64, name: &Path) -> Result<()> {
    if len > MAX_TEXT_BYTES {
        bail!(invalid!(
            "{}: {len} bytes is far too large for a KITTI text file (limit {MAX_TEXT_BYTES})",
            name.display()
        ));
    }
    Ok(())
}

/// The bytes as text, when they are UTF-8 of at most [`MAX_TEXT_BYTES`].
fn text_of<'a>(bytes: &'a [u8], name: &Path) -> Result<&'a str> {
    check_text_len(bytes.len() as u64, name)?;
    std::str::from_utf8(bytes)
        .map_err(|e| invalid!("reading {}: {e} (expected UTF-8 text)", name.display()))
}

/// Parses 12 finite numbers into a 4x4 matrix with bottom row (0, 0, 0, 1).
fn parse_3x4(text: &str, path: &Path, line_no: usize) -> Result<Mat4> {
    let mut vals = [0f64; 12];
    let mut n = 0;
    for tok in text.split_whitespace() {
        if n == 12 {
            bail!(invalid!(
                "{} line {line_no}: expected 12 numbers (a row-major 3x4 matrix), found more",
                path.display()
            ));
        }
        let v: f64 = tok.parse().with_context(|| {
            format!("{} line {line_no}: {tok:?} is not a number", path.display())
        })?;
        if !v.is_finite() {
            bail!(invalid!(
                "{} line {line_no}: {tok:?} is not a finite number",
                path.display()
            ));
        }
        vals[n] = v;
        n += 1;
    }
    if n != 12 {
        bail!(invalid!(
            "{} line {line_no}: expected 12 numbers (a row-major 3x4 matrix), found {n}",
            path.display()
        ));
    }
    let mut m = [[0f64; 4]; 4];
    for (r, row) in m.iter_mut().take(3).enumerate() {
        row.copy_from_slice(&vals[r * 4..r * 4 + 4]);
    }
    m[3] = [0.0, 0.0, 0.0, 1.0];
    Ok(m)
}

/// Writes the top 3x4 of `m` as 12 space-separated numbers (shortest exact representation).
fn format_3x4(m: &Mat4) -> String {
    let mut s = String::new();
    for row in m.iter().take(3) {
        for v in row {
            if !s.is_empty() {
                s.push(' ');
            }
            s.push_str(&format!("{v:e}"));
        }
    }
    s
}

/// Reads `poses.txt`; blank lines are skipped, anything else must be 12 finite numbers.
pub fn read_poses(path: &Path) -> Result<Vec<Mat4>> {
    parse_poses(&read_text(path)?, path)
}

/// [`read_poses`] on the file's bytes in memory; `path` labels them in errors.
pub fn parse_poses(bytes: &[u8], path: &Path) -> Result<Vec<Mat4>> {
    let text = text_of(bytes, path)?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        poses.push(parse_3x4(line, path, i + 1)?);
    }
    Ok(poses)
}

/// Writes `poses.txt`, one pose per line.
pub fn write_poses(path: &Path, poses: &[Mat4]) -> Result<()> {
    write_atomic_with(path, |w| {
        for p in poses {
            writeln!(w, "{}", format_3x4(p))?;
        }
        Ok(())
    })
}

/// Reads `calib.txt` and returns its `Tr` line; other entries (`P0`..`P3`) are not interpreted.
pub fn read_calib(path: &Path) -> Result<Calib> {
    parse_calib(&read_text(path)?, path)
}

/// [`read_calib`] on the file's bytes in memory; `path` labels them in errors.
pub fn parse_calib(bytes: &[u8], path: &Path) -> Result<Calib> {
    let text = text_of(bytes, path)?;
    let mut tr = None;
    for (i, line) in text.lines().enumerate() {
        let Some((name, values)) = line.split_once(':') else {
            if line.trim().is_empty() {
                continue;
            }
            bail!(invalid!(
                "{} line {}: expected `NAME: v1 ... v12`, found {line:?}",
                path.display(),
                i + 1
            ));
        };
        if name.trim() == "Tr" {
            if tr.is_some() {
                bail!(invalid!(
                    "{} line {}: a second `Tr:` line",
                    path.display(),
                    i + 1
                ));
            }
            tr = Some(parse_3x4(values, path, i + 1)?);
        }
    }
    match tr {
        Some(tr) => Ok(Calib { tr }),
        None => bail!(invalid!(
            "{}: no `Tr:` line (the velodyne-to-camera transform); add the official `Tr` of this \
             sequence (KITTI odometry calib.txt) or pass it explicitly",
            path.display()
        )),
    }
}

/// Writes a `calib.txt` holding only the `Tr` line.
pub fn write_calib(path: &Path, calib: &Calib) -> Result<()> {
    write_atomic_with(path, |w| {
        writeln!(w, "Tr: {}", format_3x4(&calib.tr))?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("poses.txt");
        std::fs::write(
            &p,
            "1 0 0 0 0 1 0 0 0 0 1 0\n\n1.0e+00 0 0 0.5 0 1 0 -2 0 0 1 3.25\n",
        )
        .unwrap();
        let poses = read_poses(&p).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[1][0][3], 0.5);
        assert_eq!(poses[1][2][3], 3.25);
        assert_eq!(poses[1][3], [0.0, 0.0, 0.0, 1.0]);
        let q = dir.path().join("out.txt");
        let odd = [
            [0.1, 1.0 / 3.0, -7e-12, 4.0],
            [0.0; 4],
            [1.0; 4],
            [0.0, 0.0, 0.0, 1.0],
        ];
        write_poses(&q, &[odd]).unwrap();
        assert_eq!(read_poses(&q).unwrap(), vec![odd]);

        std::fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
        let e = format!("{:#}", read_poses(&p).unwrap_err());
        assert!(e.contains("line 2") && e.contains("found 11"), "{e}");
        std::fs::write(&p, "1 0 0 0 0 1 0 NaN 0 0 1 0\n").unwrap();
        let e = format!("{:#}", read_poses(&p).unwrap_err());
        assert!(e.contains("line 1") && e.contains("finite"), "{e}");
        std::fs::write(&p, "1 0 0 0 0 1 0 x 0 0 1 0\n").unwrap();
        assert!(format!("{:#}", read_poses(&p).unwrap_err()).contains("\"x\""));
    }

    #[test]
    fn calib_reads_tr() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib.txt");
        std::fs::write(
            &p,
            "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 -1 0 0.1 0 0 -1 0.2 1 0 0 0.3\n",
        )
        .unwrap();
        let c = read_calib(&p).unwrap();
        assert_eq!(c.tr[0], [0.0, -1.0, 0.0, 0.1]);
        assert_eq!(c.tr[2][3], 0.3);
        let q = dir.path().join("c2.txt");
        write_calib(&q, &c).unwrap();
        assert_eq!(read_calib(&q).unwrap(), c);
        std::fs::write(&p, "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
        let e = format!("{:#}", read_calib(&p).unwrap_err());
        assert!(e.contains("calib.txt") && e.contains("Tr"), "{e}");
        std::fs::write(&p, "Tr: 0 -1 0 0.1 0 0 -1 inf 1 0 0 0.3\n").unwrap();
        assert!(format!("{:#}", read_calib(&p).unwrap_err()).contains("line 1"));
    }
}
