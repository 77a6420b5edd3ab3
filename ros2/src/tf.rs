//! A small tf buffer: the transforms of `/tf_static` and the latest of each `/tf` edge, and the
//! lookup of `target <- source` through the tree (up from both frames to a common ancestor), as a
//! row-major 4x4 for [`lmsc_runtime::voxelize::SensorPose`].
//!
//! Dynamic edges are taken as their latest value, not interpolated at the scan's stamp: the sensor
//! pose inside a vehicle frame changes slowly if at all, and a scan waits for nothing.

use crate::msg::{TfMessage, Transform, TransformStamped};
use std::collections::HashMap;

/// A rigid transform: row-major rotation and translation (maps child-frame points into the parent).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rigid {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Rigid {
    pub const IDENTITY: Rigid = Rigid {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };

    /// From a ROS transform; `None` unless every number is finite and the quaternion has a length
    /// (it is normalized, as tf2 does).
    pub fn from_msg(t: &Transform) -> Option<Rigid> {
        let q = t.rotation;
        let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        let p = t.translation;
        if !(n.is_finite() && n > 1e-9 && p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return None;
        }
        let (x, y, z, w) = (q.x / n, q.y / n, q.z / n, q.w / n);
        Some(Rigid {
            r: [
                [
                    1.0 - 2.0 * (y * y + z * z),
                    2.0 * (x * y - z * w),
                    2.0 * (x * z + y * w),
                ],
                [
                    2.0 * (x * y + z * w),
                    1.0 - 2.0 * (x * x + z * z),
                    2.0 * (y * z - x * w),
                ],
                [
                    2.0 * (x * z - y * w),
                    2.0 * (y * z + x * w),
                    1.0 - 2.0 * (x * x + y * y),
                ],
            ],
            t: [p.x, p.y, p.z],
        })
    }

    /// `self * other`: first `other`, then `self`.
    pub fn then_after(&self, other: &Rigid) -> Rigid {
        let row = |i: usize| self.r[i];
        let r = std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|k| row(i)[k] * other.r[k][j]).sum())
        });
        let t = std::array::from_fn(|i| {
            self.t[i] + (0..3).map(|k| row(i)[k] * other.t[k]).sum::<f64>()
        });
        Rigid { r, t }
    }

    pub fn inverse(&self) -> Rigid {
        let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| self.r[j][i]));
        let t = std::array::from_fn(|i| -(0..3).map(|k| r[i][k] * self.t[k]).sum::<f64>());
        Rigid { r, t }
    }

    /// Row-major 4x4.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        std::array::from_fn(|i| match i {
            3 => [0.0, 0.0, 0.0, 1.0],
            _ => [self.r[i][0], self.r[i][1], self.r[i][2], self.t[i]],
        })
    }
}

/// tf2's frame names carry no leading '/'.
fn frame(name: &str) -> &str {
    name.trim_start_matches('/')
}

/// The transforms known so far, keyed by child frame (tf is a tree: one parent per frame).
#[derive(Debug, Default)]
pub struct TfBuffer {
    statics: HashMap<String, (String, Rigid)>,
    dynamics: HashMap<String, (String, Rigid)>,
    /// Transforms refused (non-finite, zero quaternion, empty frame names), for the log.
    pub refused: u64,
}

impl TfBuffer {
    /// Adds every transform of a `/tf` (`is_static` false) or `/tf_static` message.
    pub fn add(&mut self, msg: &TfMessage, is_static: bool) {
        for t in &msg.transforms {
            self.add_one(t, is_static);
        }
    }

    fn add_one(&mut self, t: &TransformStamped, is_static: bool) {
        let (parent, child) = (frame(&t.header.frame_id), frame(&t.child_frame_id));
        let Some(rigid) = Rigid::from_msg(&t.transform) else {
            self.refused += 1;
            return;
        };
        if parent.is_empty() || child.is_empty() || parent == child {
            self.refused += 1;
            return;
        }
        let map = if is_static {
            &mut self.statics
        } else {
            &mut self.dynamics
        };
        map.insert(child.to_string(), (parent.to_string(), rigid));
    }

    /// The edge child -> parent: the latest dynamic one, else the static one.
    fn parent_of(&self, child: &str) -> Option<&(String, Rigid)> {
        self.dynamics.get(child).or_else(|| self.statics.get(child))
    }

    /// (frame, transform from `start` into that frame) for `start` and each of its ancestors.
    fn chain(&self, start: &str) -> Vec<(String, Rigid)> {
        let mut out = vec![(start.to_string(), Rigid::IDENTITY)];
        // A cycle (a broken tf tree) ends the walk instead of looping.
        while out.len() <= self.statics.len() + self.dynamics.len() {
            let (f, acc) = match out.last() {
                Some((f, acc)) => (f.clone(), *acc),
                None => break,
            };
            let Some((parent, edge)) = self.parent_of(&f) else {
                break;
            };
            if out.iter().any(|(g, _)| g == parent) {
                break;
            }
            out.push((parent.clone(), edge.then_after(&acc)));
        }
        out
    }

