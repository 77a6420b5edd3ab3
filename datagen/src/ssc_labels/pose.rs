//! Pose algebra for the scan window, in f32 like the reference generator (voxelizer.md §2.6), so that points
//! near voxel boundaries land where they landed in the released files.

use anyhow::{bail, Result};
use lmsc_runtime::formats::poses::Mat4;

/// Homogeneous 4x4, row-major, f32.
pub type M4 = [[f32; 4]; 4];

pub const IDENTITY: M4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

pub fn to_f32(m: &Mat4) -> M4 {
    let mut r = [[0f32; 4]; 4];
    for (dst, src) in r.iter_mut().zip(m) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = *s as f32;
        }
    }
    r
}

pub fn mul(a: &M4, b: &M4) -> M4 {
    let mut r = [[0f32; 4]; 4];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// General 4x4 inverse by cofactors (the reference inverts generally, not as a rigid transform).
pub fn inverse(m: &M4) -> Option<M4> {
    let a: [f32; 16] = std::array::from_fn(|i| m[i / 4][i % 4]);
    let mut inv = [0f32; 16];
    inv[0] = a[5] * a[10] * a[15] - a[5] * a[11] * a[14] - a[9] * a[6] * a[15]
        + a[9] * a[7] * a[14]
        + a[13] * a[6] * a[11]
        - a[13] * a[7] * a[10];
    inv[4] = -a[4] * a[10] * a[15] + a[4] * a[11] * a[14] + a[8] * a[6] * a[15]
        - a[8] * a[7] * a[14]
        - a[12] * a[6] * a[11]
        + a[12] * a[7] * a[10];
    inv[8] = a[4] * a[9] * a[15] - a[4] * a[11] * a[13] - a[8] * a[5] * a[15]
        + a[8] * a[7] * a[13]
        + a[12] * a[5] * a[11]
        - a[12] * a[7] * a[9];
    inv[12] = -a[4] * a[9] * a[14] + a[4] * a[10] * a[13] + a[8] * a[5] * a[14]
        - a[8] * a[6] * a[13]
        - a[12] * a[5] * a[10]
        + a[12] * a[6] * a[9];
    inv[1] = -a[1] * a[10] * a[15] + a[1] * a[11] * a[14] + a[9] * a[2] * a[15]
        - a[9] * a[3] * a[14]
        - a[13] * a[2] * a[11]
        + a[13] * a[3] * a[10];
    inv[5] = a[0] * a[10] * a[15] - a[0] * a[11] * a[14] - a[8] * a[2] * a[15]
        + a[8] * a[3] * a[14]
        + a[12] * a[2] * a[11]
        - a[12] * a[3] * a[10];
    inv[9] = -a[0] * a[9] * a[15] + a[0] * a[11] * a[13] + a[8] * a[1] * a[15]
        - a[8] * a[3] * a[13]
        - a[12] * a[1] * a[11]
        + a[12] * a[3] * a[9];
    inv[13] = a[0] * a[9] * a[14] - a[0] * a[10] * a[13] - a[8] * a[1] * a[14]
        + a[8] * a[2] * a[13]
        + a[12] * a[1] * a[10]
        - a[12] * a[2] * a[9];
    inv[2] = a[1] * a[6] * a[15] - a[1] * a[7] * a[14] - a[5] * a[2] * a[15]
        + a[5] * a[3] * a[14]
        + a[13] * a[2] * a[7]
        - a[13] * a[3] * a[6];
    inv[6] = -a[0] * a[6] * a[15] + a[0] * a[7] * a[14] + a[4] * a[2] * a[15]
        - a[4] * a[3] * a[14]
        - a[12] * a[2] * a[7]
        + a[12] * a[3] * a[6];
    inv[10] = a[0] * a[5] * a[15] - a[0] * a[7] * a[13] - a[4] * a[1] * a[15]
        + a[4] * a[3] * a[13]
        + a[12] * a[1] * a[7]
        - a[12] * a[3] * a[5];
    inv[14] = -a[0] * a[5] * a[14] + a[0] * a[6] * a[13] + a[4] * a[1] * a[14]
        - a[4] * a[2] * a[13]
        - a[12] * a[1] * a[6]
        + a[12] * a[2] * a[5];
    inv[3] = -a[1] * a[6] * a[11] + a[1] * a[7] * a[10] + a[5] * a[2] * a[11]
        - a[5] * a[3] * a[10]
        - a[9] * a[2] * a[7]
        + a[9] * a[3] * a[6];
    inv[7] = a[0] * a[6] * a[11] - a[0] * a[7] * a[10] - a[4] * a[2] * a[11]
        + a[4] * a[3] * a[10]
        + a[8] * a[2] * a[7]
        - a[8] * a[3] * a[6];
    inv[11] = -a[0] * a[5] * a[11] + a[0] * a[7] * a[9] + a[4] * a[1] * a[11]
        - a[4] * a[3] * a[9]
        - a[8] * a[1] * a[7]
        + a[8] * a[3] * a[5];
    inv[15] = a[0] * a[5] * a[10] - a[0] * a[6] * a[9] - a[4] * a[1] * a[10]
        + a[4] * a[2] * a[9]
        + a[8] * a[1] * a[6]
        - a[8] * a[2] * a[5];
    let det = a[0] * inv[0] + a[1] * inv[4] + a[2] * inv[8] + a[3] * inv[12];
    if !det.is_finite() || det.abs() < 1e-12 {
        return None;
    }
    let s = 1.0 / det;
    Some(std::array::from_fn(|i| {
        std::array::from_fn(|j| inv[i * 4 + j] * s)
    }))
}

/// Converts camera-frame poses `P_t` (cam0 of scan t -> cam0 of scan 0) to LiDAR-frame poses
/// `V_t = Tr^-1 P_t Tr` (velodyne of scan t -> velodyne of scan 0).
pub fn velodyne_poses(poses: &[Mat4], tr: &Mat4) -> Result<Vec<M4>> {
    let tr = to_f32(tr);
    let Some(tr_inv) = inverse(&tr) else {
        bail!("calib.txt: Tr is not invertible; check that it is a rigid velodyne-to-camera transform");
    };
    Ok(poses
        .iter()
        .map(|p| mul(&mul(&tr_inv, &to_f32(p)), &tr))
        .collect())
}

/// `T_{a<-t} = V_a^-1 V_t`: maps LiDAR points of scan t into the anchor's LiDAR frame.
pub fn relative(v_a_inv: &M4, v_t: &M4) -> M4 {
    mul(v_a_inv, v_t)
}

/// Inverse of a pose, with an error naming the scan when it is singular.
pub fn invert_pose(m: &M4, scan: usize) -> Result<M4> {
    match inverse(m) {
        Some(inv) => Ok(inv),
        None => bail!("poses.txt line {}: the pose is not invertible", scan + 1),
    }
}

#[inline]
pub fn apply(m: &M4, p: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3])
}

