//! PCL `.pcd` point clouds (ASCII, binary and binary_compressed), read through the `pcd-rs` crate.
//!
//! `pcd-rs` trusts the header: a `COUNT`, `POINTS` or compressed size taken from it sizes buffers before
//! any data is read, and a compressed section shorter than declared panics in its transpose. So the
//! header is parsed and checked against the file's real size first (every declared byte must exist;
//! the decompressed size must be what the fields declare and within LZF's expansion bound), and the
//! crate runs under `catch_unwind` as a last line, so a hostile file is an error, never a crash or a
//! giant allocation.

use super::file_len;
use crate::error::{ensure, invalid, Context, Result};
use pcd_rs::{DataKind, DynReader, DynRecord, Field, PcdMeta};
use std::io::{Cursor, Read};
use std::path::Path;

/// A LiDAR scan is a few MB; anything this large is not one and is refused before it is read.
pub const MAX_PCD_BYTES: u64 = 256 << 20;
/// LZF emits at most 264 bytes per 2-3 input bytes, so no valid section expands more than this.
const LZF_MAX_EXPANSION: u64 = 132;

/// Reads a `.pcd` file as KITTI-style points (x, y, z, intensity; 0 without an intensity field).
pub fn read_pcd(path: &Path) -> Result<Vec<[f32; 4]>> {
    Ok(read_pcd_with_rings(path)?.0)
}

/// A cloud's points and, when it has a `ring` field, each point's ring.
pub type PointsAndRings = (Vec<[f32; 4]>, Option<Vec<u32>>);

/// [`read_pcd`], and each point's `ring` field when the cloud has one (Velodyne, Ouster and Hesai
/// drivers write it), for [`crate::beams`].
pub fn read_pcd_with_rings(path: &Path) -> Result<PointsAndRings> {
    let len = file_len(path)?;
    ensure!(
        len <= MAX_PCD_BYTES,
        invalid!(
            "{}: {len} bytes is far more than a LiDAR scan ({} MiB at most)",
            path.display(),
            MAX_PCD_BYTES >> 20
        )
    );
    let mut bytes = Vec::with_capacity(len as usize);
    std::fs::File::open(path)
        .and_then(|f| f.take(MAX_PCD_BYTES + 1).read_to_end(&mut bytes))
        .with_context(|| format!("cannot read {}", path.display()))?;
    parse_pcd_with_rings(&bytes)
        .with_context(|| format!("{}: not a readable PCD point cloud", path.display()))
}

/// [`read_pcd`] on the bytes of a file.
pub fn parse_pcd(bytes: &[u8]) -> Result<Vec<[f32; 4]>> {
    Ok(parse_pcd_with_rings(bytes)?.0)
}

/// [`read_pcd_with_rings`] on the bytes of a file.
pub fn parse_pcd_with_rings(bytes: &[u8]) -> Result<PointsAndRings> {
    let mut cursor = Cursor::new(bytes);
    let meta = guarded(|| PcdMeta::from_reader(&mut cursor).map_err(|e| invalid!("{e}")))
        .context("PCD header")?;
    let data_at = cursor.position() as usize;
    let points = check_sizes(&meta, bytes.get(data_at..).unwrap_or_default())?;
    let layout = Layout::of(&meta)?;
    guarded(|| {
        let reader: DynReader<_> =
            DynReader::from_bytes(bytes).map_err(|e| invalid!("PCD data: {e}"))?;
        let mut out = Vec::with_capacity(points);
        let mut rings = layout.ring.map(|_| Vec::with_capacity(points));
        for (n, record) in reader.enumerate() {
            let record = record.map_err(|e| invalid!("PCD point {n}: {e}"))?;
            out.push(
                layout
                    .point(&record)
                    .with_context(|| format!("PCD point {n}"))?,
            );
            if let (Some(i), Some(rings)) = (layout.ring, rings.as_mut()) {
                let r = record.0.get(i).and_then(scalar).filter(|r| {
                    r.fract() == 0.0 && (0.0..=crate::beams::MAX_RINGS as f32).contains(r)
                });
                rings.push(r.ok_or_else(|| {
                    invalid!(
                        "PCD point {n}: its ring field is not a ring number (0..{})",
                        crate::beams::MAX_RINGS
                    )
                })? as u32);
            }
        }
        ensure!(
            out.len() == points,
            invalid!("PCD declares {points} points but holds {}", out.len())
        );
        Ok((out, rings))
    })
}

