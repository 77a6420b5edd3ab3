//! `sensor_msgs/PointCloud2` input: the message's raw `data` bytes and its layout, voxelized in place.
//!
//! Robot software receives LiDAR as PointCloud2, whose layout differs per driver (float32 or float64
//! x/y/z, intensity of any type, padding, extra fields such as ring or time, organized clouds with NaN
//! for missing returns, either byte order). [`PointCloud2::layout`] checks the declared layout once
//! against the data, naming the field that is wrong; [`voxelize_cloud`] then reads x/y/z straight out of
//! the bytes into [`crate::voxelize::voxelize_source`], the same per-point rule as the `.bin` path, so
//! both give the same grid for the same points and no point vector is ever built.
//!
//! This module needs no ROS: callers fill [`PointCloud2`] from their message (the C API does the same).

use crate::error::{bail, invalid, Result};
use crate::grid::GridDims;
use crate::voxelize::{voxelize_source, PointSource, SensorPose, Voxelized};

/// `sensor_msgs/PointField` datatypes.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;
}

/// Bytes of one element of a PointField datatype; `None` for a code outside 1..=8.
pub fn datatype_size(datatype: u8) -> Option<usize> {
    match datatype {
        datatype::INT8 | datatype::UINT8 => Some(1),
        datatype::INT16 | datatype::UINT16 => Some(2),
        datatype::INT32 | datatype::UINT32 | datatype::FLOAT32 => Some(4),
        datatype::FLOAT64 => Some(8),
        _ => None,
    }
}

/// One `sensor_msgs/PointField`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PointField<'a> {
    pub name: &'a str,
    /// Byte offset of the field within a point.
    pub offset: u32,
    /// One of [`datatype`].
    pub datatype: u8,
    /// Elements in the field (1 for a scalar).
    pub count: u32,
}

/// A borrowed `sensor_msgs/PointCloud2`: the layout fields of the message and its `data`.
#[derive(Clone, Copy, Debug)]
pub struct PointCloud2<'a> {
    pub fields: &'a [PointField<'a>],
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row (at least `width * point_step`; rows may be padded).
    pub row_step: u32,
    /// Points per row.
    pub width: u32,
    /// Rows: 1 for an unorganized cloud, the ring count for an organized one.
    pub height: u32,
    pub is_bigendian: bool,
    /// The publisher's claim that no point is invalid. Not trusted: non-finite points are always dropped.
    pub is_dense: bool,
    pub data: &'a [u8],
}

/// Float type of a coordinate field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Coord {
    F32,
    F64,
}

/// A validated layout: where x, y and z are in each point and how to step through the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CloudLayout {
    /// Byte offsets of x, y, z within a point.
    pub offsets: [usize; 3],
    pub types: [Coord; 3],
    pub point_step: usize,
    pub row_step: usize,
    pub width: usize,
    pub height: usize,
    pub big_endian: bool,
}

impl CloudLayout {
    pub fn num_points(&self) -> usize {
        self.width * self.height
    }
}

