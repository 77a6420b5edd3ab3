//! From a received PointCloud2 to the library's borrowed view, and from a completion to the three
//! messages the node publishes: the voxels cloud (the ROS 1 node's layout, byte for byte), one
//! CUBE_LIST marker per class, and the status line.

use crate::msg::{ColorRgba, Header, Marker, MarkerArray, Point, PointCloud2, PointField};
use crate::Error;
use lmsc_runtime::embed::SceneCompletion;
use lmsc_runtime::engine::Engine;
use lmsc_runtime::formats::pointcloud2 as lib;
use lmsc_runtime::voxelize::SensorPose;
use std::collections::BTreeMap;

/// The output cloud's point_step: x, y, z float32, class uint8, 3 pad bytes, rgb float32.
pub const OUT_POINT_STEP: u32 = 20;

/// (name, offset, datatype) of the output cloud's fields.
pub const OUT_FIELDS: [(&str, u32, u8); 5] = [
    ("x", 0, lib::datatype::FLOAT32),
    ("y", 4, lib::datatype::FLOAT32),
    ("z", 8, lib::datatype::FLOAT32),
    ("class", 12, lib::datatype::UINT8),
    ("rgb", 16, lib::datatype::FLOAT32),
];

/// Calls `f` with the message borrowed as the library's [`lib::PointCloud2`], its layout checked
/// against the data (a field past `point_step`, no x, data shorter than declared: an error naming it).
pub fn with_borrowed<R>(
    msg: &PointCloud2,
    f: impl FnOnce(&lib::PointCloud2<'_>) -> Result<R, Error>,
) -> Result<R, Error> {
    let fields: Vec<lib::PointField<'_>> = msg
        .fields
        .iter()
        .map(|p| lib::PointField {
            name: &p.name,
            offset: p.offset,
            datatype: p.datatype,
            count: p.count,
        })
        .collect();
    let cloud = lib::PointCloud2 {
        fields: &fields,
        point_step: msg.point_step,
        row_step: msg.row_step,
        width: msg.width,
        height: msg.height,
        is_bigendian: msg.is_bigendian,
        is_dense: msg.is_dense,
        data: &msg.data,
    };
    cloud
        .layout()
        .map_err(|e| Error::Message(format!("{e:#}")))?;
    f(&cloud)
}

/// Name and colour of each class, from the graph's metadata.
#[derive(Clone, Debug)]
pub struct ClassTable {
    pub names: Vec<String>,
    pub colors: Vec<[u8; 3]>,
}

impl ClassTable {
    pub fn of(engine: &Engine) -> Result<ClassTable, Error> {
        let info = engine
            .graphs()
            .next()
            .ok_or_else(|| Error::Engine("the engine has no graph loaded".into()))?;
        let n = info.num_classes;
        Ok(ClassTable {
            names: (0..n)
                .map(|c| {
                    info.class_names
                        .get(c)
                        .cloned()
                        .unwrap_or_else(|| format!("class_{c}"))
                })
                .collect(),
            colors: (0..n)
                .map(|c| info.class_colors.get(c).copied().unwrap_or([255; 3]))
                .collect(),
        })
    }

    fn color(&self, class: u8) -> Result<[u8; 3], Error> {
        self.colors.get(class as usize).copied().ok_or_else(|| {
            Error::Engine(format!(
                "class {class} is outside the model's {} classes",
                self.colors.len()
            ))
        })
    }
}

/// PCL's packed rgb: 0x00RRGGBB read as a float32.
fn pack_rgb(c: [u8; 3]) -> f32 {
    f32::from_bits((u32::from(c[0]) << 16) | (u32::from(c[1]) << 8) | u32::from(c[2]))
}

/// The voxels cloud and the markers for `s`, stamped with `header`, centres in the cloud's frame
/// (`pose` undone). Built whole before anything is published.
pub fn build(
    header: &Header,
    s: &SceneCompletion,
    pose: Option<&SensorPose>,
    classes: &ClassTable,
) -> Result<(PointCloud2, MarkerArray), Error> {
    let n = s.occupied();
    let mut data = Vec::with_capacity(n * OUT_POINT_STEP as usize);
    let mut per_class: BTreeMap<u8, Vec<Point>> = BTreeMap::new();
    let mut bad = None;
    s.for_each_centre(pose, |c| {
        let color = match classes.color(c.class) {
            Ok(color) => color,
            Err(e) => {
                bad.get_or_insert(e);
                return;
            }
        };
        for v in c.xyz {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&[c.class, 0, 0, 0]);
        data.extend_from_slice(&pack_rgb(color).to_le_bytes());
        per_class.entry(c.class).or_default().push(Point {
            x: f64::from(c.xyz[0]),
            y: f64::from(c.xyz[1]),
            z: f64::from(c.xyz[2]),
        });
    });
    if let Some(e) = bad {
        return Err(e);
    }
    let width = u32::try_from(n)
        .map_err(|_| Error::Engine(format!("{n} voxels do not fit a PointCloud2")))?;
    let cloud = PointCloud2 {
        header: header.clone(),
        height: 1,
        width,
        fields: OUT_FIELDS
            .iter()
            .map(|&(name, offset, datatype)| PointField {
                name: name.into(),
                offset,
                datatype,
                count: 1,
            })
            .collect(),
        is_bigendian: false,
        point_step: OUT_POINT_STEP,
        row_step: OUT_POINT_STEP * width,
        data,
        is_dense: true,
    };
    let mut markers = vec![Marker {
        header: header.clone(),
        action: Marker::DELETEALL,
        ..Default::default()
    }];
    let size = f64::from(s.voxel_size);
    for (class, points) in per_class {
        let c = classes.color(class)?;
        let mut m = Marker {
            header: header.clone(),
            ns: classes
                .names
                .get(class as usize)
                .cloned()
                .unwrap_or_default(),
            id: i32::from(class),
            kind: Marker::CUBE_LIST,
            action: Marker::ADD,
            color: ColorRgba {
                r: f32::from(c[0]) / 255.0,
                g: f32::from(c[1]) / 255.0,
                b: f32::from(c[2]) / 255.0,
                a: 1.0,
            },
            points,
            ..Default::default()
        };
        m.scale = Point {
            x: size,
            y: size,
            z: size,
        };
        markers.push(m);
    }
    Ok((cloud, MarkerArray { markers }))
}

/// Where the scan's pose came from, as the status line spells it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseSource {
    /// tf: grid_frame <- the cloud's frame.
    Tf,
    /// The sensor_to_grid parameter (no grid_frame set).
    Parameter,
    /// Neither: the KITTI HDL-64E mount.
    Kitti,
    /// grid_frame is set but tf had no such transform: the parameter pose instead.
    FallbackParameter,
    /// grid_frame is set but tf had no such transform, and no parameter pose: the KITTI mount.
    FallbackKitti,
}