    /// The transform mapping points of `source` into `target`; `None` when the two frames are not
    /// connected (yet).
    pub fn lookup(&self, target: &str, source: &str) -> Option<Rigid> {
        let (target, source) = (frame(target), frame(source));
        if target == source {
            return Some(Rigid::IDENTITY);
        }
        let up_source = self.chain(source);
        let up_target = self.chain(target);
        for (ancestor, source_to_anc) in &up_source {
            if let Some((_, target_to_anc)) = up_target.iter().find(|(f, _)| f == ancestor) {
                return Some(target_to_anc.inverse().then_after(source_to_anc));
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Header, Point, Quaternion};

    fn tf(parent: &str, child: &str, t: [f64; 3], q: [f64; 4]) -> TransformStamped {
        TransformStamped {
            header: Header {
                frame_id: parent.into(),
                ..Default::default()
            },
            child_frame_id: child.into(),
            transform: Transform {
                translation: Point {
                    x: t[0],
                    y: t[1],
                    z: t[2],
                },
                rotation: Quaternion {
                    x: q[0],
                    y: q[1],
                    z: q[2],
                    w: q[3],
                },
            },
        }
    }

    fn apply(r: &Rigid, p: [f64; 3]) -> [f64; 3] {
        let mut o = r.t;
        for (i, oi) in o.iter_mut().enumerate() {
            *oi += (0..3).map(|k| r.r[i][k] * p[k]).sum::<f64>();
        }
        o
    }

    fn near(a: [f64; 3], b: [f64; 3]) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-9)
    }

    const YAW90: [f64; 4] = [
        0.0,
        0.0,
        std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
    ];

    #[test]
    fn a_direct_static_edge_maps_sensor_points_into_the_grid() {
        let mut b = TfBuffer::default();
        b.add(
            &TfMessage {
                transforms: vec![tf(
                    "/lmsc_grid",
                    "velodyne",
                    [2.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                )],
            },
            true,
        );
        let r = b.lookup("lmsc_grid", "/velodyne").unwrap();
        assert!(near(apply(&r, [1.0, 1.0, 1.0]), [3.0, 1.0, 1.0]));
        // The other way round is the inverse.
        let back = b.lookup("velodyne", "lmsc_grid").unwrap();
        assert!(near(apply(&back, [3.0, 1.0, 1.0]), [1.0, 1.0, 1.0]));
        assert!(b.lookup("lmsc_grid", "camera").is_none());
    }

    #[test]
    fn chains_through_a_common_ancestor_mix_static_and_latest_dynamic_edges() {
        // base_link <- velodyne: 1 m up, yawed 90 degrees; base_link <- grid: 3 m forward (dynamic).
        let mut b = TfBuffer::default();
        b.add(
            &TfMessage {
                transforms: vec![tf("base_link", "velodyne", [0.0, 0.0, 1.0], YAW90)],
            },
            true,
        );
        b.add(
            &TfMessage {
                transforms: vec![tf(
                    "base_link",
                    "grid",
                    [9.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                )],
            },
            false,
        );
        b.add(
            &TfMessage {
                transforms: vec![tf(
                    "base_link",
                    "grid",
                    [3.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 2.0],
                )],
            },
            false,
        );
        let r = b.lookup("grid", "velodyne").unwrap();
        // velodyne x (1, 0, 0) -> base_link (0, 1, 1) -> grid (-3, 1, 1)
        assert!(
            near(apply(&r, [1.0, 0.0, 0.0]), [-3.0, 1.0, 1.0]),
            "{:?}",
            apply(&r, [1.0, 0.0, 0.0])
        );
        let m = r.matrix();
        assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
        assert!(lmsc_runtime::voxelize::SensorPose::from_matrix(m).is_ok());
    }

    #[test]
    fn broken_transforms_are_refused_and_cycles_end() {
        let mut b = TfBuffer::default();
        b.add(
            &TfMessage {
                transforms: vec![
                    tf("a", "b", [f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
                    tf("a", "b", [0.0; 3], [0.0; 4]),
                    tf("", "b", [0.0; 3], [0.0, 0.0, 0.0, 1.0]),
                    tf("x", "y", [1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
                    tf("y", "x", [1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
                ],
            },
            false,
        );
        assert_eq!(b.refused, 3);
        assert!(b.lookup("a", "b").is_none());
        assert!(b.lookup("z", "x").is_none());
        assert!(b.lookup("x", "y").is_some());
    }
}
