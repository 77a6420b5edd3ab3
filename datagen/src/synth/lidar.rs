//! A simulated Velodyne HDL-64E: 64 beams from +2 to -24.8 degrees elevation, ~0.09 degree azimuth steps,
//! first-hit returns up to `max_range`, Gaussian range noise, random drop-outs and a plausible remission.
//! Keeping every k-th beam simulates the paper's lower-resolution sensors (32/16/8 beams).

use super::pose::EgoPose;
use super::random::normal;
use super::world::{CastScratch, World};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Clone, Debug, PartialEq)]
pub struct LidarConfig {
    /// 64, 32, 16 or 8: every (64 / beams)-th beam of the HDL-64E is kept.
    pub beams: usize,
    pub azimuth_steps: usize,
    pub max_range: f64,
    pub min_range: f64,
    /// Standard deviation of the range noise (m).
    pub range_noise: f64,
    /// Probability that a return is lost.
    pub dropout: f64,
    /// Returns farther than this get label 0, as SemanticKITTI's annotators labelled only up to 50 m.
    pub label_range: Option<f64>,
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            beams: 64,
            azimuth_steps: 4000,
            max_range: 100.0,
            min_range: 0.9,
            range_noise: 0.02,
            dropout: 0.01,
            label_range: Some(50.0),
        }
    }
}

impl LidarConfig {
    pub fn validate(&self) -> Result<()> {
        if ![64, 32, 16, 8].contains(&self.beams) {
            bail!("beams must be 64, 32, 16 or 8 (got {})", self.beams);
        }
        if self.azimuth_steps < 8 || self.azimuth_steps > 100_000 {
            bail!(
                "azimuth steps must be 8..=100000 (got {})",
                self.azimuth_steps
            );
        }
        if !(self.max_range > self.min_range && self.min_range >= 0.0) {
            bail!(
                "LiDAR range {}..{} m is empty",
                self.min_range,
                self.max_range
            );
        }
        Ok(())
    }

    /// Elevation angles (radians) of the kept beams, top first.
    pub fn elevations(&self) -> Vec<f64> {
        let k = 64 / self.beams.clamp(1, 64);
        (0..64)
            .step_by(k)
            .map(|i| (2.0 - 26.8 * i as f64 / 63.0).to_radians())
            .collect()
    }
}

/// One scan: KITTI points (sensor frame x, y, z, remission) and SemanticKITTI labels (instance << 16 | id).
pub struct Scan {
    pub points: Vec<[f32; 4]>,
    pub labels: Vec<u32>,
}

/// Sweeps one revolution from `pose` at time `t`. `seed` fixes noise, drop-outs and foliage draws.
pub fn scan(world: &World, pose: &EgoPose, t: f64, cfg: &LidarConfig, seed: u64) -> Scan {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut scratch = CastScratch::new(world);
    let o = pose.position;
    let dynamic = world.dynamic_at(t, [o[0], o[1]], cfg.max_range);
    let rot = pose.rotation();
    let elevations = cfg.elevations();
    let mut points = Vec::with_capacity(elevations.len() * cfg.azimuth_steps / 2);
    let mut labels = Vec::with_capacity(points.capacity());
    for (b, &el) in elevations.iter().enumerate() {
        let (se, ce) = el.sin_cos();
        for a in 0..cfg.azimuth_steps {
            let az = std::f64::consts::TAU * a as f64 / cfg.azimuth_steps as f64;
            let (sa, ca) = az.sin_cos();
            let local = [ce * ca, ce * sa, se];
            let dir = rot.map(|row| row[0] * local[0] + row[1] * local[1] + row[2] * local[2]);
            let key = seed ^ ((b as u64) << 40 | a as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93);
            let Some(hit) = world.cast(o, dir, cfg.max_range, &dynamic, key, &mut scratch) else {
                continue;
            };
            // Draw noise for every hit, kept or not, so one return's fate does not shift the others.
            let noise = normal(&mut rng) * cfg.range_noise;
            let lost = rng.random::<f64>() < cfg.dropout;
            let jitter = normal(&mut rng) * 0.03;
            if lost || hit.t < cfg.min_range {
                continue;
            }
            let r = hit.t + noise;
            let remission = (hit.reflectivity as f64
                * (0.35 + 0.65 * hit.cos_incidence as f64)
                * (1.0 - 0.004 * r)
                + jitter)
                .clamp(0.0, 0.99);
            points.push([
                (local[0] * r) as f32,
                (local[1] * r) as f32,
                (local[2] * r) as f32,
                remission as f32,
            ]);
            let labelled = cfg.label_range.is_none_or(|lr| hit.t <= lr);
            labels.push(if labelled {
                ((hit.instance as u32) << 16) | hit.label as u32
            } else {
                0
            });
        }
    }
    Scan { points, labels }
}

