//! One `sensor_msgs/PointCloud2` message from a bag's bytes, as the library's borrowed
//! [`PointCloud2`] (the point bytes are not copied): ROS 1 serialization (`.bag`, or MCAP channels
//! with `ros1` encoding) or ROS 2's CDR (MCAP `cdr`).
//!
//! ROS 1: little-endian, `uint32` length before every string and array, `Header` with `seq`. CDR: a
//! 4-byte encapsulation header (`CDR_LE` or `CDR_BE`), then every primitive aligned to its size from
//! the end of that header, strings counted with their NUL, `Header` without `seq`. A bag is outside
//! data: every length is checked against the bytes left before anything is sliced or allocated, so a
//! lying length is an error naming the member, never a panic or a huge allocation.

use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::formats::pointcloud2::{PointCloud2, PointField};
use std::fmt;

/// How a message's bytes are serialized.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    /// ROS 1 serialization.
    Ros1,
    /// ROS 2's CDR (XCDR1), with its encapsulation header.
    Cdr,
}

/// A header stamp, as nanoseconds since the epoch (ROS 2 allows negative seconds).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stamp(pub i64);

impl Stamp {
    fn new(sec: i64, nsec: u32) -> Stamp {
        Stamp(sec * 1_000_000_000 + i64::from(nsec))
    }
}

/// Seconds with nine decimals, exactly (no float rounding): `1317643200.123456789`.
impl fmt::Display for Stamp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let sign = if self.0 < 0 { "-" } else { "" };
        let ns = self.0.unsigned_abs();
        write!(f, "{sign}{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000)
    }
}

/// A decoded PointCloud2: its header stamp and the layout [`PointCloud2`] borrows.
#[derive(Debug)]
pub struct Cloud<'a> {
    pub stamp: Stamp,
    fields: Vec<PointField<'a>>,
    height: u32,
    width: u32,
    is_bigendian: bool,
    point_step: u32,
    row_step: u32,
    data: &'a [u8],
    is_dense: bool,
}

/// Bytes a serialized `PointField` takes at least (empty name, no padding): a bound on a field count.
const MIN_FIELD_BYTES: usize = 4 + 4 + 1 + 4;

impl<'a> Cloud<'a> {
    /// Decodes a serialized `sensor_msgs/PointCloud2`. The layout itself (x, y, z, sizes against
    /// `data`) is checked later by [`PointCloud2::layout`].
    pub fn decode(bytes: &'a [u8], encoding: Encoding) -> Result<Cloud<'a>> {
        let mut r = Reader::new(bytes, encoding)?;
        let stamp = match encoding {
            Encoding::Ros1 => {
                r.u32("header.seq")?;
                let sec = r.u32("header.stamp.sec")?;
                Stamp::new(i64::from(sec), r.u32("header.stamp.nsec")?)
            }
            Encoding::Cdr => {
                let sec = r.i32("header.stamp.sec")?;
                Stamp::new(i64::from(sec), r.u32("header.stamp.nanosec")?)
            }
        };
        r.string("header.frame_id")?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        let count = r.count("fields", MIN_FIELD_BYTES)?;
        let mut fields = Vec::with_capacity(count);
        for _ in 0..count {
            fields.push(PointField {
                name: r.string("fields[].name")?,
                offset: r.u32("fields[].offset")?,
                datatype: r.u8("fields[].datatype")?,
                count: r.u32("fields[].count")?,
            });
        }
        let is_bigendian = r.u8("is_bigendian")? != 0;
        let point_step = r.u32("point_step")?;
        let row_step = r.u32("row_step")?;
        let len = r.count("data", 1)?;
        let data = r.take(len, "data")?;
        let is_dense = r.u8("is_dense")? != 0;
        Ok(Cloud {
            stamp,
            fields,
            height,
            width,
            is_bigendian,
            point_step,
            row_step,
            data,
            is_dense,
        })
    }

    /// The message as the library's PointCloud2, to validate or voxelize.
    pub fn view(&self) -> PointCloud2<'_> {
        PointCloud2 {
            fields: &self.fields,
            point_step: self.point_step,
            row_step: self.row_step,
            width: self.width,
            height: self.height,
            is_bigendian: self.is_bigendian,
            is_dense: self.is_dense,
            data: self.data,
        }
    }
}

