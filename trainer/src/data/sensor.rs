//! Augmentations that model the LiDAR rather than the scene: a small yaw about the sensor (a vehicle
//! is never exactly aligned with the street, and flips alone give four headings), a small pitch (the
//! road ahead climbs or falls: in sequence 10 it falls below the grid's floor, in 09 it climbs 3 m over
//! 45 m, while most training scans sit on nearly level road), and dropped beams (real scans lose rings
//! to the sensor model, rain and dark surfaces; a 32-beam sensor sees half).
//!
//! Both work on voxel grids in voxel units, with the sensor at x = 0, laterally centred, and at the
//! SemanticKITTI height (z index 10 of 32, i.e. 2 m above the grid's floor), so they apply to any grid
//! the trainer sees, tests' tiny ones included.

use super::dataset::Sample;
use anyhow::Result;
use lmsc_runtime::grid::{GridDims, Scale, IGNORE_LABEL};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// How much of each a training run applies; the default applies neither.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SensorAugment {
    /// Yaw drawn uniformly from +-this many degrees per sample.
    #[serde(default)]
    pub yaw_deg: f32,
    /// Chance per sample of keeping only every other beam.
    #[serde(default)]
    pub beam_drop: f32,
    /// Pitch drawn uniformly from +-this many degrees per sample, about the sensor's lateral axis.
    #[serde(default)]
    pub pitch_deg: f32,
    /// Chance per sample of reading its input at 32, 16 or 8 layers instead (one drawn uniformly),
    /// where the dataset has those inputs ([`super::layers`]: the real frames); others keep theirs.
    #[serde(default)]
    pub layer_drop: f32,
    /// The first epoch (from 1) that `layer_drop` applies in; 0 and 1 both mean every epoch. Until
    /// then nothing is drawn for it, so the earlier epochs are those of the same run without it.
    #[serde(default)]
    pub layer_drop_from: usize,
}

impl SensorAugment {
    /// Refuses values that would silently do something else (a negative yaw, a chance above 1).
    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(
            (0.0..=180.0).contains(&self.yaw_deg),
            "--yaw {}: must be degrees in 0..=180",
            self.yaw_deg
        );
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.beam_drop),
            "--beam-drop {}: must be a probability in 0..=1",
            self.beam_drop
        );
        anyhow::ensure!(
            (0.0..=30.0).contains(&self.pitch_deg),
            "--pitch {}: must be degrees in 0..=30",
            self.pitch_deg
        );
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.layer_drop),
            "--layer-drop {}: must be a probability in 0..=1",
            self.layer_drop
        );
        anyhow::ensure!(
            self.layer_drop_from <= 1 || self.layer_drop > 0.0,
            "--layer-drop-from {} needs layer dropout to start: give it a chance with --layer-drop P",
            self.layer_drop_from
        );
        Ok(())
    }

    /// What applies in epoch `epoch`: all of it, but no layer dropout before `layer_drop_from`.
    pub fn at_epoch(&self, epoch: usize) -> SensorAugment {
        SensorAugment {
            layer_drop: if epoch < self.layer_drop_from {
                0.0
            } else {
                self.layer_drop
            },
            ..*self
        }
    }

    /// Applies what is switched on; draws from `rng` only then, so runs without it stay as they were.
    pub fn apply(&self, sample: &mut Sample, rng: &mut impl Rng) -> Result<()> {
        if self.yaw_deg > 0.0 {
            let a = rng.random_range(-self.yaw_deg..=self.yaw_deg);
            rotate_sample(sample, a)?;
        }
        if self.pitch_deg > 0.0 {
            let a = rng.random_range(-self.pitch_deg..=self.pitch_deg);
            pitch_sample(sample, a)?;
        }
        if self.beam_drop > 0.0 && rng.random::<f32>() < self.beam_drop {
            drop_beams(sample, rng);
        }
        Ok(())
    }
}

/// HDL-64E elevation fan: the top beam and the spacing between beams, in degrees.
const TOP_BEAM_DEG: f32 = 2.0;
const BEAM_STEP_DEG: f32 = 26.8 / 63.0;
const BEAMS: i32 = 64;

/// The sensor's position in a grid's voxel units: (x, y, z) of its centre.
fn sensor(d: GridDims) -> [f32; 3] {
    [0.0, d.y as f32 / 2.0, d.z as f32 * 10.0 / 32.0]
}

