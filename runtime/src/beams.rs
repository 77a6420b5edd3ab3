//! Fewer LiDAR layers from a many-layer scan, the LMSCNet paper's way: keep every k-th layer (ring) of
//! the 64-layer HDL-64E scan, k = 64 / layers, so 32, 16 and 8 layers are every 2nd, 4th and 8th ring.
//! This is how a model trained on KITTI is checked against the 16- and 32-beam sensors most robots
//! carry, on real returns rather than simulated ones.
//!
//! Rings come from one of two places:
//! - [`Rings::from_scan_order`]: KITTI stores a scan ring by ring, top ring first, each ring sweeping
//!   its azimuth (measured counter-clockwise in [0, 2π) from the x axis) upwards from about 0. A new
//!   ring starts where that azimuth drops by more than π, but only once the ring so far has swept at
//!   least π/2 in small forward steps: the points a scan drops (no return) leave gaps, and a point just
//!   either side of the seam at azimuth 0 must not start a ring of its own. On every scan of the shared
//!   SemanticKITTI sequences this gives 64 rings of ~1,100-2,200 points with falling elevation.
//! - [`Rings::from_ids`]: a `ring` field of a PointCloud2 or PCD (Velodyne, Ouster and Hesai drivers
//!   write one); ring `r` of `n` is kept when `r % k == 0`.

use crate::error::{ensure, invalid, Result};
use crate::voxelize::PointSource;
use std::f32::consts::PI;

/// More rings than any spinning LiDAR has: scan order that yields more is not ring by ring.
pub const MAX_RINGS: usize = 256;

/// Azimuth a ring must have swept in small steps before a wrap may end it (see the module docs).
const MIN_SWEEP: f32 = PI / 2.0;

/// The ring of every point of a scan, and how many rings the sensor has.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rings {
    ring: Vec<u32>,
    count: usize,
}

impl Rings {
    /// Rings recovered from a scan stored ring by ring (KITTI's `.bin` order; see the module docs).
    /// Points without an azimuth (non-finite, or on the sensor's axis) stay in the current ring.
    pub fn from_scan_order<S: PointSource + ?Sized>(points: &S) -> Result<Rings> {
        let mut ring = Vec::with_capacity(points.num_points());
        let (mut current, mut last, mut swept) = (0u32, None::<f32>, 0.0f32);
        points.for_each_xyz(|[x, y, _]| {
            if x.is_finite() && y.is_finite() && x * x + y * y > 1e-12 {
                let a = y.atan2(x).rem_euclid(2.0 * PI);
                if let Some(prev) = last {
                    let step = a - prev;
                    if step < -PI && swept >= MIN_SWEEP {
                        current += 1;
                        swept = 0.0;
                    } else if (0.0..PI).contains(&step) {
                        swept += step;
                    }
                }
                last = Some(a);
            }
            ring.push(current);
        });
        let count = if ring.is_empty() {
            0
        } else {
            current as usize + 1
        };
        ensure!(
            count <= MAX_RINGS,
            invalid!(
                "the scan order gives {count} rings (more than {MAX_RINGS}): its points are not stored \
                 ring by ring as KITTI's are; give a cloud with a `ring` field instead"
            )
        );
        Ok(Rings { ring, count })
    }

    /// Rings from a cloud's `ring` field: one id per point, `0..n` for an `n`-ring sensor (the count
    /// is the largest id + 1, so rings with no return in this scan still count).
    pub fn from_ids(ids: &[u32]) -> Result<Rings> {
        let count = ids.iter().max().map_or(0, |&m| m as usize + 1);
        ensure!(
            count <= MAX_RINGS,
            invalid!(
                "ring id {} is past the {MAX_RINGS} rings any spinning LiDAR has: is this field the ring?",
                count - 1
            )
        );
        Ok(Rings {
            ring: ids.to_vec(),
            count,
        })
    }

    /// How many rings the sensor has (64 for KITTI's HDL-64E).
    pub fn count(&self) -> usize {
        self.count
    }

    /// The ring of each point, in point order.
    pub fn ring_of_points(&self) -> &[u32] {
        &self.ring
    }