/// A bounds-checked cursor over one message.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// CDR: where alignment counts from (after the encapsulation header); `None` for ROS 1.
    align_base: Option<usize>,
    big_endian: bool,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8], encoding: Encoding) -> Result<Reader<'a>> {
        let mut r = Reader {
            buf,
            pos: 0,
            align_base: None,
            big_endian: false,
        };
        if encoding == Encoding::Cdr {
            let head = r.take(4, "the CDR encapsulation header")?;
            r.big_endian = match (head[0], head[1]) {
                (0, 0) => true,
                (0, 1) => false,
                (a, b) => bail!(
                    "CDR encapsulation 0x{a:02x}{b:02x} is not plain CDR (0x0000 big-endian or 0x0001 \
                     little-endian), which ROS 2 writes for sensor_msgs/PointCloud2"
                ),
            };
            r.align_base = Some(4);
        }
        Ok(r)
    }

    fn left(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        ensure!(
            n <= self.left(),
            "the message ends inside {what}: it needs {n} bytes at byte {} of {} (a truncated or \
             mis-typed message)",
            self.pos,
            self.buf.len()
        );
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    /// CDR aligns a primitive of `n` bytes to a multiple of `n` from the encapsulation header.
    fn align(&mut self, n: usize, what: &str) -> Result<()> {
        if let Some(base) = self.align_base {
            let pad = (n - (self.pos - base) % n) % n;
            self.take(pad, what)?;
        }
        Ok(())
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }

    fn u32(&mut self, what: &str) -> Result<u32> {
        self.align(4, what)?;
        let b: [u8; 4] = self.take(4, what)?.try_into()?;
        Ok(if self.big_endian {
            u32::from_be_bytes(b)
        } else {
            u32::from_le_bytes(b)
        })
    }

    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(self.u32(what)? as i32)
    }

    /// An array or string length, refused when `min_bytes` per element would not fit in what is left.
    fn count(&mut self, what: &str, min_bytes: usize) -> Result<usize> {
        let n = self.u32(what)? as usize;
        ensure!(
            n.saturating_mul(min_bytes) <= self.left(),
            "{what} declares {n} elements but only {} bytes of the message are left (a truncated or \
             mis-typed message)",
            self.left()
        );
        Ok(n)
    }

    fn string(&mut self, what: &str) -> Result<&'a str> {
        let n = self.count(what, 1)?;
        let mut bytes = self.take(n, what)?;
        if self.align_base.is_some() {
            // CDR counts the terminating NUL.
            bytes = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        }
        std::str::from_utf8(bytes).with_context(|| format!("{what} is not UTF-8"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::formats::pointcloud2::datatype::FLOAT32;
    use proptest::prelude::*;

    /// Serializes a small cloud by hand, in either encoding, the way the ROS 1 and CDR rules say.
    fn message(encoding: Encoding, big: bool, fields: &[(&str, u32)], data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let cdr = encoding == Encoding::Cdr;
        if cdr {
            out.extend_from_slice(&[0, if big { 0 } else { 1 }, 0, 0]);
        }
        let pad = |out: &mut Vec<u8>, n: usize| {
            if cdr {
                while !(out.len() - 4).is_multiple_of(n) {
                    out.push(0);
                }
            }
        };
        let u32_ = |out: &mut Vec<u8>, v: u32| {
            pad(out, 4);
            out.extend_from_slice(&if big {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            });
        };
        let string = |out: &mut Vec<u8>, s: &str| {
            u32_(out, s.len() as u32 + cdr as u32);
            out.extend_from_slice(s.as_bytes());
            if cdr {
                out.push(0);
            }
        };
        if !cdr {
            u32_(&mut out, 99); // seq
        }
        u32_(&mut out, 1_317_643_200);
        u32_(&mut out, 5);
        string(&mut out, "velodyne");
        u32_(&mut out, 1); // height
        u32_(&mut out, (data.len() / 12) as u32);
        u32_(&mut out, fields.len() as u32);
        for (name, offset) in fields {
            string(&mut out, name);
            u32_(&mut out, *offset);
            out.push(FLOAT32);
            u32_(&mut out, 1);
        }
        out.push(big as u8);
        u32_(&mut out, 12);
        u32_(&mut out, data.len() as u32);
        u32_(&mut out, data.len() as u32);
        out.extend_from_slice(data);
        out.push(1);
        out
    }

    const XYZ: [(&str, u32); 3] = [("x", 0), ("y", 4), ("z", 8)];

    #[test]
    fn both_encodings_decode_the_same_cloud() {
        let data: Vec<u8> = (0..24).collect();
        for (encoding, big) in [
            (Encoding::Ros1, false),
            (Encoding::Cdr, false),
            (Encoding::Cdr, true),
        ] {
            let bytes = message(encoding, big, &XYZ, &data);
            let c = Cloud::decode(&bytes, encoding).unwrap();
            assert_eq!(c.stamp.to_string(), "1317643200.000000005");
            let v = c.view();
            let names: Vec<&str> = v.fields.iter().map(|f| f.name).collect();
            assert_eq!(names, ["x", "y", "z"], "{encoding:?} big-endian {big}");
            assert_eq!(v.fields[2].offset, 8);
            assert_eq!(
                (v.width, v.height, v.point_step, v.row_step),
                (2, 1, 12, 24)
            );
            assert_eq!(v.is_bigendian, big);
            assert!(v.is_dense);
            assert_eq!(v.data, &data[..]);
            v.layout().unwrap();
        }
    }

    #[test]
    fn negative_stamps_print_exactly() {
        assert_eq!(Stamp::new(-2, 250_000_000).to_string(), "-1.750000000");
        assert_eq!(Stamp::new(0, 0).to_string(), "0.000000000");
    }

    #[test]
    fn lying_lengths_and_short_messages_are_errors() {
        let data = [0u8; 24];
        let good = message(Encoding::Ros1, false, &XYZ, &data);
        // Cut anywhere before is_dense: an error naming a member, never a panic.
        for cut in 0..good.len() {
            let e = Cloud::decode(&good[..cut], Encoding::Ros1).unwrap_err();
            assert!(format!("{e:#}").contains("message"), "cut {cut}: {e:#}");
        }
        // A field count of 2^32 - 1: refused before any allocation.
        let mut lying = good.clone();
        let at = 4 + 8 + 4 + 8 + 8; // seq, stamp, frame_id, height + width
        lying[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = format!("{:#}", Cloud::decode(&lying, Encoding::Ros1).unwrap_err());
        assert!(e.contains("fields declares 4294967295 elements"), "{e}");
        let e = Cloud::decode(&[1, 0, 0, 0, 0, 0], Encoding::Cdr).unwrap_err();
        assert!(format!("{e:#}").contains("0x0100"), "{e:#}");
    }

    proptest! {
        /// Any bytes, in either encoding, decode or fail cleanly.
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200), cdr in any::<bool>()) {
            let encoding = if cdr { Encoding::Cdr } else { Encoding::Ros1 };
            if let Ok(c) = Cloud::decode(&bytes, encoding) {
                let _ = c.view().layout();
            }
        }

        /// A valid message with one byte changed still decodes or fails cleanly.
        #[test]
        fn corrupted_messages_never_panic(at in 0usize..120, v in any::<u8>(), cdr in any::<bool>()) {
            let encoding = if cdr { Encoding::Cdr } else { Encoding::Ros1 };
            let mut bytes = message(encoding, false, &XYZ, &[0u8; 24]);
            let at = at % bytes.len();
            bytes[at] = v;
            if let Ok(c) = Cloud::decode(&bytes, encoding) {
                let _ = c.view().layout();
            }
        }
    }
}
