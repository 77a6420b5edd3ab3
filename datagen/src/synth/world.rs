//! The street world as analytic geometry: a road centreline with a piecewise-flat ground cross-section
//! (road, parking, kerbs, sidewalks, terrain), plus labelled primitives for everything standing on it,
//! static ones in a uniform 2D grid and moving ones re-posed per frame. Ray casting is exact and cheap:
//! the ground is solved in closed form along the cross-section, primitives are tested only in the grid
//! cells the ray crosses.

use super::geom::{dot, Shape, Span, V3};

/// Raw SemanticKITTI ids used by the generator.
pub mod ids {
    pub const CAR: u16 = 10;
    pub const BICYCLE: u16 = 11;
    pub const MOTORCYCLE: u16 = 15;
    pub const TRUCK: u16 = 18;
    pub const OTHER_VEHICLE: u16 = 20;
    pub const PERSON: u16 = 30;
    pub const BICYCLIST: u16 = 31;
    pub const MOTORCYCLIST: u16 = 32;
    pub const ROAD: u16 = 40;
    pub const PARKING: u16 = 44;
    pub const SIDEWALK: u16 = 48;
    pub const OTHER_GROUND: u16 = 49;
    pub const BUILDING: u16 = 50;
    pub const FENCE: u16 = 51;
    pub const LANE_MARKING: u16 = 60;
    pub const VEGETATION: u16 = 70;
    pub const TRUNK: u16 = 71;
    pub const TERRAIN: u16 = 72;
    pub const POLE: u16 = 80;
    pub const TRAFFIC_SIGN: u16 = 81;
    pub const MOVING_CAR: u16 = 252;
    pub const MOVING_BICYCLIST: u16 = 253;
    pub const MOVING_PERSON: u16 = 254;
    pub const MOVING_MOTORCYCLIST: u16 = 255;
    pub const MOVING_BUS: u16 = 257;
    pub const MOVING_TRUCK: u16 = 258;
}

/// How a surface returns a beam.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Material {
    Solid,
    /// Foliage: the beam penetrates, returning at an exponentially distributed depth (mean free path, m),
    /// or passes through, so crowns fill with points over many scans.
    Porous {
        mean_free_path: f64,
    },
    /// Chain-link fences and the like: a hit with this probability at the entry, else pass through.
    Mesh {
        p_hit: f64,
    },
}

/// One labelled solid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prim {
    pub shape: Shape,
    pub label: u16,
    pub instance: u16,
    pub material: Material,
    /// Base remission in [0, 1].
    pub reflectivity: f32,
}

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

/// A uniform 2D grid of primitive indices over the world's footprint.
struct Grid2 {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<u32>>,
}

impl Grid2 {
    fn covering(bounds: impl Iterator<Item = [f64; 4]>, cell: f64, margin: f64) -> Grid2 {
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for r in bounds {
            b[0] = b[0].min(r[0]);
            b[1] = b[1].min(r[1]);
            b[2] = b[2].max(r[2]);
            b[3] = b[3].max(r[3]);
        }
        if !b[0].is_finite() {
            b = [0.0, 0.0, 1.0, 1.0];
        }
        let (x0, y0) = (b[0] - margin, b[1] - margin);
        let nx = (((b[2] + margin - x0) / cell).ceil() as usize).max(1);
        let ny = (((b[3] + margin - y0) / cell).ceil() as usize).max(1);
        Grid2 {
            x0,
            y0,
            cell,
            nx,
            ny,
            cells: vec![Vec::new(); nx * ny],
        }
    }

    fn cell_of(&self, x: f64, y: f64) -> (isize, isize) {
        (
            ((x - self.x0) / self.cell).floor() as isize,
            ((y - self.y0) / self.cell).floor() as isize,
        )
    }

    fn insert(&mut self, r: [f64; 4], id: u32) {
        let (i0, j0) = self.cell_of(r[0], r[1]);
        let (i1, j1) = self.cell_of(r[2], r[3]);
        for i in i0.max(0)..=i1.min(self.nx as isize - 1) {
            for j in j0.max(0)..=j1.min(self.ny as isize - 1) {
                self.cells[i as usize * self.ny + j as usize].push(id);
            }
        }
    }

    fn for_each_near(&self, p: [f64; 2], r: isize, mut f: impl FnMut(u32)) {
        let (ci, cj) = self.cell_of(p[0], p[1]);
        for i in (ci - r).max(0)..=(ci + r).min(self.nx as isize - 1) {
            for j in (cj - r).max(0)..=(cj + r).min(self.ny as isize - 1) {
                for &id in &self.cells[i as usize * self.ny + j as usize] {
                    f(id);
                }
            }
        }
    }

