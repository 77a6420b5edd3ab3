//! PointCloud2 input against the `.bin` path on the real SemanticKITTI fixture scans: every layout a
//! driver publishes (padding, extra fields, uint8/uint16/float32 intensity, organized with NaN, float64,
//! big-endian, permuted fields) must give exactly the grid `voxelize` gives on the same scan.

mod common;

use lmsc_runtime::formats::pointcloud2::{datatype, voxelize_cloud, PointCloud2, PointField};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::{filter_reason, point_to_voxel, voxelize, SensorPose};

fn scan(frame: &str) -> Vec<[f32; 4]> {
    let dir = tempfile::tempdir().unwrap();
    read_scan(&common::fixture_file(dir.path(), &format!("{frame}.bin"))).unwrap()
}

/// A field of a test layout: name, offset, datatype.
type Spec = (&'static str, u32, u8);

/// Writes `points` in a layout: `fields` (x/y/z/intensity get the point's values, other fields a
/// counter), `point_step`, `width` points per row (rows padded to `row_step`, the tail of the last row
/// filled with NaN points), either byte order.
struct Layout {
    fields: Vec<Spec>,
    point_step: u32,
    width: Option<u32>,
    row_pad: u32,
    big_endian: bool,
}

struct Message {
    fields: Vec<(String, u32, u8)>,
    point_step: u32,
    row_step: u32,
    width: u32,
    height: u32,
    big_endian: bool,
    data: Vec<u8>,
}

impl Message {
    fn fields(&self) -> Vec<PointField<'_>> {
        self.fields
            .iter()
            .map(|(n, o, d)| PointField {
                name: n,
                offset: *o,
                datatype: *d,
                count: 1,
            })
            .collect()
    }
}

fn put(out: &mut [u8], dt: u8, v: f64, be: bool) {
    macro_rules! w {
        ($t:ty) => {{
            let b = if be {
                (v as $t).to_be_bytes()
            } else {
                (v as $t).to_le_bytes()
            };
            out[..b.len()].copy_from_slice(&b);
        }};
    }
    match dt {
        datatype::INT8 => w!(i8),
        datatype::UINT8 => w!(u8),
        datatype::INT16 => w!(i16),
        datatype::UINT16 => w!(u16),
        datatype::INT32 => w!(i32),
        datatype::UINT32 => w!(u32),
        datatype::FLOAT32 => w!(f32),
        datatype::FLOAT64 => w!(f64),
        _ => unreachable!(),
    }
}

fn encode(points: &[[f32; 4]], l: &Layout) -> Message {
    let n = points.len() as u32;
    let width = l.width.unwrap_or(n);
    let height = n.div_ceil(width);
    let row_step = width * l.point_step + l.row_pad;
    let mut data = vec![0xA5u8; (row_step * height) as usize];
    for slot in 0..(width * height) as usize {
        let (r, c) = (slot / width as usize, slot % width as usize);
        let base = r * row_step as usize + c * l.point_step as usize;
        let p = points.get(slot).copied().unwrap_or([f32::NAN; 4]);
        for &(name, off, dt) in &l.fields {
            let v = match name {
                "x" => p[0] as f64,
                "y" => p[1] as f64,
                "z" => p[2] as f64,
                "intensity" => p[3] as f64 * 255.0,
                _ => (slot % 64) as f64,
            };
            put(&mut data[base + off as usize..], dt, v, l.big_endian);
        }
    }
    Message {
        fields: l
            .fields
            .iter()
            .map(|&(n, o, d)| (n.to_string(), o, d))
            .collect(),
        point_step: l.point_step,
        row_step,
        width,
        height,
        big_endian: l.big_endian,
        data,
    }
}

fn cloud<'a>(m: &'a Message, fields: &'a [PointField<'a>]) -> PointCloud2<'a> {
    PointCloud2 {
        fields,
        point_step: m.point_step,
        row_step: m.row_step,
        width: m.width,
        height: m.height,
        is_bigendian: m.big_endian,
        is_dense: false,
        data: &m.data,
    }
}

use datatype::{FLOAT32 as F32, FLOAT64 as F64, UINT16 as U16, UINT8 as U8};