#[cfg(test)]
mod tests {
    use super::super::pose::Tilt;
    use super::super::scene::{self, Layout};
    use super::*;

    /// Least-squares plane `z = a x + b y + c` through the points.
    fn plane(points: &[[f32; 4]]) -> [f64; 3] {
        let mut m = [[0.0f64; 4]; 3];
        for p in points {
            let r = [p[0] as f64, p[1] as f64, 1.0];
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] += r[i] * r[j];
                }
                m[i][3] += r[i] * p[2] as f64;
            }
        }
        // Gauss-Jordan on the 3x3 normal equations.
        for c in 0..3 {
            let piv = m[c][c];
            for v in m[c].iter_mut() {
                *v /= piv;
            }
            for r in 0..3 {
                if r != c {
                    let f = m[r][c];
                    let row = m[c];
                    for (v, w) in m[r].iter_mut().zip(row) {
                        *v -= f * w;
                    }
                }
            }
        }
        [m[0][3], m[1][3], m[2][3]]
    }

    /// The road, fitted in the sensor frame, slopes and sits as the scene's tilt says; a level tilt
    /// gives the old flat road 1.73 m below.
    #[test]
    fn the_road_plane_follows_the_sensor_tilt() {
        let cfg = LidarConfig {
            beams: 32,
            azimuth_steps: 1500,
            ..LidarConfig::default()
        };
        for (pitch, roll, height) in [(0.0, 0.0, 1.73), (1.2f64, -1.5f64, 1.8)] {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut sc = scene::generate(&mut rng, Layout::for_grid_half_width(25.6), 2.0);
            sc.tilt = Tilt::fixed(pitch.to_radians(), roll.to_radians(), height);
            let s = scan(&sc.world, &sc.ego_pose_at(0.0), 0.0, &cfg, 1);
            let road: Vec<[f32; 4]> = s
                .points
                .iter()
                .zip(&s.labels)
                .filter(|(p, &l)| {
                    let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
                    l & 0xFFFF == 40 && (4.0..30.0).contains(&r)
                })
                .map(|(p, _)| *p)
                .collect();
            assert!(road.len() > 1000, "{} road points", road.len());
            let [a, b, c] = plane(&road);
            let (da, db) = (a.atan().to_degrees(), b.atan().to_degrees());
            assert!(
                (da - pitch).abs() < 0.1,
                "slope along x {da} deg, want {pitch}"
            );
            assert!(
                (db - roll).abs() < 0.1,
                "slope along y {db} deg, want {roll}"
            );
            assert!((-c - height).abs() < 0.05, "height {} m, want {height}", -c);
        }
    }

    #[test]
    fn beam_subsets_keep_every_kth_beam() {
        let mut cfg = LidarConfig::default();
        let all = cfg.elevations();
        assert_eq!(all.len(), 64);
        assert!((all[0].to_degrees() - 2.0).abs() < 1e-9);
        assert!((all[63].to_degrees() + 24.8).abs() < 1e-9);
        cfg.beams = 16;
        let e = cfg.elevations();
        assert_eq!(e.len(), 16);
        assert_eq!(e[1], all[4]);
        cfg.beams = 12;
        assert!(cfg.validate().is_err());
    }
}
