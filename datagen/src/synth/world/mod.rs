//! The street world as analytic geometry: the road with its ground cross-sections ([`Road`]), plus
//! labelled primitives for everything standing on it, static ones in a uniform 2D grid and moving ones
//! re-posed per frame. Ray casting is exact and cheap: the ground is solved in closed form along the
//! cross-section, primitives are tested only in the grid cells the ray crosses.

mod grid2;
pub mod ids;
mod road;

pub use road::{Road, Section, Zone, GROUND_MAX_HEIGHT};

use super::geom::{dot, Shape, Span, V3};
use grid2::Grid2;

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
    use super::road::straight_road;
    use super::*;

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