    /// Visits the cells the 2D ray crosses up to `max_t`, in order; `f(cell, t_exit)` returns false to stop.
    fn walk(&self, o: V3, d: V3, max_t: f64, mut f: impl FnMut(&[u32], f64) -> bool) {
        let (mut i, mut j) = self.cell_of(o[0], o[1]);
        let step = |v: f64| if v > 0.0 { 1isize } else { -1 };
        let (si, sj) = (step(d[0]), step(d[1]));
        let next_edge =
            |c: isize, s: isize, o0: f64| o0 + (c + if s > 0 { 1 } else { 0 }) as f64 * self.cell;
        let tx = |c: isize| {
            if d[0].abs() < 1e-12 {
                f64::INFINITY
            } else {
                (next_edge(c, si, self.x0) - o[0]) / d[0]
            }
        };
        let ty = |c: isize| {
            if d[1].abs() < 1e-12 {
                f64::INFINITY
            } else {
                (next_edge(c, sj, self.y0) - o[1]) / d[1]
            }
        };
        let (mut t_x, mut t_y) = (tx(i), ty(j));
        let (dt_x, dt_y) = (
            if d[0].abs() < 1e-12 {
                f64::INFINITY
            } else {
                self.cell / d[0].abs()
            },
            if d[1].abs() < 1e-12 {
                f64::INFINITY
            } else {
                self.cell / d[1].abs()
            },
        );
        let mut t = 0.0;
        while t <= max_t {
            let t_exit = t_x.min(t_y);
            let inside = i >= 0 && j >= 0 && (i as usize) < self.nx && (j as usize) < self.ny;
            if inside && !f(&self.cells[i as usize * self.ny + j as usize], t_exit) {
                return;
            }
            // Once outside and moving away there is nothing left to visit.
            if !inside
                && ((i < 0 && si < 0)
                    || (j < 0 && sj < 0)
                    || (i >= self.nx as isize && si > 0)
                    || (j >= self.ny as isize && sj > 0))
            {
                return;
            }
            t = t_exit;
            if t_x < t_y {
                i += si;
                t_x += dt_x;
            } else {
                j += sj;
                t_y += dt_y;
            }
        }
    }
}

/// A ray's first return.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub label: u16,
    pub instance: u16,
    pub reflectivity: f32,
    /// |cos| of the incidence angle.
    pub cos_incidence: f32,
}

/// Per-thread scratch for casting (mailboxing, so a primitive spanning several cells is tested once).
pub struct CastScratch {
    stamp: Vec<u32>,
    current: u32,
}

impl CastScratch {
    pub fn new(world: &World) -> Self {
        CastScratch {
            stamp: vec![0; world.prims.len()],
            current: 0,
        }
    }
}

/// Deterministic uniform in (0, 1) from a ray key and a primitive id (SplitMix64 finaliser).
fn hash_unit(key: u64, id: u64) -> f64 {
    let mut z = key ^ id.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
}

/// Where the ray returns from a primitive it crosses, if it does (materials decide).
fn return_t(p: &Prim, span: &Span, key: u64, id: u64, t_min: f64) -> Option<f64> {
    let t_in = span.t_in.max(t_min);
    match p.material {
        Material::Solid => Some(t_in),
        Material::Mesh { p_hit } => (hash_unit(key, id) < p_hit).then_some(t_in),
        Material::Porous { mean_free_path } => {
            let depth = -mean_free_path * hash_unit(key, id).ln();
            let t = t_in + depth;
            (t < span.t_out).then_some(t)
        }
    }
}

/// The whole static world plus the moving objects' tracks.
pub struct World {
    pub road: Road,
    pub prims: Vec<Prim>,
    grid: Grid2,
    pub movers: Vec<Mover>,
}

/// A moving object: a template (primitives in its own frame, x forward) driven along the road.
#[derive(Clone, Debug)]
pub struct Mover {
    pub template: Vec<Prim>,
    /// Arc length at time 0, lateral offset, speed along s (m/s, negative = oncoming).
    pub s0: f64,
    pub d: f64,
    pub speed: f64,
    /// Radius of the template's footprint around its origin, for culling.
    pub radius: f64,
}

impl Mover {
    /// The template's primitives placed at time `t` (s).
    pub fn posed(&self, road: &Road, t: f64) -> Vec<Prim> {
        let s = self.s0 + self.speed * t;
        let p = road.point(s, self.d);
        let (_, h) = road.at(s);
        let yaw = if self.speed < 0.0 {
            h + std::f64::consts::PI
        } else {
            h
        };
        self.template
            .iter()
            .map(|q| Prim {
                shape: q.shape.placed(p[0], p[1], yaw),
                ..*q
            })
            .collect()
    }
}

impl World {
    pub fn new(road: Road, prims: Vec<Prim>, movers: Vec<Mover>) -> World {
        let mut grid = Grid2::covering(
            prims
                .iter()
                .map(|p| p.shape.xy_bounds())
                .chain(road.points.iter().map(|p| [p[0], p[1], p[0], p[1]])),
            4.0,
            130.0,
        );
        for (i, p) in prims.iter().enumerate() {
            grid.insert(p.shape.xy_bounds(), i as u32);
        }
        World {
            road,
            prims,
            grid,
            movers,
        }
    }

