//! The road: its centreline (sampled, with a hash for nearest-sample queries), its sections with
//! their piecewise-flat ground cross-sections, and the exact ray-ground intersection along them.

use super::super::geom::V3;
use super::grid2::Grid2;
use super::ids;

/// A ground zone across the road: signed lateral offsets (left positive), class and surface height.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Zone {
    pub d0: f64,
    pub d1: f64,
    pub label: u16,
    pub height: f64,
}

/// A stretch of road with one cross-section.
#[derive(Clone, Debug, PartialEq)]
pub struct Section {
    pub s0: f64,
    pub s1: f64,
    /// Ascending in `d`, covering (-inf, inf).
    pub zones: Vec<Zone>,
    pub road_half_width: f64,
    /// Dashed centre line (none where a median splits the road).
    pub centre_line: bool,
}

/// Highest ground surface; rays above it cannot hit the ground.
pub const GROUND_MAX_HEIGHT: f64 = 0.2;

/// The centreline, sampled every [`Road::SPACING`] metres, with a hash for nearest-sample queries.
pub struct Road {
    pub points: Vec<[f64; 2]>,
    pub headings: Vec<f64>,
    pub sections: Vec<Section>,
    hash: Grid2,
}

impl Road {
    pub const SPACING: f64 = 0.5;

    pub fn new(points: Vec<[f64; 2]>, headings: Vec<f64>, sections: Vec<Section>) -> Road {
        let mut hash = Grid2::covering(points.iter().map(|p| [p[0], p[1], p[0], p[1]]), 8.0, 1.0);
        for (i, p) in points.iter().enumerate() {
            hash.insert([p[0], p[1], p[0], p[1]], i as u32);
        }
        Road {
            points,
            headings,
            sections,
            hash,
        }
    }

    pub fn length(&self) -> f64 {
        (self.points.len().saturating_sub(1)) as f64 * Self::SPACING
    }

    /// Position and heading at arc length `s` (clamped to the road).
    pub fn at(&self, s: f64) -> ([f64; 2], f64) {
        let n = self.points.len();
        let f = (s / Self::SPACING).clamp(0.0, (n - 1) as f64);
        let i = (f as usize).min(n.saturating_sub(2));
        let w = f - i as f64;
        let (a, b) = (self.points[i], self.points[i + 1]);
        let h = self.headings[i] + w * (self.headings[i + 1] - self.headings[i]);
        ([a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])], h)
    }

    /// World point at arc length `s` and lateral offset `d` (left positive).
    pub fn point(&self, s: f64, d: f64) -> [f64; 2] {
        let (p, h) = self.at(s);
        [p[0] - d * h.sin(), p[1] + d * h.cos()]
    }

    /// `(s, d)` of a world point from the nearest centreline sample (exact on straights, cm-level on
    /// the gentle curves generated here).
    pub fn project(&self, p: [f64; 2]) -> (f64, f64) {
        let mut best = (f64::INFINITY, 0usize);
        let mut r = 1;
        // Widen the search until a sample is found; the road corridor keeps this to one or two rings.
        while best.0.is_infinite() && r < 64 {
            self.hash.for_each_near(p, r, |i| {
                let q = self.points[i as usize];
                let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
                if d2 < best.0 {
                    best = (d2, i as usize);
                }
            });
            r *= 2;
        }
        let i = best.1;
        let q = self.points[i];
        let h = self.headings[i];
        let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
        let s = i as f64 * Self::SPACING + dx * h.cos() + dy * h.sin();
        let d = -dx * h.sin() + dy * h.cos();
        (s, d)
    }

    pub fn section(&self, s: f64) -> &Section {
        let i = self.sections.partition_point(|sec| sec.s1 <= s);
        &self.sections[i.min(self.sections.len() - 1)]
    }

    /// Ground label at `(s, d)`: the zone's class, with lane markings painted on the road.
    fn ground_label(sec: &Section, zone: &Zone, s: f64, d: f64) -> u16 {
        if zone.label == ids::ROAD {
            let edge = sec.road_half_width - 0.3;
            if (d.abs() - edge).abs() < 0.08
                || (sec.centre_line && d.abs() < 0.08 && s.rem_euclid(9.0) < 3.0)
            {
                return ids::LANE_MARKING;
            }
        }
        zone.label
    }

    /// First ground hit of the ray `o + t d` with `t <= max_t`: `(t, label, normal)`.
    ///
    /// Between the heights [`GROUND_MAX_HEIGHT`] and 0 the ray is treated as straight in `(s, d)` (the
    /// road is locally straight over those few metres); it crosses zones in order and stops at the
    /// first zone whose surface it reaches, on top or, at a step such as a kerb, on its side.
    pub fn ground_hit(&self, o: V3, d: V3, max_t: f64) -> Option<(f64, u16, V3)> {
        if d[2] >= -1e-9 || o[2] <= 0.0 {
            return None;
        }
        let t_top = ((GROUND_MAX_HEIGHT - o[2]) / d[2]).max(0.0);
        if t_top > max_t {
            return None;
        }
        let p = [o[0] + t_top * d[0], o[1] + t_top * d[1]];
        let (s, dd) = self.project(p);
        let sec = self.section(s);
        let (_, h) = self.at(s);
        let (ts, tn) = ((h.cos(), h.sin()), (-h.sin(), h.cos()));
        let ds_dt = d[0] * ts.0 + d[1] * ts.1;
        let dd_dt = d[0] * tn.0 + d[1] * tn.1;
        let mut zi = sec
            .zones
            .partition_point(|z| z.d1 <= dd)
            .min(sec.zones.len() - 1);
        let mut t = t_top;
        let mut cur_d = dd;
        let mut entered_side = false;
        loop {
            let z = sec.zones[zi];
            let t_surface = (z.height - o[2]) / d[2];
            let t_exit = if dd_dt > 1e-12 {
                t + (z.d1 - cur_d) / dd_dt
            } else if dd_dt < -1e-12 {
                t + (z.d0 - cur_d) / dd_dt
            } else {
                f64::INFINITY
            };
            if t_surface <= t_exit {
                let (t_hit, normal) = if t_surface <= t {
                    // Already below this zone's surface on entry: the ray meets its side (kerb face).
                    let sgn = if dd_dt > 0.0 { -1.0 } else { 1.0 };
                    (
                        t,
                        if entered_side {
                            [sgn * tn.0, sgn * tn.1, 0.0]
                        } else {
                            [0.0, 0.0, 1.0]
                        },
                    )
                } else {
                    (t_surface, [0.0, 0.0, 1.0])
                };
                if t_hit > max_t {
                    return None;
                }
                let s_hit = s + ds_dt * (t_hit - t_top);
                let d_hit = dd + dd_dt * (t_hit - t_top);
                return Some((t_hit, Self::ground_label(sec, &z, s_hit, d_hit), normal));
            }
            if t_exit > max_t {
                return None;
            }
            cur_d += dd_dt * (t_exit - t);
            t = t_exit;
            entered_side = true;
            zi = if dd_dt > 0.0 {
                (zi + 1).min(sec.zones.len() - 1)
            } else {
                zi.saturating_sub(1)
            };
        }
    }
}