/// Rotates the sample by `degrees` of yaw about the sensor, nearest voxel, every scale alike. Voxels
/// rotated in from outside the grid are empty in the input and ignored (255) in the labels: nothing
/// was observed there.
pub fn rotate_sample(sample: &mut Sample, degrees: f32) -> Result<()> {
    resample(sample, degrees, rotate_grid)
}

/// Applies one nearest-voxel rotation to the input (empty outside) and to every label scale (ignored
/// outside), so they stay aligned; zero degrees leaves the sample as it is.
fn resample(
    sample: &mut Sample,
    degrees: f32,
    rotate: fn(&[u8], GridDims, f32, u8) -> Vec<u8>,
) -> Result<()> {
    if degrees == 0.0 {
        return Ok(());
    }
    let d = sample.dims;
    sample.occupancy = rotate(&sample.occupancy, d, degrees, 0);
    for (scale, l) in Scale::ALL.iter().zip(sample.labels.iter_mut()) {
        *l = rotate(l, d.at(*scale)?, degrees, IGNORE_LABEL);
    }
    Ok(())
}

/// A file-layout grid rotated by `degrees` about the sensor; `outside` fills what comes from beyond it.
pub fn rotate_grid(grid: &[u8], d: GridDims, degrees: f32, outside: u8) -> Vec<u8> {
    let (sin, cos) = degrees.to_radians().sin_cos();
    let [_, sy, _] = sensor(d);
    let mut out = vec![outside; grid.len()];
    for x in 0..d.x {
        for y in 0..d.y {
            // The source of this voxel's centre: the inverse rotation.
            let (u, v) = (x as f32 + 0.5, y as f32 + 0.5 - sy);
            let (su, sv) = (cos * u + sin * v, -sin * u + cos * v + sy);
            if su < 0.0 || sv < 0.0 {
                continue;
            }
            let (sx, syi) = (su as usize, sv as usize);
            if sx >= d.x || syi >= d.y {
                continue;
            }
            let (dst, src) = (d.index(x, y, 0), d.index(sx, syi, 0));
            out[dst..dst + d.z].copy_from_slice(&grid[src..src + d.z]);
        }
    }
    out
}

/// Pitches the sample by `degrees` about the sensor's lateral (y) axis, nearest voxel, every scale
/// alike: positive raises what lies ahead, as when the road climbs. As for the yaw, what comes in from
/// beyond the grid is empty in the input and ignored in the labels.
pub fn pitch_sample(sample: &mut Sample, degrees: f32) -> Result<()> {
    resample(sample, degrees, pitch_grid)
}

/// A file-layout grid pitched by `degrees` about the sensor; `outside` fills what comes from beyond it.
pub fn pitch_grid(grid: &[u8], d: GridDims, degrees: f32, outside: u8) -> Vec<u8> {
    let (sin, cos) = degrees.to_radians().sin_cos();
    let [_, _, sz] = sensor(d);
    // The source (x, z) of every output (x, z): the inverse rotation, the same for every y.
    let source = |x: usize, z: usize| {
        let (u, w) = (x as f32 + 0.5, z as f32 + 0.5 - sz);
        let (su, sw) = (cos * u + sin * w, -sin * u + cos * w + sz);
        (su >= 0.0 && sw >= 0.0)
            .then_some((su as usize, sw as usize))
            .filter(|&(sx, szi)| sx < d.x && szi < d.z)
    };
    let mut out = vec![outside; grid.len()];
    for x in 0..d.x {
        for z in 0..d.z {
            let Some((sx, szi)) = source(x, z) else {
                continue;
            };
            for y in 0..d.y {
                out[d.index(x, y, z)] = grid[d.index(sx, y, szi)];
            }
        }
    }
    out
}

/// Which of the 64 beams a voxel centre lies on, by its elevation seen from the sensor; `None` outside
/// the fan.
fn beam_of(d: GridDims, x: usize, y: usize, z: usize) -> Option<i32> {
    let [_, sy, sz] = sensor(d);
    let (u, v, w) = (x as f32 + 0.5, y as f32 + 0.5 - sy, z as f32 + 0.5 - sz);
    let elevation = w.atan2((u * u + v * v).sqrt()).to_degrees();
    let b = ((TOP_BEAM_DEG - elevation) / BEAM_STEP_DEG).round() as i32;
    (0..BEAMS).contains(&b).then_some(b)
}