    /// Points per ring.
    pub fn sizes(&self) -> Vec<usize> {
        let mut sizes = vec![0; self.count];
        for &r in &self.ring {
            sizes[r as usize] += 1;
        }
        sizes
    }

    /// Which points a `layers`-layer sensor would have returned: those of every k-th ring from ring 0,
    /// k = rings / layers. `layers` equal to the ring count keeps every point.
    pub fn keep_mask(&self, layers: usize) -> Result<Vec<bool>> {
        let k = self.stride(layers)?;
        Ok(self
            .ring
            .iter()
            .map(|&r| (r as usize).is_multiple_of(k))
            .collect())
    }

    /// k = rings / layers, or an error that says which layer counts this scan allows.
    pub fn stride(&self, layers: usize) -> Result<usize> {
        let n = self.count;
        ensure!(
            layers > 0 && layers <= n && n.is_multiple_of(layers),
            invalid!(
                "cannot keep {layers} layers of a {n}-ring scan: the layer count must divide the ring \
                 count (for 64 rings: 64, 32, 16, 8, 4, 2 or 1)"
            )
        );
        Ok(n / layers)
    }
}

/// A scan cut down to fewer layers, with its per-point labels when it had them.
#[derive(Clone, Debug)]
pub struct Subsampled {
    pub points: Vec<[f32; 4]>,
    pub labels: Option<Vec<u32>>,
    /// Rings of the original scan.
    pub rings: usize,
    /// Every `stride`-th ring was kept.
    pub stride: usize,
}