/// A straight road `len` m long: terrain, sidewalk, an 8 m road, sidewalk (for tests).
#[cfg(test)]
pub(super) fn straight_road(len: f64) -> Road {
    let n = (len / Road::SPACING) as usize + 1;
    let pts = (0..n).map(|i| [i as f64 * Road::SPACING, 0.0]).collect();
    let zones = vec![
        Zone {
            d0: -1e9,
            d1: -6.0,
            label: ids::TERRAIN,
            height: 0.05,
        },
        Zone {
            d0: -6.0,
            d1: -4.0,
            label: ids::SIDEWALK,
            height: 0.15,
        },
        Zone {
            d0: -4.0,
            d1: 4.0,
            label: ids::ROAD,
            height: 0.0,
        },
        Zone {
            d0: 4.0,
            d1: 1e9,
            label: ids::SIDEWALK,
            height: 0.15,
        },
    ];
    let sec = Section {
        s0: 0.0,
        s1: len,
        zones,
        road_half_width: 4.0,
        centre_line: false,
    };
    Road::new(pts, vec![0.0; n], vec![sec])
}

#[cfg(test)]
mod tests {
    use super::super::super::geom::dot;
    use super::*;

    #[test]
    fn ground_hits_road_then_kerb() {
        let road = straight_road(200.0);
        assert_eq!(road.project([10.25, -3.0]), (10.25, -3.0));
        // Straight down onto the road.
        let (t, label, _) = road
            .ground_hit([10.0, 1.0, 1.73], [0.0, 0.0, -1.0], 100.0)
            .unwrap();
        assert!((t - 1.73).abs() < 1e-9 && label == ids::ROAD);
        // Down onto the sidewalk, 0.15 m higher.
        let (t, label, _) = road
            .ground_hit([10.0, -5.0, 1.73], [0.0, 0.0, -1.0], 100.0)
            .unwrap();
        assert!((t - 1.58).abs() < 1e-9 && label == ids::SIDEWALK);
        // Sideways and slightly down: meets the kerb face at d = -4 below 0.15 m.
        let dir = {
            let v: V3 = [0.0, -1.0, -0.02];
            let n = dot(v, v).sqrt();
            [v[0] / n, v[1] / n, v[2] / n]
        };
        let (t, label, n) = road.ground_hit([10.0, 0.0, 0.1], dir, 100.0).unwrap();
        let y = t * dir[1];
        assert!((y + 4.0).abs() < 1e-6, "hit at y = {y}");
        assert_eq!(label, ids::SIDEWALK);
        assert!(n[1] > 0.99, "kerb face normal {n:?}");
        assert!(road
            .ground_hit([10.0, 0.0, 1.73], [1.0, 0.0, 0.0], 100.0)
            .is_none());
    }
}