/// Runs `pcd-rs` code, turning a panic into an error.
fn guarded<T>(f: impl FnOnce() -> Result<T>) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let what = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(invalid!("the PCD reader failed on malformed data ({what})"))
    })
}

/// Checks every size the header declares against the `data` that follows it; returns the point count.
fn check_sizes(meta: &PcdMeta, data: &[u8]) -> Result<usize> {
    let available = data.len() as u64;
    let mut record: u64 = 0;
    let mut values: u64 = 0;
    for f in meta.field_defs.iter() {
        let bytes = (f.kind.byte_size() as u64)
            .checked_mul(f.count)
            .filter(|&b| meta.num_points == 0 || b <= available)
            .ok_or_else(|| {
                invalid!(
                    "PCD field {:?}: COUNT {} is more than the file holds",
                    f.name,
                    f.count
                )
            })?;
        record += bytes;
        values += f.count;
    }
    let points = meta.num_points;
    // Before any size below is trusted: a small compressed section may declare tens of millions.
    crate::limits::check_points(points, "PCD POINTS")?;
    let (per_point, what) = match meta.data {
        // Every ASCII value takes at least one character and one separator.
        DataKind::Ascii => (values.saturating_mul(2), "ASCII values"),
        DataKind::Binary => (record, "binary records"),
        DataKind::BinaryCompressed => {
            let head = data
                .get(..8)
                .ok_or_else(|| invalid!("binary_compressed PCD without its size header"))?;
            let compressed = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as u64;
            let raw = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as u64;
            ensure!(
                compressed <= available - 8,
                invalid!(
                    "binary_compressed PCD declares {compressed} compressed bytes but {} follow",
                    available - 8
                )
            );
            let want = record
                .checked_mul(points)
                .ok_or_else(|| invalid!("PCD POINTS x record size overflows"))?;
            ensure!(
                raw == want,
                invalid!("binary_compressed PCD unpacks to {raw} bytes but {points} points of {record} bytes need {want}"));
            ensure!(
                raw <= compressed.saturating_mul(LZF_MAX_EXPANSION) + 64,
                invalid!("binary_compressed PCD claims {raw} bytes from {compressed}: more than LZF can expand"));
            return usize::try_from(points).context("PCD POINTS");
        }
    };
    let need = per_point.checked_mul(points);
    ensure!(
        need.is_some_and(|n| n <= available),
        invalid!("PCD declares {points} points of {per_point} bytes or more ({what}) but only {available} bytes of data follow"));
    usize::try_from(points).context("PCD POINTS")
}

/// Where x, y, z, the intensity and the ring sit in a record.
struct Layout {
    xyz: [usize; 3],
    intensity: Option<usize>,
    ring: Option<usize>,
}

impl Layout {
    fn of(meta: &PcdMeta) -> Result<Layout> {
        // Records hold no values for padding fields ("_"), so positions count the others only.
        let fields: Vec<&pcd_rs::FieldDef> =
            meta.field_defs.iter().filter(|f| !f.is_padding()).collect();
        let find = |names: &[&str]| {
            fields
                .iter()
                .position(|f| names.iter().any(|n| f.name.eq_ignore_ascii_case(n)))
        };
        let mut xyz = [0; 3];
        for (axis, name) in ["x", "y", "z"].into_iter().enumerate() {
            let i = find(&[name]).ok_or_else(|| {
                let names: Vec<&str> = meta.field_defs.iter().map(|f| f.name.as_str()).collect();
                invalid!("PCD has no field {name:?} (fields: {names:?})")
            })?;
            let f = fields[i];
            ensure!(
                f.count == 1,
                invalid!(
                    "PCD field {name:?} has COUNT {}; x, y and z must be scalars",
                    f.count
                )
            );
            xyz[axis] = i;
        }
        let intensity =
            find(&["intensity", "remission", "reflectance", "i"]).filter(|&i| fields[i].count == 1);
        let ring = find(&["ring"]).filter(|&i| fields[i].count == 1);
        Ok(Layout {
            xyz,
            intensity,
            ring,
        })
    }