impl PoseSource {
    pub fn as_str(self) -> &'static str {
        match self {
            PoseSource::Tf => "tf",
            PoseSource::Parameter => "sensor_to_grid",
            PoseSource::Kitti => "kitti",
            PoseSource::FallbackParameter => "fallback:sensor_to_grid",
            PoseSource::FallbackKitti => "fallback:kitti",
        }
    }
}

/// What the status line reports about one completed scan.
#[derive(Clone, Debug)]
pub struct Status {
    pub seq: u64,
    pub stamp: crate::msg::Time,
    pub scale: usize,
    pub latency_ms: f64,
    pub points_in: usize,
    pub points_kept: usize,
    pub voxels: usize,
    pub dropped: u64,
    pub rejected: u64,
    pub pose: PoseSource,
}

impl std::fmt::Display for Status {
    /// The ROS 1 node's `key=value` line, plus the pose source: `seq=.. stamp=S.NNNNNNNNN scale=..
    /// latency_ms=.. points_in=.. points_kept=.. voxels=.. dropped=.. rejected=.. pose=..`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "seq={} stamp={}.{:09} scale={} latency_ms={:.2} points_in={} points_kept={} voxels={} \
             dropped={} rejected={} pose={}",
            self.seq,
            self.stamp.sec,
            self.stamp.nanosec,
            self.scale,
            self.latency_ms,
            self.points_in,
            self.points_kept,
            self.voxels,
            self.dropped,
            self.rejected,
            self.pose.as_str()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::grid::{GridDims, Scale};