fn layouts() -> Vec<(&'static str, Layout)> {
    let l = |fields: Vec<Spec>, point_step, width, row_pad, big_endian| Layout {
        fields,
        point_step,
        width,
        row_pad,
        big_endian,
    };
    vec![
        (
            "KITTI xyzi float32 (the .bin bytes)",
            l(
                vec![
                    ("x", 0, F32),
                    ("y", 4, F32),
                    ("z", 8, F32),
                    ("intensity", 12, F32),
                ],
                16,
                None,
                0,
                false,
            ),
        ),
        (
            "velodyne driver: xyz, pad, intensity f32, ring u16, time f32",
            l(
                vec![
                    ("x", 0, F32),
                    ("y", 4, F32),
                    ("z", 8, F32),
                    ("intensity", 16, F32),
                    ("ring", 20, U16),
                    ("time", 24, F32),
                ],
                32,
                None,
                0,
                false,
            ),
        ),
        (
            "livox-like: xyz, intensity u8, tag u8, line u8 (unaligned point_step)",
            l(
                vec![
                    ("x", 0, F32),
                    ("y", 4, F32),
                    ("z", 8, F32),
                    ("intensity", 12, U8),
                    ("tag", 13, U8),
                    ("line", 14, U8),
                ],
                15,
                None,
                0,
                false,
            ),
        ),
        (
            "ouster-like: xyz, pad, intensity u16, reflectivity u16, ring u8",
            l(
                vec![
                    ("x", 0, F32),
                    ("y", 4, F32),
                    ("z", 8, F32),
                    ("intensity", 16, U16),
                    ("reflectivity", 18, U16),
                    ("ring", 20, U8),
                ],
                24,
                None,
                0,
                false,
            ),
        ),
        (
            "organized rows of 1900, NaN tail, padded rows",
            l(
                vec![
                    ("x", 0, F32),
                    ("y", 4, F32),
                    ("z", 8, F32),
                    ("intensity", 12, F32),
                ],
                16,
                Some(1900),
                12,
                false,
            ),
        ),
        (
            "float64 xyz, intensity f32",
            l(
                vec![
                    ("x", 0, F64),
                    ("y", 8, F64),
                    ("z", 16, F64),
                    ("intensity", 24, F32),
                ],
                32,
                None,
                0,
                false,
            ),
        ),
        (
            "big-endian float32, permuted fields",
            l(
                vec![
                    ("intensity", 0, U16),
                    ("z", 4, F32),
                    ("x", 8, F32),
                    ("y", 12, F32),
                ],
                16,
                None,
                0,
                true,
            ),
        ),
        (
            "big-endian float64, organized",
            l(
                vec![
                    ("x", 0, F64),
                    ("y", 8, F64),
                    ("z", 16, F64),
                    ("intensity", 24, F32),
                ],
                28,
                Some(2048),
                4,
                true,
            ),
        ),
        (
            "mixed float32/float64",
            l(
                vec![("x", 0, F64), ("y", 8, F32), ("z", 12, F64)],
                20,
                None,
                0,
                false,
            ),
        ),
    ]
}

#[test]
fn every_layout_gives_the_bin_grid_on_real_scans() {
    let dims = GridDims::SEMANTIC_KITTI;
    for frame in ["000000", "000005"] {
        let points = scan(frame);
        let want = voxelize(&points, None, dims).unwrap();
        assert!(want.stats.occupied > 10_000, "{:?}", want.stats);
        for (name, layout) in layouts() {
            let m = encode(&points, &layout);
            let fields = m.fields();
            let got = voxelize_cloud(&cloud(&m, &fields), None, dims)
                .unwrap_or_else(|e| panic!("{frame} {name}: {e:#}"));
            let differ = got
                .grid
                .iter()
                .zip(&want.grid)
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(differ, 0, "{frame} {name}: {differ} voxels differ");
            let (g, w) = (got.stats, want.stats);
            let padding = (m.width * m.height) as usize - points.len();
            assert_eq!(g.points, w.points + padding, "{frame} {name}");
            assert_eq!(
                g.dropped_non_finite,
                w.dropped_non_finite + padding,
                "{frame} {name}"
            );
            assert_eq!(
                (
                    g.kept,
                    g.occupied,
                    g.dropped_range,
                    g.dropped_ego_car,
                    g.dropped_outside_grid
                ),
                (
                    w.kept,
                    w.occupied,
                    w.dropped_range,
                    w.dropped_ego_car,
                    w.dropped_outside_grid
                ),
                "{frame} {name}"
            );
        }
    }
}