    fn point(&self, r: &DynRecord) -> Result<[f32; 4]> {
        let get = |i: usize| -> Result<f32> {
            let f =
                r.0.get(i)
                    .ok_or_else(|| invalid!("record shorter than its header"))?;
            scalar(f).ok_or_else(|| invalid!("field {i} is not one number"))
        };
        let i = match self.intensity {
            Some(i) => get(i)?,
            None => 0.0,
        };
        Ok([get(self.xyz[0])?, get(self.xyz[1])?, get(self.xyz[2])?, i])
    }
}

/// One value as f32 (float64 and integers rounded, as the grid's precision needs).
fn scalar(f: &Field) -> Option<f32> {
    Some(match f {
        Field::F32(v) => *v.first()?,
        Field::F64(v) => *v.first()? as f32,
        Field::I8(v) => *v.first()? as f32,
        Field::I16(v) => *v.first()? as f32,
        Field::I32(v) => *v.first()? as f32,
        Field::I64(v) => *v.first()? as f32,
        Field::U8(v) => *v.first()? as f32,
        Field::U16(v) => *v.first()? as f32,
        Field::U32(v) => *v.first()? as f32,
        Field::U64(v) => *v.first()? as f32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(
        fields: &str,
        types: &str,
        sizes: &str,
        counts: &str,
        n: usize,
        data: &str,
    ) -> String {
        format!(
            "# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {counts}\n\
             WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
        )
    }

    #[test]
    fn ascii_with_extra_fields_and_no_intensity() {
        let text = header("x y z ring", "F F F U", "4 4 4 2", "1 1 1 1", 2, "ascii")
            + "1.5 -2 0.25 7\n10 20 30 1\n";
        let pts = parse_pcd(text.as_bytes()).unwrap();
        assert_eq!(pts, vec![[1.5, -2.0, 0.25, 0.0], [10.0, 20.0, 30.0, 0.0]]);
        let (_, rings) = parse_pcd_with_rings(text.as_bytes()).unwrap();
        assert_eq!(rings, Some(vec![7, 1]));
        let no_ring = header("x y z", "F F F", "4 4 4", "1 1 1", 1, "ascii") + "1 2 3\n";
        assert_eq!(parse_pcd_with_rings(no_ring.as_bytes()).unwrap().1, None);
        let bad = header("x y z ring", "F F F F", "4 4 4 4", "1 1 1 1", 1, "ascii") + "1 2 3 0.5\n";
        assert!(
            format!("{:#}", parse_pcd_with_rings(bad.as_bytes()).unwrap_err()).contains("ring")
        );
    }

    #[test]
    fn lying_headers_are_errors() {
        let mut bin = header("x y z", "F F F", "4 4 4", "1 1 1", 1000, "binary").into_bytes();
        bin.extend_from_slice(&[0u8; 24]);
        let e = format!("{:#}", parse_pcd(&bin).unwrap_err());
        assert!(e.contains("1000 points"), "{e}");

        let mut huge = header(
            "x y z pad",
            "F F F U",
            "4 4 4 1",
            "1 1 1 4000000000",
            1,
            "binary",
        )
        .into_bytes();
        huge.extend_from_slice(&[0u8; 16]);
        let e = format!("{:#}", parse_pcd(&huge).unwrap_err());
        assert!(e.contains("\"pad\""), "{e}");

        let mut comp =
            header("x y z", "F F F", "4 4 4", "1 1 1", 2, "binary_compressed").into_bytes();
        comp.extend_from_slice(&4u32.to_le_bytes());
        comp.extend_from_slice(&4_000_000u32.to_le_bytes());
        comp.extend_from_slice(&[0u8; 4]);
        let e = format!("{:#}", parse_pcd(&comp).unwrap_err());
        assert!(e.contains("unpacks to 4000000"), "{e}");

        let no_z = header("x y", "F F", "4 4", "1 1", 1, "ascii") + "1 2\n";
        assert!(format!("{:#}", parse_pcd(no_z.as_bytes()).unwrap_err()).contains("no field \"z\""));
        assert!(parse_pcd(b"not a pcd").is_err());
    }
}