    fn classes() -> ClassTable {
        ClassTable {
            names: (0..20).map(|c| format!("c{c}")).collect(),
            colors: (0..20).map(|c| [c as u8, 10, 255]).collect(),
        }
    }

    fn scene(labels: &[(usize, usize, usize, u8)]) -> SceneCompletion {
        let dims = GridDims::new(4, 2, 2);
        let mut l = vec![0u8; dims.len()];
        for &(x, y, z, c) in labels {
            l[dims.index(x, y, z)] = c;
        }
        SceneCompletion {
            scale: Scale::S1_8,
            dims,
            voxel_size: 1.6,
            origin: [0.0, -25.6, -2.0],
            labels: l,
            input: None,
        }
    }

    #[test]
    fn records_follow_the_ros1_layout_and_markers_group_by_class() {
        let h = Header {
            stamp: crate::msg::Time { sec: 7, nanosec: 5 },
            frame_id: "velodyne".into(),
        };
        let s = scene(&[(3, 1, 0, 9), (0, 0, 1, 1), (1, 0, 0, 9)]);
        let (cloud, markers) = build(&h, &s, None, &classes()).unwrap();
        assert_eq!(
            (cloud.width, cloud.height, cloud.point_step, cloud.row_step),
            (3, 1, 20, 60)
        );
        assert_eq!(cloud.data.len(), 60);
        assert_eq!(cloud.header, h);
        let rec = &cloud.data[0..20];
        assert_eq!(f32::from_le_bytes(rec[0..4].try_into().unwrap()), 0.8);
        assert_eq!(rec[12], 1);
        assert_eq!(
            f32::from_le_bytes(rec[16..20].try_into().unwrap()).to_bits(),
            0x01_0a_ff
        );
        assert_eq!(markers.markers[0].action, Marker::DELETEALL);
        let cubes: Vec<(i32, usize)> = markers.markers[1..]
            .iter()
            .map(|m| (m.id, m.points.len()))
            .collect();
        assert_eq!(cubes, [(1, 1), (9, 2)]);
        assert!(markers.markers.iter().all(|m| m.header == h));
        assert_eq!(markers.markers[2].scale.x, f64::from(1.6f32));
    }

    #[test]
    fn a_class_outside_the_table_fails_whole() {
        let s = scene(&[(0, 0, 0, 1), (1, 0, 0, 40)]);
        assert!(build(&Header::default(), &s, None, &classes()).is_err());
    }

    #[test]
    fn hostile_layouts_are_refused_before_the_library_reads_them() {
        let xyz = |n: &str, o| PointField {
            name: n.into(),
            offset: o,
            datatype: 7,
            count: 1,
        };
        let good = PointCloud2 {
            fields: vec![xyz("x", 0), xyz("y", 4), xyz("z", 8)],
            point_step: 16,
            width: 100,
            height: 1,
            row_step: 1600,
            data: vec![0; 1600],
            ..Default::default()
        };
        assert!(with_borrowed(&good, |_| Ok(())).is_ok());
        let mut no_x = good.clone();
        no_x.fields.remove(0);
        let mut short_step = good.clone();
        short_step.point_step = 8;
        short_step.row_step = 800;
        short_step.data.truncate(800);
        let mut short_data = good.clone();
        short_data.data.pop();
        let mut absurd = good.clone();
        absurd.width = u32::MAX;
        absurd.height = u32::MAX;
        for (what, m) in [
            ("no x", no_x),
            ("step", short_step),
            ("data", short_data),
            ("absurd", absurd),
        ] {
            let e = with_borrowed(&m, |_| Ok(())).unwrap_err();
            assert!(matches!(e, Error::Message(_)), "{what}: {e}");
        }
    }
}