pub fn translation(m: &M4) -> [f32; 3] {
    [m[0][3], m[1][3], m[2][3]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_of_rigid_transform() {
        let (c, s) = (0.6f32, 0.8f32);
        let m: M4 = [
            [c, -s, 0.0, 1.5],
            [s, c, 0.0, -2.0],
            [0.0, 0.0, 1.0, 0.25],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let inv = inverse(&m).unwrap();
        let id = mul(&m, &inv);
        for i in 0..4 {
            for j in 0..4 {
                assert!((id[i][j] - IDENTITY[i][j]).abs() < 1e-6, "{id:?}");
            }
        }
        let p = apply(&m, [1.0, 2.0, 3.0]);
        let q = apply(&inv, p);
        assert!(
            (q[0] - 1.0).abs() < 1e-5 && (q[1] - 2.0).abs() < 1e-5 && (q[2] - 3.0).abs() < 1e-5
        );
        assert!(inverse(&[[0.0; 4]; 4]).is_none());
    }

    /// With Tr = the KITTI axis permutation, a camera moving +z (forward) is a LiDAR moving +x.
    #[test]
    fn camera_forward_is_lidar_x() {
        let tr: Mat4 = [
            [0.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, -1.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mut p1 = [[0f64; 4]; 4];
        for (i, row) in p1.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        p1[2][3] = 2.0;
        let v = velodyne_poses(&[p1], &tr).unwrap();
        let t = translation(&v[0]);
        assert!(
            (t[0] - 2.0).abs() < 1e-6 && t[1].abs() < 1e-6 && t[2].abs() < 1e-6,
            "{t:?}"
        );
    }
}