    /// Moving objects near `center` at time `t`, already posed.
    pub fn dynamic_at(&self, t: f64, center: [f64; 2], radius: f64) -> Vec<(Prim, [f64; 3])> {
        let mut out = Vec::new();
        for m in &self.movers {
            let s = m.s0 + m.speed * t;
            if s < 0.0 || s > self.road.length() {
                continue;
            }
            let p = self.road.point(s, m.d);
            if (p[0] - center[0]).hypot(p[1] - center[1]) > radius + m.radius {
                continue;
            }
            for q in m.posed(&self.road, t) {
                out.push((q, [p[0], p[1], m.radius]));
            }
        }
        out
    }

    /// First return of the ray `o + t d` (d unit) within `max_t`. `dynamic` are the posed moving
    /// primitives with their bounding circles; `key` seeds the porous/mesh draws (one per ray).
    pub fn cast(
        &self,
        o: V3,
        d: V3,
        max_t: f64,
        dynamic: &[(Prim, [f64; 3])],
        key: u64,
        scratch: &mut CastScratch,
    ) -> Option<Hit> {
        let mut best: Option<(f64, &Prim, V3)> = None;
        let mut ground = None;
        let mut limit = max_t;
        if let Some((t, label, n)) = self.road.ground_hit(o, d, max_t) {
            limit = t;
            ground = Some((t, label, n));
        }
        // Moving objects: few, culled by their bounding circle.
        let dxy = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-12);
        for (k, (p, c)) in dynamic.iter().enumerate() {
            let (cx, cy) = (c[0] - o[0], c[1] - o[1]);
            let along = (cx * d[0] + cy * d[1]) / dxy;
            let perp2 = cx * cx + cy * cy - along * along;
            if perp2 > c[2] * c[2] || along < -c[2] {
                continue;
            }
            if let Some(span) = p.shape.intersect(o, d, 0.0) {
                let id = (self.prims.len() + k) as u64;
                if let Some(t) = return_t(p, &span, key, id, 0.0) {
                    if t < limit && t > 0.0 {
                        limit = t;
                        best = Some((t, p, span.normal));
                    }
                }
            }
        }
        scratch.current = scratch.current.wrapping_add(1);
        if scratch.current == 0 {
            scratch.stamp.fill(0);
            scratch.current = 1;
        }
        let stamp = scratch.current;
        let stamps = &mut scratch.stamp;
        let prims = &self.prims;
        self.grid.walk(o, d, limit, |cell, t_exit| {
            for &id in cell {
                let slot = &mut stamps[id as usize];
                if *slot == stamp {
                    continue;
                }
                *slot = stamp;
                let p = &prims[id as usize];
                if let Some(span) = p.shape.intersect(o, d, 0.0) {
                    if span.t_in >= limit {
                        continue;
                    }
                    if let Some(t) = return_t(p, &span, key, id as u64, 0.0) {
                        if t < limit && t > 0.0 {
                            limit = t;
                            best = Some((t, p, span.normal));
                        }
                    }
                }
            }
            // Anything in later cells is farther than this cell's exit.
            limit > t_exit
        });
        match best {
            Some((t, p, n)) => Some(Hit {
                t,
                label: p.label,
                instance: p.instance,
                reflectivity: p.reflectivity,
                cos_incidence: dot(n, d).abs() as f32,
            }),
            None => ground.map(|(t, label, n)| Hit {
                t,
                label,
                instance: 0,
                reflectivity: ground_reflectivity(label),
                cos_incidence: dot(n, d).abs() as f32,
            }),
        }
    }
}

fn ground_reflectivity(label: u16) -> f32 {
    match label {
        ids::LANE_MARKING => 0.75,
        ids::ROAD | ids::PARKING => 0.25,
        ids::SIDEWALK | ids::OTHER_GROUND => 0.3,
        _ => 0.35,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight_road(len: f64) -> Road {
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

    #[test]
    fn cast_finds_nearest_primitive_and_respects_materials() {
        let road = straight_road(200.0);
        let wall = Prim {
            shape: Shape::yawed_box([20.0, 0.0, 2.0], [0.5, 5.0, 2.0], 0.0),
            label: ids::BUILDING,
            instance: 0,
            material: Material::Solid,
            reflectivity: 0.5,
        };
        let mesh = Prim {
            shape: Shape::yawed_box([10.0, 0.0, 2.0], [0.05, 5.0, 2.0], 0.0),
            label: ids::FENCE,
            material: Material::Mesh { p_hit: 0.5 },
            ..wall
        };
        let world = World::new(road, vec![wall, mesh], vec![]);
        let mut scratch = CastScratch::new(&world);
        let (mut fence, mut building) = (0, 0);
        for key in 0..1000u64 {
            let h = world
                .cast(
                    [0.0, 0.0, 1.73],
                    [1.0, 0.0, 0.0],
                    100.0,
                    &[],
                    key,
                    &mut scratch,
                )
                .unwrap();
            match h.label {
                ids::FENCE => {
                    fence += 1;
                    assert!((h.t - 9.95).abs() < 1e-9);
                }
                ids::BUILDING => {
                    building += 1;
                    assert!((h.t - 19.5).abs() < 1e-9);
                }
                l => panic!("unexpected label {l}"),
            }
        }
        assert!(
            fence > 400 && building > 400,
            "{fence} fence / {building} building"
        );
    }
}
