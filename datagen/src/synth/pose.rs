//! Where the simulated sensor is: its ego pose in the world (position, heading and tilt) and the
//! per-sequence tilt of real mounts over the road, measured on the real scans.

use super::geom::V3;
use super::random::{normal, uniform};
use lmsc_runtime::voxelize::SensorPose;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::TAU;

/// The LiDAR's nominal height above the road (KITTI's HDL-64E mount).
pub const MOUNT_HEIGHT: f64 = 1.73;

/// How the road plane sits in the sensor frame: the mean and spread over sequences of the ground
/// plane's slope along x and y (degrees) and of the sensor's height (m), measured by fitting a plane
/// to the road points (4-35 m) of the 100 real SemanticKITTI scans of sequences 00-07, 09, 10: pitch
/// 0.59 +- 0.36, roll -0.27 +- 1.41, height 1.77 +- 0.05; within a sequence the slopes vary by ~0.12.
/// A level sensor over a flat world (as before) put every road voxel in one z layer, where real roads
/// spread over 2-4.
const GROUND_PITCH_DEG: (f64, f64) = (0.59, 0.36);
const GROUND_ROLL_DEG: (f64, f64) = (-0.27, 1.41);
const GROUND_HEIGHT_M: (f64, f64) = (1.77, 0.05);
const GROUND_WOBBLE_DEG: f64 = 0.15;

/// The sensor's tilt over a sequence: per-sequence ground slopes and height, plus a slow wobble
/// (suspension, road grade).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tilt {
    /// Ground slope along the sensor's x and y, radians.
    pub pitch: f64,
    pub roll: f64,
    pub height: f64,
    /// Amplitude of the slow wobble of both slopes, radians.
    wobble: f64,
    phase: [f64; 2],
}

impl Tilt {
    /// The old level mount: a flat road at [`MOUNT_HEIGHT`] below the sensor.
    pub const LEVEL: Tilt = Tilt::fixed(0.0, 0.0, MOUNT_HEIGHT);

    /// Constant slopes (radians) and height, no wobble.
    pub const fn fixed(pitch: f64, roll: f64, height: f64) -> Tilt {
        Tilt {
            pitch,
            roll,
            height,
            wobble: 0.0,
            phase: [0.0; 2],
        }
    }

    /// A sequence's tilt, drawn from the spread measured on the real scans.
    pub fn draw(rng: &mut ChaCha8Rng) -> Tilt {
        let mut gauss = |(mean, sd): (f64, f64), limit: f64| {
            (mean + sd * normal(rng)).clamp(mean - limit * sd, mean + limit * sd)
        };
        let pitch = gauss(GROUND_PITCH_DEG, 2.5).to_radians();
        let roll = gauss(GROUND_ROLL_DEG, 2.0).to_radians();
        let height = gauss(GROUND_HEIGHT_M, 2.5);
        let phase = [uniform(rng, 0.0, TAU), uniform(rng, 0.0, TAU)];
        Tilt {
            pitch,
            roll,
            height,
            wobble: GROUND_WOBBLE_DEG.to_radians(),
            phase,
        }
    }

    /// Ground slope angles (along x, along y) at time `t`.
    pub fn slopes_at(&self, t: f64) -> (f64, f64) {
        let w = self.wobble;
        (
            self.pitch + w * (0.31 * t + self.phase[0]).sin(),
            self.roll + w * (0.23 * t + self.phase[1]).sin(),
        )
    }
}

/// The ego LiDAR's pose in the simulated world: position, heading and tilt, the state the scene's
/// track gives at each scan time. The world's ground is flat, so the tilt is what makes the road slope
/// in the sensor frame as real roads do. As a rigid transform it is [`EgoPose::sensor_to_world`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoPose {
    pub position: V3,
    pub yaw: f64,
    /// Rotation about the sensor's y axis (positive: the ground rises ahead in the sensor frame).
    pub pitch: f64,
    /// Rotation about the sensor's x axis (positive: the ground falls to the left).
    pub roll: f64,
}

impl EgoPose {
    /// Sensor-to-world rotation `Rz(yaw) Ry(pitch) Rx(roll)`.
    pub fn rotation(&self) -> [[f64; 3]; 3] {
        let (sy, cy) = self.yaw.sin_cos();
        let (sp, cp) = self.pitch.sin_cos();
        let (sr, cr) = self.roll.sin_cos();
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    }

    /// The sensor-to-world rigid transform, as the runtime's one rigid type; errors only on a
    /// non-finite pose.
    pub fn sensor_to_world(&self) -> lmsc_runtime::Result<SensorPose> {
        let r = self.rotation();
        let p = self.position;
        SensorPose::from_matrix([
            [r[0][0], r[0][1], r[0][2], p[0]],
            [r[1][0], r[1][1], r[1][2], p[1]],
            [r[2][0], r[2][1], r[2][2], p[2]],
            [0.0, 0.0, 0.0, 1.0],
        ])
    }
}
