//! `~/occupancy`: the completion projected to a 2D `nav_msgs/msg/OccupancyGrid` by
//! [`lmsc_runtime::nav`], the rule the CLI's `--occupancy`, the C API and the ROS 1 node's `~occupancy`
//! share, and the parameters that shape it (the ROS 1 node's names).

use crate::msg::{Header, MapMetaData, OccupancyGrid, Point, Pose, Quaternion};
use crate::yaml::{number, show};
use crate::Error;
use lmsc_runtime::embed::SceneCompletion;
use lmsc_runtime::nav::{occupancy_grid, OccupancyOptions};
use lmsc_runtime::voxelize::SensorPose;
use ros2_client::ParameterValue;
use yaml_rust2::Yaml;

/// The parameters, in the order the node declares them.
pub const NAMES: [&str; 6] = [
    "occupancy",
    "obstacle_classes",
    "ground_classes",
    "band_min",
    "band_max",
    "nominal_ground_z",
];

/// Whether `~/occupancy` is published, and the projection's options (the library's by default).
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyParams {
    pub enabled: bool,
    pub options: OccupancyOptions,
}

impl Default for OccupancyParams {
    fn default() -> Self {
        OccupancyParams {
            enabled: true,
            options: OccupancyOptions::default(),
        }
    }
}

impl OccupancyParams {
    /// The parameters as ROS 2 declares them, in [`NAMES`] order.
    pub fn declared(&self) -> Vec<(&'static str, ParameterValue)> {
        let ids =
            |l: &[u8]| ParameterValue::IntegerArray(l.iter().map(|&c| i64::from(c)).collect());
        let o = &self.options;
        vec![
            (NAMES[0], ParameterValue::Boolean(self.enabled)),
            (NAMES[1], ids(&o.obstacle_classes)),
            (NAMES[2], ids(&o.ground_classes)),
            (NAMES[3], ParameterValue::Double(f64::from(o.band_min))),
            (NAMES[4], ParameterValue::Double(f64::from(o.band_max))),
            (
                NAMES[5],
                ParameterValue::Double(f64::from(o.nominal_ground_z)),
            ),
        ]
    }