impl<'a> PointCloud2<'a> {
    /// Checks the layout against itself and the data. Every field must have a known datatype and lie
    /// within `point_step`; x, y and z must exist once each as float32 or float64 scalars; `row_step`
    /// must hold a row of points; `data` must be exactly `row_step * height` bytes. Errors name the
    /// field or member at fault.
    pub fn layout(&self) -> Result<CloudLayout> {
        let point_step = self.point_step as usize;
        let mut xyz: [Option<(usize, Coord)>; 3] = [None; 3];
        for (i, f) in self.fields.iter().enumerate() {
            let what = || format!("PointCloud2 field {i} ({:?})", f.name);
            let size = datatype_size(f.datatype).ok_or_else(|| {
                invalid!(
                    "{}: datatype {} is not a PointField type (1..=8)",
                    what(),
                    f.datatype
                )
            })?;
            let end = (f.offset as u64) + size as u64 * f.count as u64;
            if end > point_step as u64 {
                bail!(invalid!("{}: offset {} + {} x {} bytes ends at byte {end}, past point_step {point_step}",
                    what(),
                    f.offset,
                    f.count,
                    size));
            }
            let axis = match f.name {
                "x" => 0,
                "y" => 1,
                "z" => 2,
                _ => continue,
            };
            if xyz[axis].is_some() {
                bail!(invalid!(
                    "{}: the cloud declares {:?} twice",
                    what(),
                    f.name
                ));
            }
            let coord = match f.datatype {
                datatype::FLOAT32 => Coord::F32,
                datatype::FLOAT64 => Coord::F64,
                d => bail!(invalid!(
                    "{}: datatype {d}; x, y and z must be float32 (7) or float64 (8)",
                    what()
                )),
            };
            if f.count != 1 {
                bail!(invalid!(
                    "{}: count {}; x, y and z must be scalars (count 1)",
                    what(),
                    f.count
                ));
            }
            xyz[axis] = Some((f.offset as usize, coord));
        }
        let mut offsets = [0usize; 3];
        let mut types = [Coord::F32; 3];
        for (axis, slot) in xyz.iter().enumerate() {
            let name = ["x", "y", "z"][axis];
            let (o, t) = slot.ok_or_else(|| {
                let names: Vec<&str> = self.fields.iter().map(|f| f.name).collect();
                invalid!("PointCloud2 has no field {name:?} (fields: {names:?})")
            })?;
            offsets[axis] = o;
            types[axis] = t;
        }
        let width = self.width as usize;
        let height = self.height as usize;
        crate::limits::check_points(self.width as u64 * self.height as u64, "PointCloud2")?;
        let row_bytes = (width as u64) * point_step as u64;
        if (self.row_step as u64) < row_bytes {
            bail!(invalid!("PointCloud2 row_step {} is smaller than width {width} x point_step {point_step} = {row_bytes}",
                self.row_step));
        }
        let declared = self.row_step as u64 * height as u64;
        if self.data.len() as u64 != declared {
            bail!(invalid!("PointCloud2 data is {} bytes but row_step {} x height {height} declares {declared}",
                self.data.len(),
                self.row_step));
        }
        Ok(CloudLayout {
            offsets,
            types,
            point_step,
            row_step: self.row_step as usize,
            width,
            height,
            big_endian: self.is_bigendian,
        })
    }
}

/// Reads one point's (x, y, z) from its bytes; the layout has checked every offset.
trait ReadXyz {
    fn read(&self, point: &[u8]) -> [f32; 3];
}

/// Reads a `N`-byte array at `o`; the layout guarantees `o + N <= point.len()`, and the fallback keeps
/// the code panic-free should that ever be violated.
#[inline(always)]
fn bytes<const N: usize>(point: &[u8], o: usize) -> [u8; N] {
    match point.get(o..o + N) {
        Some(b) => b.try_into().unwrap_or([0; N]),
        None => [0xff; N],
    }
}

/// x, y, z all float32 in one byte order: what nearly every driver publishes, so it gets its own loop.
struct AllF32<const BE: bool>([usize; 3]);

impl<const BE: bool> ReadXyz for AllF32<BE> {
    #[inline(always)]
    fn read(&self, p: &[u8]) -> [f32; 3] {
        let f = |o| {
            let b = bytes::<4>(p, o);
            if BE {
                f32::from_be_bytes(b)
            } else {
                f32::from_le_bytes(b)
            }
        };
        [f(self.0[0]), f(self.0[1]), f(self.0[2])]
    }
}

/// x, y, z float32 at offsets `o`, `o + 4`, `o + 8` (the usual PCL/driver layout): one 12-byte read.
struct PackedF32<const BE: bool>(usize);

impl<const BE: bool> ReadXyz for PackedF32<BE> {
    #[inline(always)]
    fn read(&self, p: &[u8]) -> [f32; 3] {
        let b = bytes::<12>(p, self.0);
        let f = |i: usize| {
            let w = [b[i], b[i + 1], b[i + 2], b[i + 3]];
            if BE {
                f32::from_be_bytes(w)
            } else {
                f32::from_le_bytes(w)
            }
        };
        [f(0), f(4), f(8)]
    }
}