/// Removes the input voxels lying on every other beam (odd or even, at random): the scan a 32-beam
/// sensor would give. Labels stay: the scene did not change, only what was seen of it.
pub fn drop_beams(sample: &mut Sample, rng: &mut impl Rng) {
    let parity = rng.random_range(0..2);
    let d = sample.dims;
    for x in 0..d.x {
        for y in 0..d.y {
            let at = d.index(x, y, 0);
            for z in 0..d.z {
                if sample.occupancy[at + z] != 0
                    && beam_of(d, x, y, z).is_some_and(|b| b % 2 == parity)
                {
                    sample.occupancy[at + z] = 0;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn grid(d: GridDims, f: impl Fn(usize, usize, usize) -> u8) -> Vec<u8> {
        let mut g = vec![0; d.len()];
        for x in 0..d.x {
            for y in 0..d.y {
                for z in 0..d.z {
                    g[d.index(x, y, z)] = f(x, y, z);
                }
            }
        }
        g
    }

    #[test]
    fn a_yaw_turns_a_voxel_about_the_sensor_counter_clockwise() {
        let d = GridDims::new(32, 64, 4);
        // A voxel 20 ahead of the sensor, on its axis.
        let g = grid(d, |x, y, z| (x == 20 && y == 32 && z == 1) as u8);
        let r = rotate_grid(&g, d, 30.0, 7);
        // +30 degrees, seen from above, moves it to the left (+y): (20.5, 0.5) -> (17.5, 10.7).
        assert_eq!(r[d.index(17, 42, 1)], 1);
        assert!((1..=2).contains(&r.iter().filter(|&&v| v == 1).count()));
        // What turns in from beyond the grid was never observed.
        assert_eq!(r[d.index(0, 0, 0)], 7);
        assert_eq!(r[d.index(20, 32, 1)], 0);
    }

    #[test]
    fn a_small_yaw_keeps_what_lies_near_the_sensor_axis_and_zero_yaw_changes_nothing() {
        let d = GridDims::new(64, 64, 8);
        let g = grid(d, |x, y, z| ((x * 7 + y * 3 + z) % 5 == 0) as u8);
        assert_eq!(rotate_grid(&g, d, 0.0, 9), g);
        let r = rotate_grid(&g, d, 3.0, 9);
        // Near the sensor a 3 degree yaw moves a voxel by less than half a voxel.
        for x in 0..4 {
            for z in 0..8 {
                assert_eq!(r[d.index(x, 32, z)], g[d.index(x, 32, z)], "x {x} z {z}");
            }
        }
        assert_ne!(r, g);
    }

    #[test]
    fn a_pitch_raises_what_lies_ahead_and_zero_pitch_changes_nothing() {
        let d = GridDims::new(64, 8, 32);
        // A voxel 40 ahead of the sensor, at its height (z 10), in every y row.
        let g = grid(d, |x, _, z| (x == 40 && z == 10) as u8);
        assert_eq!(pitch_grid(&g, d, 0.0, 9), g);
        let r = pitch_grid(&g, d, 5.0, 9);
        // +5 degrees about the sensor (0, 10.5): (40.5, 0) -> (40.35, 3.53), i.e. voxel (40, 14).
        for y in 0..d.y {
            assert_eq!(r[d.index(40, y, 14)], 1, "row {y}");
            assert_eq!(r[d.index(40, y, 10)], 0, "row {y}");
        }
        assert_eq!(r.iter().filter(|&&v| v == 1).count(), d.y);
        // A downward pitch lowers it, and what came from above the grid was never observed.
        let r = pitch_grid(&g, d, -5.0, 9);
        assert_eq!(r[d.index(40, 3, 6)], 1);
        assert_eq!(r[d.index(63, 0, 31)], 9);
        assert_eq!(r[d.index(0, 0, 10)], 0, "the sensor's own voxel stays put");
    }

    #[test]
    fn a_pitched_sample_keeps_its_scales_on_one_slope() {
        let d = GridDims::new(64, 16, 32);
        // A level floor two layers thick; pitched, the floor ahead rises at every scale alike.
        let floor: Vec<u8> = grid(d, |_, _, z| (z < 2) as u8 * 9);
        let labels = Scale::ALL
            .iter()
            .map(|s| lmsc_runtime::pooling::pool_labels(&floor, d, *s).unwrap())
            .collect::<Vec<_>>();
        let mut s = Sample {
            dims: d,
            occupancy: floor.iter().map(|&l| (l != 0) as u8).collect(),
            labels,
        };
        pitch_sample(&mut s, 8.0).unwrap();
        // 8 degrees: 56 voxels ahead the floor has risen ~7.9 layers (to z 8-9).
        let top =
            |g: &[u8], d: GridDims, x: usize| (0..d.z).rev().find(|&z| g[d.index(x, 0, z)] == 9);
        let fine = top(&s.labels[0], d, 56).unwrap();
        assert!((8..=9).contains(&fine), "top {fine}");
        assert_eq!(s.occupancy[d.index(56, 0, fine)], 1);
        let d4 = d.at(Scale::S1_4).unwrap();
        let coarse = top(&s.labels[2], d4, 14).unwrap();
        assert!(
            (fine / 4).abs_diff(coarse) <= 1,
            "1:4 top {coarse} against 1:1 {fine}"
        );
    }

    #[test]
    fn out_of_range_settings_are_refused() {
        assert!(SensorAugment::default().validate().is_ok());
        for (yaw_deg, beam_drop, pitch_deg) in [
            (-1.0, 0.0, 0.0),
            (f32::NAN, 0.0, 0.0),
            (0.0, 1.5, 0.0),
            (0.0, -0.1, 0.0),
            (0.0, 0.0, -2.0),
            (0.0, 0.0, 45.0),
            (0.0, 0.0, f32::NAN),
        ] {
            let aug = SensorAugment {
                yaw_deg,
                beam_drop,
                pitch_deg,
                ..SensorAugment::default()
            };
            let err = aug.validate().unwrap_err();
            assert!(err.to_string().contains("must be"), "{err}");
        }
        for layer_drop in [-0.5, 1.01, f32::NAN] {
            let aug = SensorAugment {
                layer_drop,
                ..SensorAugment::default()
            };
            let err = aug.validate().unwrap_err();
            assert!(err.to_string().contains("--layer-drop"), "{err}");
        }
        let late_without_drop = SensorAugment {
            layer_drop_from: 40,
            ..SensorAugment::default()
        };
        let err = late_without_drop.validate().unwrap_err().to_string();
        assert!(
            err.contains("--layer-drop-from 40") && err.contains("--layer-drop P"),
            "{err}"
        );
    }

    #[test]
    fn layer_dropout_starts_at_its_epoch_and_nothing_else_waits() {
        let aug = SensorAugment {
            yaw_deg: 5.0,
            pitch_deg: 1.5,
            layer_drop: 0.2,
            layer_drop_from: 61,
            ..SensorAugment::default()
        };
        for epoch in [1, 60] {
            assert_eq!(
                aug.at_epoch(epoch),
                SensorAugment {
                    layer_drop: 0.0,
                    ..aug
                },
                "epoch {epoch}"
            );
        }
        for epoch in [61, 74] {
            assert_eq!(aug.at_epoch(epoch), aug, "epoch {epoch}");
        }
        let always = SensorAugment {
            layer_drop: 0.2,
            ..SensorAugment::default()
        };
        assert_eq!(always.at_epoch(1), always);
    }

    #[test]
    fn dropping_beams_removes_about_half_of_a_dense_column_and_keeps_the_labels() {
        let d = GridDims::new(256, 256, 32);
        // Everything below the sensor in a far band is occupied: many beams cross it.
        let occupancy = grid(d, |x, _, z| (x >= 200 && z < 10) as u8);
        let labels = Scale::ALL
            .iter()
            .map(|s| vec![3u8; d.at(*s).unwrap().len()])
            .collect::<Vec<_>>();
        let mut s = Sample {
            dims: d,
            occupancy: occupancy.clone(),
            labels: labels.clone(),
        };
        drop_beams(&mut s, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let (before, after) = (
            occupancy.iter().filter(|&&v| v != 0).count() as f64,
            s.occupancy.iter().filter(|&&v| v != 0).count() as f64,
        );
        assert!(
            (0.35..0.65).contains(&(after / before)),
            "{after} of {before} kept"
        );
        assert_eq!(s.labels, labels);
    }
}