    /// Sets `name` from `v`; false when it is none of [`NAMES`].
    pub fn apply(&mut self, name: &str, v: &Yaml, origin: &str) -> Result<bool, Error> {
        let bad = |want: &str| {
            Error::Config(format!(
                "parameter {name} ({origin}): expected {want}, got {}",
                show(v)
            ))
        };
        let metres = |v: &Yaml| {
            number(v)
                .filter(|m| m.is_finite())
                .map(|m| m as f32)
                .ok_or_else(|| bad("metres (a number)"))
        };
        let o = &mut self.options;
        match name {
            "occupancy" => self.enabled = v.as_bool().ok_or_else(|| bad("true or false"))?,
            "obstacle_classes" | "ground_classes" => {
                let list = classes(v).ok_or_else(|| {
                    bad("class ids 1..255: a list ([1, 2]) or a comma-separated string (\"1,2\")")
                })?;
                match name {
                    "obstacle_classes" => o.obstacle_classes = list,
                    _ => o.ground_classes = list,
                }
            }
            "band_min" => o.band_min = metres(v)?,
            "band_max" => o.band_max = metres(v)?,
            "nominal_ground_z" => o.nominal_ground_z = metres(v)?,
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// The options as the projection will take them (both lists, the band): checked at start, so a
    /// bad combination stops the node with one line instead of failing every scan.
    pub fn check(&self) -> Result<(), Error> {
        self.options
            .check()
            .map_err(|e| Error::Config(format!("occupancy parameters: {e}")))
    }
}

/// A list of class ids: a YAML list of integers, a comma-separated string (what `-p x:=9,10` gives),
/// one integer, or an empty list.
fn classes(v: &Yaml) -> Option<Vec<u8>> {
    let id = |i: i64| u8::try_from(i).ok().filter(|&c| c > 0);
    match v {
        Yaml::Array(a) => a.iter().map(|c| c.as_i64().and_then(id)).collect(),
        Yaml::Integer(i) => id(*i).map(|c| vec![c]),
        Yaml::String(s) => s
            .split(',')
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .map(|t| t.parse().ok().and_then(id))
            .collect(),
        _ => None,
    }
}

/// The grid of `s` stamped with `header`, its origin the grid's corner in the cloud's frame: with a
/// `pose` (sensor -> grid) the corner is taken back through it and the map's axes are the grid's, as
/// the ROS 1 node publishes them.
pub fn build(
    header: &Header,
    s: &SceneCompletion,
    pose: Option<&SensorPose>,
    options: &OccupancyOptions,
) -> Result<OccupancyGrid, Error> {
    let g =
        occupancy_grid(s, options).map_err(|e| Error::Engine(format!("occupancy grid: {e:#}")))?;
    let corner = g.origin.map(f64::from);
    let origin = match pose {
        None => Pose {
            position: Point {
                x: corner[0],
                y: corner[1],
                z: corner[2],
            },
            orientation: Quaternion::default(),
        },
        Some(p) => grid_corner_in_sensor(&p.matrix(), corner),
    };
    let dim = |n: usize| {
        u32::try_from(n).map_err(|_| Error::Engine(format!("a {n}-cell side does not fit a map")))
    };
    Ok(OccupancyGrid {
        header: header.clone(),
        info: MapMetaData {
            map_load_time: header.stamp,
            resolution: g.resolution,
            width: dim(g.width)?,
            height: dim(g.height)?,
            origin,
        },
        data: g.data,
    })
}

/// `m` maps sensor points into the grid (`p_grid = R p_sensor + t`): the grid point `corner` in the
/// sensor frame is `R^T (corner - t)`, and the grid's axes there are `R^T`, as a unit quaternion.
fn grid_corner_in_sensor(m: &[[f64; 4]; 4], corner: [f64; 3]) -> Pose {
    let d: [f64; 3] = std::array::from_fn(|i| corner[i] - m[i][3]);
    let position: [f64; 3] = std::array::from_fn(|i| (0..3).map(|k| m[k][i] * d[k]).sum());
    // r = R^T, converted by the trace method (the largest-diagonal branch for accuracy).
    let r = |i: usize, j: usize| m[j][i];
    let tr = r(0, 0) + r(1, 1) + r(2, 2);
    let (x, y, z, w) = if tr > 0.0 {
        let s = 2.0 * (tr + 1.0).sqrt();
        (
            (r(2, 1) - r(1, 2)) / s,
            (r(0, 2) - r(2, 0)) / s,
            (r(1, 0) - r(0, 1)) / s,
            s / 4.0,
        )
    } else if r(0, 0) > r(1, 1) && r(0, 0) > r(2, 2) {
        let s = 2.0 * (1.0 + r(0, 0) - r(1, 1) - r(2, 2)).sqrt();
        (
            s / 4.0,
            (r(0, 1) + r(1, 0)) / s,
            (r(0, 2) + r(2, 0)) / s,
            (r(2, 1) - r(1, 2)) / s,
        )
    } else if r(1, 1) > r(2, 2) {
        let s = 2.0 * (1.0 + r(1, 1) - r(0, 0) - r(2, 2)).sqrt();
        (
            (r(0, 1) + r(1, 0)) / s,
            s / 4.0,
            (r(1, 2) + r(2, 1)) / s,
            (r(0, 2) - r(2, 0)) / s,
        )
    } else {
        let s = 2.0 * (1.0 + r(2, 2) - r(0, 0) - r(1, 1)).sqrt();
        (
            (r(0, 2) + r(2, 0)) / s,
            (r(1, 2) + r(2, 1)) / s,
            s / 4.0,
            (r(1, 0) - r(0, 1)) / s,
        )
    };
    Pose {
        position: Point {
            x: position[0],
            y: position[1],
            z: position[2],
        },
        orientation: Quaternion { x, y, z, w },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::Time;
    use crate::msg::Transform;
    use crate::tf::Rigid;
    use lmsc_runtime::grid::{GridDims, Scale};

    fn yaml(text: &str) -> Yaml {
        yaml_rust2::YamlLoader::load_from_str(text)
            .unwrap()
            .remove(0)
    }

    #[test]
    fn parameters_take_lists_strings_and_numbers_and_refuse_the_rest() {
        let mut p = OccupancyParams::default();
        assert!(p
            .apply("ground_classes", &yaml("[9, 10, 15]"), "-p")
            .unwrap());
        assert!(p
            .apply("obstacle_classes", &yaml("\"1,2, 13\""), "-p")
            .unwrap());
        assert!(p.apply("band_min", &yaml("-0.5"), "-p").unwrap());
        assert!(p.apply("band_max", &yaml("1"), "-p").unwrap());
        assert!(p.apply("nominal_ground_z", &yaml("-1.2"), "-p").unwrap());
        assert!(p.apply("occupancy", &yaml("false"), "-p").unwrap());
        assert!(!p.apply("scale", &yaml("4"), "-p").unwrap());
        let o = &p.options;
        assert_eq!(
            (o.ground_classes.as_slice(), o.obstacle_classes.as_slice()),
            (&[9, 10, 15][..], &[1, 2, 13][..])
        );
        assert_eq!(
            (o.band_min, o.band_max, o.nominal_ground_z, p.enabled),
            (-0.5, 1.0, -1.2, false)
        );
        let d = p.declared();
        assert!(d.iter().map(|(n, _)| *n).eq(NAMES));
        assert!(matches!(&d[2].1, ParameterValue::IntegerArray(v) if v == &[9, 10, 15]));
        for (name, v) in [
            ("ground_classes", "[0, 9]"),
            ("ground_classes", "[256]"),
            ("obstacle_classes", "car"),
            ("band_max", ".nan"),
            ("band_min", "low"),
            ("occupancy", "maybe"),
        ] {
            let e = p.apply(name, &yaml(v), "-p x").unwrap_err().to_string();
            assert!(e.contains(&format!("parameter {name} (-p x)")), "{e}");
        }
        let mut both = OccupancyParams::default();
        both.apply("ground_classes", &yaml("1"), "-p").unwrap();
        assert!(both
            .check()
            .unwrap_err()
            .to_string()
            .contains("class 1 is in both"));
        assert!(OccupancyParams::default().check().is_ok());
    }

    #[test]
    fn the_map_origin_is_the_grid_corner_in_the_clouds_frame() {
        let dims = GridDims::new(2, 2, 4);
        let mut labels = vec![0; dims.len()];
        labels[dims.index(0, 0, 1)] = 9; // road
        labels[dims.index(1, 0, 1)] = 9;
        labels[dims.index(1, 0, 2)] = 1; // a car on it
        let s = SceneCompletion {
            scale: Scale::S1_8,
            dims,
            voxel_size: 0.5,
            origin: [0.0, -0.5, -2.0],
            labels,
            input: None,
        };
        let header = Header {
            stamp: Time { sec: 7, nanosec: 9 },
            frame_id: "velodyne".into(),
        };
        let o = OccupancyOptions::default();
        let g = build(&header, &s, None, &o).unwrap();
        assert_eq!(
            (g.header.clone(), g.info.map_load_time),
            (header.clone(), header.stamp)
        );
        assert_eq!(
            (g.info.width, g.info.height, g.info.resolution),
            (2, 2, 0.5)
        );
        assert_eq!(g.data, vec![0, 100, -1, -1]);
        let p = g.info.origin.position;
        assert_eq!([p.x, p.y, p.z], [0.0, -0.5, f64::from(o.nominal_ground_z)]);
        // Sensor -> grid: a quarter turn about z, then 2 m along x. The grid corner (0, -0.5, -1.73) is
        // the sensor point R^T (corner - t), and the map's axes are R^T.
        let turn = Rigid::from_msg(&Transform {
            translation: Point {
                x: 2.0,
                y: 0.0,
                z: 0.0,
            },
            rotation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.5f64.sqrt(),
                w: 0.5f64.sqrt(),
            },
        })
        .unwrap();
        let pose = SensorPose::from_matrix(turn.matrix()).unwrap();
        let q = build(&header, &s, Some(&pose), &o).unwrap().info.origin;
        let near = |a: f64, b: f64| (a - b).abs() < 1e-6;
        let z0 = f64::from(o.nominal_ground_z);
        assert!(
            near(q.position.x, -0.5) && near(q.position.y, 2.0) && near(q.position.z, z0),
            "{q:?}"
        );
        let r = q.orientation;
        assert!(
            near(r.z, -(0.5f64.sqrt())) && near(r.w, 0.5f64.sqrt()),
            "{r:?}"
        );
        // Mapping the corner back through the map's pose and then the sensor pose gives the corner.
        let back = Rigid::from_msg(&Transform {
            translation: q.position,
            rotation: r,
        })
        .unwrap();
        let grid = turn.then_after(&back);
        assert!(
            near(grid.t[0], 0.0) && near(grid.t[1], -0.5) && near(grid.t[2], z0),
            "{grid:?}"
        );
    }
}
