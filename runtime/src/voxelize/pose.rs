//! Where the LiDAR sits: the rigid sensor-to-grid transform a non-KITTI mount passes in.

use crate::error::{bail, invalid, Result};

/// A rigid transform (composed, inverted, read from and written to a 4x4: the simulator's poses use
/// it too); as the voxelizer's pose, sensor to grid. The grid is SemanticKITTI's, defined in the
/// HDL-64E frame of the KITTI car (x forward, z up, the sensor 1.73 m above the road); a LiDAR mounted
/// at another height or orientation passes its pose in that frame so the network sees the geometry it
/// was trained on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorPose {
    /// Row-major rotation.
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

impl SensorPose {
    /// From a row-major 4x4 homogeneous matrix; errors unless it is finite, its last row is (0, 0, 0, 1)
    /// and its rotation is orthonormal with determinant +1 (within 1e-4), so it can be inverted exactly
    /// enough to map voxel centres back to the sensor frame.
    pub fn from_matrix(m: [[f64; 4]; 4]) -> Result<SensorPose> {
        if m.iter().flatten().any(|v| !v.is_finite()) {
            bail!(invalid!(
                "sensor pose: the 4x4 matrix has a non-finite entry"
            ));
        }
        if m[3] != [0.0, 0.0, 0.0, 1.0] {
            bail!(invalid!(
                "sensor pose: the last row of the 4x4 matrix must be 0 0 0 1, got {:?}",
                m[3]
            ));
        }
        let r = [
            [m[0][0], m[0][1], m[0][2]],
            [m[1][0], m[1][1], m[1][2]],
            [m[2][0], m[2][1], m[2][2]],
        ];
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                if (dot - want).abs() > 1e-4 {
                    bail!(invalid!("sensor pose: the rotation part is not orthonormal (rows {i} and {j} give {dot:.6}); pass a rigid transform"));
                }
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if det < 0.0 {
            bail!(invalid!("sensor pose: the rotation is a reflection (determinant {det:.4}); pass a proper rotation"));
        }
        Ok(SensorPose {
            r,
            t: [m[0][3], m[1][3], m[2][3]],
        })
    }

    /// The identity (a sensor mounted like KITTI's).
    pub const IDENTITY: SensorPose = SensorPose {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };

    pub fn is_identity(&self) -> bool {
        *self == Self::IDENTITY
    }

    /// The row-major 4x4 homogeneous matrix (what [`SensorPose::from_matrix`] reads).
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let (r, t) = (&self.r, &self.t);
        [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// `self * inner`: first `inner`, then `self` (chaining frames, e.g. sensor -> vehicle -> grid).
    pub fn compose(&self, inner: &SensorPose) -> SensorPose {
        let (a, b) = (&self.r, &inner.r);
        let dot = |i: usize, col: [f64; 3]| a[i][0] * col[0] + a[i][1] * col[1] + a[i][2] * col[2];
        SensorPose {
            r: std::array::from_fn(|i| {
                std::array::from_fn(|j| dot(i, [b[0][j], b[1][j], b[2][j]]))
            }),
            t: std::array::from_fn(|i| dot(i, inner.t) + self.t[i]),
        }
    }

    /// The inverse transform `[R^T | -R^T t]`, exact for a rigid one.
    pub fn inverse(&self) -> SensorPose {
        let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| self.r[j][i]));
        let t = std::array::from_fn(|i| {
            -(r[i][0] * self.t[0] + r[i][1] * self.t[1] + r[i][2] * self.t[2])
        });
        SensorPose { r, t }
    }

    /// Sensor frame -> grid frame (f64 arithmetic, rounded once to f32).
    #[inline]
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let p = [p[0] as f64, p[1] as f64, p[2] as f64];
        let row = |i: usize| {
            (self.r[i][0] * p[0] + self.r[i][1] * p[1] + self.r[i][2] * p[2] + self.t[i]) as f32
        };
        [row(0), row(1), row(2)]
    }

    /// Grid frame -> sensor frame.
    #[inline]
    pub fn apply_inverse(&self, g: [f32; 3]) -> [f32; 3] {
        let d = [
            g[0] as f64 - self.t[0],
            g[1] as f64 - self.t[1],
            g[2] as f64 - self.t[2],
        ];
        let col =
            |j: usize| (self.r[0][j] * d[0] + self.r[1][j] * d[1] + self.r[2][j] * d[2]) as f32;
        [col(0), col(1), col(2)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `compose` is the 4x4 product, `inverse` undoes it, `matrix` reads back what `from_matrix` took.
    #[test]
    fn rigid_algebra() {
        let (c, s) = (0.6f64, 0.8f64);
        let a = [
            [c, -s, 0.0, 1.5],
            [s, c, 0.0, -2.0],
            [0.0, 0.0, 1.0, 0.25],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let b = [
            [1.0, 0.0, 0.0, 3.0],
            [0.0, 0.0, -1.0, 0.5],
            [0.0, 1.0, 0.0, -1.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let (pa, pb) = (
            SensorPose::from_matrix(a).unwrap(),
            SensorPose::from_matrix(b).unwrap(),
        );
        assert_eq!(pa.matrix(), a);
        let ab = pa.compose(&pb).matrix();
        for i in 0..4 {
            for j in 0..4 {
                let want: f64 = (0..4).map(|k| a[i][k] * b[k][j]).sum();
                assert!((ab[i][j] - want).abs() < 1e-12, "{i},{j}: {ab:?}");
            }
        }
        let id = pa.compose(&pa.inverse()).matrix();
        let back = pa.inverse().compose(&pa).matrix();
        for (m, n) in [(id, "a a^-1"), (back, "a^-1 a")] {
            for (i, row) in m.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((v - want).abs() < 1e-12, "{n}: {m:?}");
                }
            }
        }
        let p = [1.0f32, 2.0, 3.0];
        let q = pa.compose(&pb).apply(p);
        let r = pa.apply(pb.apply(p));
        assert!((0..3).all(|k| (q[k] - r[k]).abs() < 1e-5), "{q:?} vs {r:?}");
    }
}