/// The identity pose changes nothing; a real pose runs the filters in the sensor frame and indexes the
/// transformed point, checked against the rule written out here on a real scan.
#[test]
fn sensor_pose_on_a_real_scan() {
    let dims = GridDims::SEMANTIC_KITTI;
    let points = scan("000000");
    let layout = &layouts()[1].1;
    let m = encode(&points, layout);
    let fields = m.fields();
    let c = cloud(&m, &fields);
    let plain = voxelize_cloud(&c, None, dims).unwrap();
    let ident = voxelize_cloud(&c, Some(&SensorPose::IDENTITY), dims).unwrap();
    assert_eq!(plain.grid, ident.grid);
    // A sensor 0.4 m higher than KITTI's, yawed by 5 degrees.
    let (s, co) = 5f64.to_radians().sin_cos();
    let pose = SensorPose::from_matrix([
        [co, -s, 0.0, 0.3],
        [s, co, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.4],
        [0.0, 0.0, 0.0, 1.0],
    ])
    .unwrap();
    let got = voxelize_cloud(&c, Some(&pose), dims).unwrap();
    let mut want = vec![0u8; dims.len()];
    for p in &points {
        let xyz = [p[0], p[1], p[2]];
        if filter_reason(xyz).is_some() {
            continue;
        }
        let (x, y, z) = (xyz[0] as f64, xyz[1] as f64, xyz[2] as f64);
        let g = [
            (co * x - s * y + 0.3) as f32,
            (s * x + co * y) as f32,
            (z + 0.4) as f32,
        ];
        if let Some(v) = point_to_voxel(g, dims) {
            want[v] = 1;
        }
    }
    assert_eq!(got.grid, want);
    let moved = got
        .grid
        .iter()
        .zip(&plain.grid)
        .filter(|(a, b)| a != b)
        .count();
    assert!(moved > 1000, "the pose moved only {moved} voxels");
    // Not rigid, or not a transform: refused with a reason.
    let mut scaled = [[0.0; 4]; 4];
    for (i, row) in scaled.iter_mut().enumerate() {
        row[i] = if i < 3 { 2.0 } else { 1.0 };
    }
    assert!(format!("{:#}", SensorPose::from_matrix(scaled).unwrap_err()).contains("orthonormal"));
    let mut proj = scaled;
    proj[0][0] = 1.0;
    proj[1][1] = 1.0;
    proj[2][2] = 1.0;
    proj[3][2] = 0.5;
    assert!(format!("{:#}", SensorPose::from_matrix(proj).unwrap_err()).contains("last row"));
}

/// Lying layouts over a real scan's bytes: one clear error naming what is wrong.
#[test]
fn malformed_messages_over_real_data_name_the_fault() {
    let dims = GridDims::SEMANTIC_KITTI;
    let points = scan("000005");
    let m = encode(&points, &layouts()[1].1);
    let fields = m.fields();
    let err = |c: PointCloud2<'_>| format!("{:#}", voxelize_cloud(&c, None, dims).unwrap_err());

    let mut c = cloud(&m, &fields);
    c.row_step -= 1;
    assert!(err(c).contains("row_step"), "{}", err(c));
    let mut c = cloud(&m, &fields);
    c.data = &m.data[..m.data.len() - 1];
    assert!(err(c).contains("data is"), "{}", err(c));
    let mut c = cloud(&m, &fields);
    c.point_step = 24; // `time` at 24 now lies past the point
    assert!(err(c).contains("\"time\""), "{}", err(c));
    let mut c = cloud(&m, &fields);
    c.height = 2;
    assert!(err(c).contains("declares"), "{}", err(c));
    let mut shifted = fields.clone();
    shifted[2].offset = 30;
    assert!(err(cloud(&m, &shifted)).contains("\"z\""));
}