/// Any mix of float32 and float64 coordinates; float64 is rounded to f32, the grid's precision.
struct Mixed(CloudLayout);

impl ReadXyz for Mixed {
    #[inline(always)]
    fn read(&self, p: &[u8]) -> [f32; 3] {
        let l = &self.0;
        let f = |axis: usize| {
            let o = l.offsets[axis];
            match (l.types[axis], l.big_endian) {
                (Coord::F32, false) => f32::from_le_bytes(bytes(p, o)),
                (Coord::F32, true) => f32::from_be_bytes(bytes(p, o)),
                (Coord::F64, false) => f64::from_le_bytes(bytes(p, o)) as f32,
                (Coord::F64, true) => f64::from_be_bytes(bytes(p, o)) as f32,
            }
        };
        [f(0), f(1), f(2)]
    }
}

/// A validated cloud as a [`PointSource`], row by row, skipping each row's padding.
struct CloudPoints<'a, R> {
    layout: CloudLayout,
    data: &'a [u8],
    reader: R,
}

impl<R: ReadXyz> PointSource for CloudPoints<'_, R> {
    fn num_points(&self) -> usize {
        self.layout.num_points()
    }

    #[inline(always)]
    fn for_each_xyz(&self, mut f: impl FnMut([f32; 3])) {
        let l = &self.layout;
        if l.point_step == 0 {
            return; // impossible after `layout` (x alone needs 4 bytes); voxelize_source reports it.
        }
        // Unpadded rows (nearly every message) are one long row. One call site of `f`, so the
        // voxelizer's per-point code inlines into this loop.
        let row_bytes = l.width * l.point_step;
        let (rows, stride, len) = if l.row_step == row_bytes {
            (1, 0, row_bytes * l.height)
        } else {
            (l.height, l.row_step, row_bytes)
        };
        for r in 0..rows {
            let start = r * stride;
            let Some(row) = self.data.get(start..start + len) else {
                return; // unreachable after `layout`; voxelize_source reports the short count.
            };
            for p in row.chunks_exact(l.point_step) {
                f(self.reader.read(p));
            }
        }
    }
}