/// `points` (and their `labels`) at `layers` layers, rings taken from the scan order, or from `ring_ids`
/// (the cloud's `ring` field) when given.
pub fn keep_layers(
    points: &[[f32; 4]],
    labels: Option<&[u32]>,
    ring_ids: Option<&[u32]>,
    layers: usize,
) -> Result<Subsampled> {
    for (what, len) in [
        ("labels", labels.map(<[u32]>::len)),
        ("ring ids", ring_ids.map(<[u32]>::len)),
    ] {
        if let Some(len) = len {
            ensure!(
                len == points.len(),
                invalid!(
                    "{len} {what} for {} points: they must come from the same scan",
                    points.len()
                )
            );
        }
    }
    let rings = match ring_ids {
        Some(ids) => Rings::from_ids(ids)?,
        None => Rings::from_scan_order(points)?,
    };
    let stride = rings.stride(layers)?;
    let keep = rings.keep_mask(layers)?;
    let pick = |i: &usize| keep[*i];
    Ok(Subsampled {
        points: (0..points.len()).filter(pick).map(|i| points[i]).collect(),
        labels: labels.map(|l| (0..l.len()).filter(pick).map(|i| l[i]).collect()),
        rings: rings.count(),
        stride,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic HDL-64E-like scan: `n` rings top first, each sweeping azimuth from just above 0
    /// counter-clockwise to just below 2π, every `drop`-th point missing (no return).
    fn synthetic_scan(n: usize, per_ring: usize, drop: usize) -> Vec<[f32; 4]> {
        let mut pts = Vec::new();
        for r in 0..n {
            let elevation = (2.0 - 26.0 * r as f32 / (n - 1) as f32).to_radians();
            for j in 0..per_ring {
                if drop > 0 && (r * 7 + j) % drop == 0 {
                    continue;
                }
                let az = 2.0 * PI * (j as f32 + 0.5) / per_ring as f32;
                let d = 10.0 + (j % 13) as f32;
                pts.push([
                    d * elevation.cos() * az.cos(),
                    d * elevation.cos() * az.sin(),
                    d * elevation.sin(),
                    0.0,
                ]);
            }
        }
        pts
    }

    #[test]
    fn synthetic_scan_gives_its_rings_back() {
        for drop in [0, 3, 17] {
            let pts = synthetic_scan(64, 500, drop);
            let rings = Rings::from_scan_order(pts.as_slice()).unwrap();
            assert_eq!(rings.count(), 64, "drop every {drop}");
            // Every ring holds exactly the points generated on it.
            let want: Vec<usize> = (0..64)
                .map(|r| {
                    (0..500)
                        .filter(|j| drop == 0 || (r * 7 + j) % drop != 0)
                        .count()
                })
                .collect();
            assert_eq!(rings.sizes(), want, "drop every {drop}");
        }
    }

    #[test]
    fn a_point_either_side_of_the_seam_starts_no_ring() {
        let mut pts = synthetic_scan(8, 200, 0);
        // Ring 3 starts with points jittering across azimuth 0 (slightly negative y, then positive).
        let start = 3 * 200;
        pts[start][1] = -1e-3;
        pts[start + 2][1] = -1e-3;
        // A long gap (a quarter turn without returns) inside ring 5.
        pts.drain(5 * 200 + 20..5 * 200 + 70);
        let rings = Rings::from_scan_order(pts.as_slice()).unwrap();
        assert_eq!(rings.count(), 8);
        // The seam points stay with a ring of their own scan line (the last point before the wrap
        // goes to the previous ring, as in KITTI).
        let sizes = rings.sizes();
        assert!(sizes.iter().all(|&s| (140..=202).contains(&s)), "{sizes:?}");
    }

    #[test]
    fn keeps_every_kth_ring_and_all_at_full_count() {
        let pts = synthetic_scan(64, 100, 0);
        let labels: Vec<u32> = (0..pts.len() as u32).collect();
        let all = keep_layers(&pts, Some(&labels), None, 64).unwrap();
        assert_eq!(all.points, pts);
        assert_eq!(all.labels.as_deref(), Some(labels.as_slice()));
        for layers in [32, 16, 8] {
            let s = keep_layers(&pts, Some(&labels), None, layers).unwrap();
            assert_eq!((s.rings, s.stride), (64, 64 / layers));
            assert_eq!(s.points.len(), layers * 100);
            // Labels follow their points; ring r = label / 100 for this scan.
            let l = s.labels.unwrap();
            assert!(l
                .iter()
                .all(|&i| ((i / 100) as usize).is_multiple_of(64 / layers)));
            assert_eq!(s.points[100], pts[l[100] as usize]);
        }
    }

    #[test]
    fn ring_field_and_bad_requests() {
        // Velodyne's ring field counts from the bottom; every 2nd of 16 rings -> 8 layers.
        let ids: Vec<u32> = (0..160).map(|i| i % 16).collect();
        let pts: Vec<[f32; 4]> = (0..160).map(|i| [i as f32, 1.0, 0.0, 0.0]).collect();
        let s = keep_layers(&pts, None, Some(&ids), 8).unwrap();
        assert_eq!((s.rings, s.stride, s.points.len()), (16, 2, 80));
        assert!(s
            .points
            .iter()
            .all(|p| (p[0] as u32 % 16).is_multiple_of(2)));
        let e = |r: Result<Subsampled>| format!("{}", r.unwrap_err());
        assert!(e(keep_layers(&pts, None, Some(&ids), 12)).contains("must divide"));
        assert!(e(keep_layers(&pts, None, Some(&ids), 0)).contains("must divide"));
        assert!(e(keep_layers(&pts, None, Some(&ids), 32)).contains("16-ring"));
        assert!(e(keep_layers(&pts, None, Some(&ids[1..]), 8)).contains("same scan"));
        assert!(e(keep_layers(&pts, Some(&[1]), None, 8)).contains("1 labels for 160 points"));
        assert!(Rings::from_ids(&[0, 70_000]).is_err());
        // Shuffled points are not ring by ring.
        let mut state = 1u32;
        let noise: Vec<[f32; 4]> = (0..5000)
            .map(|_| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let a = (state >> 8) as f32 / (1 << 24) as f32 * 2.0 * PI;
                [a.cos(), a.sin(), 0.0, 0.0]
            })
            .collect();
        assert!(e(keep_layers(&noise, None, None, 8)).contains("not stored"));
        // An empty scan has no rings, so no layer count fits it.
        let empty: &[[f32; 4]] = &[];
        assert_eq!(Rings::from_scan_order(empty).unwrap().count(), 0);
    }
}