/// Voxelizes a PointCloud2 message (unlabelled: any kept point occupies its voxel), like
/// [`crate::voxelize::voxelize`] on the same points. `pose` maps the sensor frame into the grid frame
/// (`None`: identity); the range and ego-car filters apply in the sensor frame, as on the `.bin` path.
pub fn voxelize_cloud(
    cloud: &PointCloud2<'_>,
    pose: Option<&SensorPose>,
    dims: GridDims,
) -> Result<Voxelized> {
    let layout = cloud.layout()?;
    let data = cloud.data;
    let all_f32 = layout.types == [Coord::F32; 3];
    let [ox, oy, oz] = layout.offsets;
    let packed = all_f32 && oy == ox + 4 && oz == ox + 8;
    match (packed, layout.big_endian) {
        (true, false) => {
            return voxelize_source(
                &CloudPoints {
                    layout,
                    data,
                    reader: PackedF32::<false>(ox),
                },
                None,
                pose,
                dims,
            )
        }
        (true, true) => {
            return voxelize_source(
                &CloudPoints {
                    layout,
                    data,
                    reader: PackedF32::<true>(ox),
                },
                None,
                pose,
                dims,
            )
        }
        _ => {}
    }
    match (all_f32, layout.big_endian) {
        (true, false) => voxelize_source(
            &CloudPoints {
                layout,
                data,
                reader: AllF32::<false>(layout.offsets),
            },
            None,
            pose,
            dims,
        ),
        (true, true) => voxelize_source(
            &CloudPoints {
                layout,
                data,
                reader: AllF32::<true>(layout.offsets),
            },
            None,
            pose,
            dims,
        ),
        _ => voxelize_source(
            &CloudPoints {
                layout,
                data,
                reader: Mixed(layout),
            },
            None,
            pose,
            dims,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(name: &str, offset: u32, datatype: u8) -> PointField<'_> {
        PointField {
            name,
            offset,
            datatype,
            count: 1,
        }
    }

    fn cloud<'a>(fields: &'a [PointField<'a>], data: &'a [u8], point_step: u32) -> PointCloud2<'a> {
        let width = data.len() as u32 / point_step.max(1);
        PointCloud2 {
            fields,
            point_step,
            row_step: width * point_step,
            width,
            height: 1,
            is_bigendian: false,
            is_dense: true,
            data,
        }
    }

    #[test]
    fn malformed_layouts_name_the_field() {
        let xyz = [
            field("x", 0, datatype::FLOAT32),
            field("y", 4, datatype::FLOAT32),
            field("z", 8, datatype::FLOAT32),
        ];
        let data = [0u8; 32];
        assert!(cloud(&xyz, &data, 16).layout().is_ok());
        let err = |c: PointCloud2<'_>| format!("{:#}", c.layout().unwrap_err());

        let past = [xyz[0], xyz[1], field("z", 14, datatype::FLOAT32)];
        let e = err(cloud(&past, &data, 16));
        assert!(e.contains("\"z\"") && e.contains("point_step 16"), "{e}");

        let no_z = [xyz[0], xyz[1]];
        assert!(err(cloud(&no_z, &data, 16)).contains("no field \"z\""));

        let twice = [xyz[0], xyz[1], xyz[2], field("x", 12, datatype::FLOAT32)];
        assert!(err(cloud(&twice, &data, 16)).contains("twice"));

        let int_y = [xyz[0], field("y", 4, datatype::INT32), xyz[2]];
        assert!(err(cloud(&int_y, &data, 16)).contains("\"y\""));

        let bad_type = [xyz[0], xyz[1], xyz[2], field("ring", 12, 9)];
        assert!(err(cloud(&bad_type, &data, 16)).contains("\"ring\""));

        let mut c = cloud(&xyz, &data, 16);
        c.row_step = 16;
        assert!(err(c).contains("row_step"));
        let c = cloud(&xyz, &data[..31], 16);
        let mut c2 = c;
        c2.width = 2;
        c2.row_step = 32;
        assert!(err(c2).contains("data is 31 bytes"));
    }

    #[test]
    fn float64_and_big_endian_read_the_same_points() {
        let pts = [
            [10.0f32, 1.0, 0.5],
            [20.25, -3.5, 1.0],
            [f32::NAN, 0.0, 0.0],
        ];
        let dims = GridDims::SEMANTIC_KITTI;
        let want =
            crate::voxelize::voxelize(&pts.map(|p| [p[0], p[1], p[2], 0.0]), None, dims).unwrap();
        for (dt, be) in [
            (datatype::FLOAT32, false),
            (datatype::FLOAT32, true),
            (datatype::FLOAT64, false),
            (datatype::FLOAT64, true),
        ] {
            let size = datatype_size(dt).unwrap();
            let step = 3 * size + 2;
            let mut data = vec![0u8; step * pts.len()];
            for (n, p) in pts.iter().enumerate() {
                for (a, &v) in p.iter().enumerate() {
                    let o = n * step + 2 + a * size;
                    let b: Vec<u8> = match (dt, be) {
                        (datatype::FLOAT32, false) => v.to_le_bytes().to_vec(),
                        (datatype::FLOAT32, true) => v.to_be_bytes().to_vec(),
                        (_, false) => (v as f64).to_le_bytes().to_vec(),
                        (_, true) => (v as f64).to_be_bytes().to_vec(),
                    };
                    data[o..o + size].copy_from_slice(&b);
                }
            }
            let fields = [
                field("x", 2, dt),
                field("y", 2 + size as u32, dt),
                field("z", 2 + 2 * size as u32, dt),
            ];
            let mut c = cloud(&fields, &data, step as u32);
            c.is_bigendian = be;
            let got = voxelize_cloud(&c, None, dims).unwrap();
            assert_eq!(got.grid, want.grid, "datatype {dt}, big-endian {be}");
            assert_eq!(got.stats, want.stats);
            assert_eq!(got.stats.occupied, 2);
        }
    }
}
