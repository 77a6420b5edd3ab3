//! Procedural street scenes: a curving road with lanes, parking strips, kerbs and sidewalks, terrain and
//! paved strips, trees, hedges, fences, poles and signs, buildings set back with gaps, parked and moving
//! vehicles, pedestrians and cyclists, and the ego car's trajectory along its lane.
//!
//! Everything comes from one ChaCha stream per sequence, so a seed fixes the scene. Lateral distances
//! shrink with the grid (`Layout`), so small test grids still see every class; object sizes do not.

use super::geom::{Shape, V3};
use super::pose::{EgoPose, Tilt};
use super::random::{chance, uniform};
use super::world::{ids, Material, Mover, Prim, Road, Section, World, Zone};
use rand::RngCore;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Lateral scale of the street cross-section: 1 for the official 51.2 m wide grid, down to 0.25.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    pub lateral: f64,
}

impl Layout {
    pub fn for_grid_half_width(half_width_m: f64) -> Layout {
        Layout {
            lateral: (half_width_m / 25.6).clamp(0.25, 1.0),
        }
    }

    fn w(&self, metres: f64, min: f64) -> f64 {
        (metres * self.lateral).max(min)
    }
}

/// A generated sequence: the world and the ego LiDAR's track.
pub struct Scene {
    pub world: World,
    /// Arc length of the ego at time 0, its speed (m/s) and lane offset.
    pub ego_s0: f64,
    pub ego_speed: f64,
    pub ego_d: f64,
    pub road_half_width: f64,
    pub tilt: Tilt,
}

impl Scene {
    /// The ego's pose at time `t` (s) along its lane.
    pub fn ego_pose_at(&self, t: f64) -> EgoPose {
        let s = self.ego_s0 + self.ego_speed * t;
        // A gentle lane wobble, so poses are not perfectly aligned with the road.
        let wobble = 0.12 * (0.37 * t).sin();
        let d = self.ego_d + wobble;
        let p = self.world.road.point(s, d);
        let (_, h) = self.world.road.at(s);
        let yaw = h + (0.12 * 0.37 * (0.37 * t).cos() / self.ego_speed.max(0.1)).atan();
        let (slope_x, slope_y) = self.tilt.slopes_at(t);
        // With `rotation`'s convention the flat ground reads z = tan(pitch) x - tan(roll) y - h/cos
        // in the sensor frame.
        EgoPose {
            position: [p[0], p[1], self.tilt.height],
            yaw,
            pitch: slope_x,
            roll: -slope_y,
        }
    }
}

/// The centreline: alternating straights and arcs of bounded curvature, sampled every `Road::SPACING`.
fn centreline(rng: &mut ChaCha8Rng, length: f64) -> (Vec<[f64; 2]>, Vec<f64>) {
    let n = (length / Road::SPACING).ceil() as usize + 1;
    let mut pts = Vec::with_capacity(n);
    let mut hds = Vec::with_capacity(n);
    let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
    let mut curvature = 0.0;
    let mut left_in_piece = uniform(rng, 20.0, 80.0);
    let mut turn_sign = if chance(rng, 0.5) { 1.0 } else { -1.0 };
    for _ in 0..n {
        pts.push([x, y]);
        hds.push(h);
        left_in_piece -= Road::SPACING;
        if left_in_piece <= 0.0 {
            if curvature == 0.0 && chance(rng, 0.7) {
                let radius = uniform(rng, 70.0, 250.0);
                let angle = uniform(rng, 10.0, 45.0).to_radians();
                curvature = turn_sign / radius;
                turn_sign = -turn_sign;
                left_in_piece = radius * angle;
            } else {
                curvature = 0.0;
                left_in_piece = uniform(rng, 30.0, 120.0);
            }
        }
        x += Road::SPACING * h.cos();
        y += Road::SPACING * h.sin();
        h += Road::SPACING * curvature;
    }
    (pts, hds)
}

/// What lies beside the sidewalk on one side of a section.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Strip {
    Grass,
    Paved,
    Planted,
}

/// One side's cross-section edges (absolute lateral offsets) and contents.
#[derive(Clone, Copy, Debug)]
struct Side {
    sign: f64,
    road: f64,
    parking: f64,
    sidewalk: f64,
    strip: f64,
    strip_kind: Strip,
    has_parking: bool,
    /// Where the ego starts: always built up, like KITTI's residential streets.
    at_start: bool,
}

struct Builder<'a> {
    rng: &'a mut ChaCha8Rng,
    prims: Vec<Prim>,
    movers: Vec<Mover>,
    instance: u16,
}

fn solid(shape: Shape, label: u16, reflectivity: f32) -> Prim {
    Prim {
        shape,
        label,
        instance: 0,
        material: Material::Solid,
        reflectivity,
    }
}

fn bx(c: V3, h: V3) -> Shape {
    Shape::yawed_box(c, h, 0.0)
}

/// Object templates in their own frame (x forward, ground at z = 0).
fn template(kind: Kind, rng: &mut ChaCha8Rng, moving: bool) -> Vec<Prim> {
    let paint = uniform(rng, 0.1, 0.6) as f32;
    match kind {
        Kind::Car => {
            let l = uniform(rng, 1.9, 2.35);
            let w = uniform(rng, 0.85, 0.95);
            let label = if moving { ids::MOVING_CAR } else { ids::CAR };
            // Body from 0.25 m, cabin to ~1.5 m, and four wheels down to the road: real cars fill the
            // grid's ground layer too (SemanticKITTI's car voxels start in the road's layer).
            let mut parts = vec![
                solid(bx([0.0, 0.0, 0.65], [l, w, 0.4]), label, paint),
                solid(
                    bx([-0.25, 0.0, 1.27], [l * 0.55, w - 0.08, 0.24]),
                    label,
                    0.15,
                ),
            ];
            for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                let c = [sx * (l - 0.6), sy * (w - 0.1), 0.32];
                parts.push(solid(bx(c, [0.32, 0.1, 0.32]), label, 0.05));
            }
            parts
        }
        Kind::Truck => {
            let label = if moving {
                ids::MOVING_TRUCK
            } else {
                ids::TRUCK
            };
            let cargo = uniform(rng, 2.5, 4.0);
            vec![
                solid(bx([cargo + 0.9, 0.0, 1.45], [0.9, 1.2, 1.3]), label, paint),
                solid(bx([-0.4, 0.0, 1.9], [cargo, 1.25, 1.5]), label, 0.5),
            ]
        }
        Kind::OtherVehicle => {
            let label = if moving {
                ids::MOVING_BUS
            } else {
                ids::OTHER_VEHICLE
            };
            if chance(rng, 0.5) {
                vec![solid(bx([0.0, 0.0, 1.75], [5.5, 1.25, 1.45]), label, paint)]
            } else {
                // A caravan or trailer.
                vec![solid(bx([0.0, 0.0, 1.45], [2.4, 1.05, 1.1]), label, 0.6)]
            }
        }
        Kind::Motorcycle => vec![solid(
            bx([0.0, 0.0, 0.6], [1.0, 0.25, 0.35]),
            ids::MOTORCYCLE,
            paint,
        )],
        Kind::Bicycle => vec![Prim {
            material: Material::Mesh { p_hit: 0.6 },
            ..solid(bx([0.0, 0.0, 0.55], [0.85, 0.05, 0.4]), ids::BICYCLE, 0.4)
        }],
        Kind::Person => {
            let label = if moving {
                ids::MOVING_PERSON
            } else {
                ids::PERSON
            };
            let hgt = uniform(rng, 1.5, 1.85);
            vec![
                solid(
                    Shape::Cylinder {
                        c: [0.0, 0.0],
                        r: 0.2,
                        z0: 0.0,
                        z1: hgt - 0.25,
                    },
                    label,
                    paint,
                ),
                solid(
                    Shape::Ellipsoid {
                        c: [0.0, 0.0, hgt - 0.12],
                        r: [0.1, 0.1, 0.13],
                    },
                    label,
                    0.3,
                ),
            ]
        }
        Kind::Bicyclist => {
            let label = if moving {
                ids::MOVING_BICYCLIST
            } else {
                ids::BICYCLIST
            };
            vec![
                Prim {
                    material: Material::Mesh { p_hit: 0.7 },
                    ..solid(bx([0.0, 0.0, 0.55], [0.85, 0.06, 0.4]), label, 0.4)
                },
                solid(
                    Shape::Cylinder {
                        c: [-0.1, 0.0],
                        r: 0.2,
                        z0: 0.9,
                        z1: 1.6,
                    },
                    label,
                    paint,
                ),
                solid(
                    Shape::Ellipsoid {
                        c: [0.0, 0.0, 1.72],
                        r: [0.11, 0.11, 0.13],
                    },
                    label,
                    0.3,
                ),
            ]
        }
        Kind::Motorcyclist => {
            let rider = if moving {
                ids::MOVING_MOTORCYCLIST
            } else {
                ids::MOTORCYCLIST
            };
            vec![
                solid(
                    bx([0.0, 0.0, 0.6], [1.0, 0.25, 0.35]),
                    ids::MOTORCYCLE,
                    paint,
                ),
                solid(
                    Shape::Cylinder {
                        c: [-0.2, 0.0],
                        r: 0.22,
                        z0: 0.85,
                        z1: 1.55,
                    },
                    rider,
                    0.2,
                ),
                solid(
                    Shape::Ellipsoid {
                        c: [-0.1, 0.0, 1.68],
                        r: [0.14, 0.14, 0.15],
                    },
                    rider,
                    0.5,
                ),
            ]
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Car,
    Truck,
    OtherVehicle,
    Motorcycle,
    Bicycle,
    Person,
    Bicyclist,
    Motorcyclist,
}

impl Kind {
    /// Half length along x, for spacing objects in a row.
    fn half_length(self) -> f64 {
        match self {
            Kind::Car => 2.3,
            Kind::Truck => 5.0,
            Kind::OtherVehicle => 5.6,
            Kind::Motorcycle | Kind::Bicycle | Kind::Bicyclist | Kind::Motorcyclist => 1.0,
            Kind::Person => 0.3,
        }
    }
}

impl Builder<'_> {
    fn next_instance(&mut self) -> u16 {
        self.instance = self.instance.wrapping_add(1).max(1);
        self.instance
    }

    /// Places a template at road coordinates `(s, d)` facing along the road (or against it).
    fn place(&mut self, road: &Road, kind: Kind, s: f64, d: f64, reverse: bool) {
        let inst = self.next_instance();
        let p = road.point(s, d);
        let (_, h) = road.at(s);
        let yaw = if reverse { h + PI } else { h };
        for mut q in template(kind, self.rng, false) {
            q.shape = q.shape.placed(p[0], p[1], yaw);
            q.instance = inst;
            self.prims.push(q);
        }
    }

    fn mover(&mut self, kind: Kind, s0: f64, d: f64, speed: f64) {
        let inst = self.next_instance();
        let mut template = template(kind, self.rng, true);
        for q in &mut template {
            q.instance = inst;
        }
        self.movers.push(Mover {
            template,
            s0,
            d,
            speed,
            radius: kind.half_length() + 1.5,
        });
    }

    fn tree(&mut self, road: &Road, s: f64, d: f64) {
        let p = road.point(s, d);
        let trunk_h = uniform(self.rng, 1.2, 2.8);
        let r = uniform(self.rng, 0.1, 0.22);
        self.prims.push(solid(
            Shape::Cylinder {
                c: p,
                r,
                z0: 0.0,
                z1: trunk_h + 0.5,
            },
            ids::TRUNK,
            0.35,
        ));
        let rx = uniform(self.rng, 1.8, 4.0);
        let rz = uniform(self.rng, 1.8, 3.8);
        self.prims.push(Prim {
            material: Material::Porous {
                mean_free_path: 0.45,
            },
            ..solid(
                Shape::Ellipsoid {
                    c: [p[0], p[1], trunk_h + rz * 0.85],
                    r: [rx, rx, rz],
                },
                ids::VEGETATION,
                0.3,
            )
        });
    }

    fn bush(&mut self, road: &Road, s: f64, d: f64) {
        let p = road.point(s, d);
        let r = uniform(self.rng, 0.7, 1.8);
        let rz = uniform(self.rng, 0.6, 1.4);
        self.prims.push(Prim {
            material: Material::Porous {
                mean_free_path: 0.3,
            },
            ..solid(
                Shape::Ellipsoid {
                    c: [p[0], p[1], rz * 0.8],
                    r: [r, r, rz],
                },
                ids::VEGETATION,
                0.3,
            )
        });
    }

    /// A straight run (hedge, fence, building row) from `s0` to `s1` at offset `d`, approximated by
    /// boxes of at most `piece` metres so it follows the curve.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &mut self,
        road: &Road,
        s0: f64,
        s1: f64,
        d: f64,
        half_width: f64,
        z: (f64, f64),
        label: u16,
        material: Material,
        piece: f64,
    ) {
        let mut s = s0;
        while s < s1 - 0.1 {
            let e = (s + piece).min(s1);
            let mid = 0.5 * (s + e);
            let p = road.point(mid, d);
            let (_, h) = road.at(mid);
            let shape = Shape::yawed_box(
                [p[0], p[1], 0.5 * (z.0 + z.1)],
                [0.5 * (e - s) + 0.05, half_width, 0.5 * (z.1 - z.0)],
                h,
            );
            self.prims.push(Prim {
                material,
                ..solid(shape, label, 0.4)
            });
            s = e;
        }
    }

    fn building(&mut self, road: &Road, s: f64, len: f64, d_front: f64, depth: f64, sign: f64) {
        let height = uniform(self.rng, 5.0, 18.0);
        let mid = s + 0.5 * len;
        let d = sign * (d_front + 0.5 * depth);
        let p = road.point(mid, d);
        let (_, h) = road.at(mid);
        let refl = uniform(self.rng, 0.2, 0.6) as f32;
        self.prims.push(solid(
            Shape::yawed_box(
                [p[0], p[1], 0.5 * height - 0.1],
                [0.5 * len, 0.5 * depth, 0.5 * height],
                h,
            ),
            ids::BUILDING,
            refl,
        ));
    }

    fn pole(&mut self, road: &Road, s: f64, d: f64, sign: f64) {
        let p = road.point(s, d);
        let h = uniform(self.rng, 5.0, 8.0);
        self.prims.push(solid(
            Shape::Cylinder {
                c: p,
                r: uniform(self.rng, 0.08, 0.14),
                z0: 0.0,
                z1: h,
            },
            ids::POLE,
            0.45,
        ));
        // Lamp arm reaching over the road.
        let q = road.point(s, d - sign * 0.8);
        let (_, yaw) = road.at(s);
        self.prims.push(solid(
            Shape::yawed_box([q[0], q[1], h - 0.1], [0.1, 0.8, 0.06], yaw),
            ids::POLE,
            0.45,
        ));
    }

    fn sign(&mut self, road: &Road, s: f64, d: f64) {
        let p = road.point(s, d);
        let (_, yaw) = road.at(s);
        let top = uniform(self.rng, 2.2, 2.8);
        self.prims.push(solid(
            Shape::Cylinder {
                c: p,
                r: 0.04,
                z0: 0.0,
                z1: top,
            },
            ids::POLE,
            0.45,
        ));
        let half = uniform(self.rng, 0.3, 0.45);
        self.prims.push(solid(
            Shape::yawed_box([p[0], p[1], top + half - 0.1], [0.03, half, half], yaw),
            ids::TRAFFIC_SIGN,
            0.9,
        ));
    }
}

/// Generates a sequence's scene long enough for `duration` seconds of driving.
pub fn generate(rng: &mut ChaCha8Rng, layout: Layout, duration: f64) -> Scene {
    let ego_speed = uniform(rng, 5.5, 8.5);
    let margin = 130.0;
    let length = 2.0 * margin + ego_speed * duration;
    let (pts, hds) = centreline(rng, length);
    let road_half_width = if layout.lateral < 0.5 {
        3.25
    } else {
        *[4.0, 5.0, 6.0, 7.0]
            .get((rng.next_u32() % 4) as usize)
            .unwrap_or(&4.0)
    };
    let ego_d = -0.5 * road_half_width;

    // Sections and their cross-sections.
    let mut sections = Vec::new();
    let mut sides_per_section = Vec::new();
    let mut s = 0.0;
    while s < length {
        let mut s1 = (s + uniform(rng, 25.0, 60.0)).min(length + 1.0);
        let at_start = s < margin + 60.0 && s1 > margin - 10.0;
        if at_start {
            // One long section where the ego starts, with the rare-class showcase below.
            s1 = s1.max(margin + 70.0);
        }
        let median = road_half_width >= 4.5 && chance(rng, 0.3);
        let mut zones = Vec::new();
        let mut sides = Vec::new();
        for sign in [-1.0, 1.0] {
            // Alternate sections always give the right side parking, so parked vehicles appear often.
            // Alternate sections, and the ego's start, always give the right side parking, so parked
            // vehicles (and the rare classes placed there) appear early and often.
            let has_parking = (sign < 0.0 && at_start) || chance(rng, 0.35);
            let parking = road_half_width + if has_parking { layout.w(2.3, 2.0) } else { 0.0 };
            let sidewalk = parking + layout.w(uniform(rng, 1.8, 3.2), 1.0);
            let strip_kind = match rng.next_u32() % 10 {
                // Paved ground where the ego starts: on its side on small grids, across the road otherwise.
                _ if at_start && (sign < 0.0) == (layout.lateral < 0.5) => Strip::Paved,
                0..=3 => Strip::Grass,
                4 => Strip::Paved,
                _ => Strip::Planted,
            };
            let strip_w = uniform(rng, 1.5, 5.0);
            // The start's paved strip stays narrow: other-ground is a small class.
            let strip_w = if strip_kind == Strip::Paved && at_start {
                strip_w.min(1.5)
            } else {
                strip_w
            };
            let strip = sidewalk + layout.w(strip_w, 0.5);
            sides.push(Side {
                sign,
                road: road_half_width,
                parking,
                sidewalk,
                strip,
                strip_kind,
                has_parking,
                at_start,
            });
        }
        // Build the zones from -inf to +inf.
        let strip_zone = |side: &Side| match side.strip_kind {
            Strip::Paved => (ids::OTHER_GROUND, 0.1),
            _ => (ids::TERRAIN, 0.06),
        };
        let r = &sides[0];
        let l = &sides[1];
        let (rl, rh) = strip_zone(r);
        zones.push(Zone {
            d0: -1e9,
            d1: -r.strip,
            label: ids::TERRAIN,
            height: 0.03,
        });
        zones.push(Zone {
            d0: -r.strip,
            d1: -r.sidewalk,
            label: rl,
            height: rh,
        });
        zones.push(Zone {
            d0: -r.sidewalk,
            d1: -r.parking,
            label: ids::SIDEWALK,
            height: 0.14,
        });
        if r.has_parking {
            zones.push(Zone {
                d0: -r.parking,
                d1: -r.road,
                label: ids::PARKING,
                height: 0.0,
            });
        }
        if median {
            zones.push(Zone {
                d0: -r.road,
                d1: -0.8,
                label: ids::ROAD,
                height: 0.0,
            });
            zones.push(Zone {
                d0: -0.8,
                d1: 0.8,
                label: ids::OTHER_GROUND,
                height: 0.13,
            });
            zones.push(Zone {
                d0: 0.8,
                d1: l.road,
                label: ids::ROAD,
                height: 0.0,
            });
        } else {
            zones.push(Zone {
                d0: -r.road,
                d1: l.road,
                label: ids::ROAD,
                height: 0.0,
            });
        }
        if l.has_parking {
            zones.push(Zone {
                d0: l.road,
                d1: l.parking,
                label: ids::PARKING,
                height: 0.0,
            });
        }
        let (ll, lh) = strip_zone(l);
        zones.push(Zone {
            d0: l.parking,
            d1: l.sidewalk,
            label: ids::SIDEWALK,
            height: 0.14,
        });
        zones.push(Zone {
            d0: l.sidewalk,
            d1: l.strip,
            label: ll,
            height: lh,
        });
        zones.push(Zone {
            d0: l.strip,
            d1: 1e9,
            label: ids::TERRAIN,
            height: 0.03,
        });
        sections.push(Section {
            s0: s,
            s1,
            zones,
            road_half_width,
            centre_line: !median,
        });
        sides_per_section.push((s, s1, sides));
        s = s1;
    }
    let road = Road::new(pts, hds, sections);

    let mut b = Builder {
        rng,
        prims: Vec::new(),
        movers: Vec::new(),
        instance: 0,
    };
    // Rare classes on a fixed rhythm, ego side first, so every class shows up in short sequences and on
    // small grids; the parking rows below leave their slots free.
    let rare_spacing = (60.0 * layout.lateral).max(4.0);
    // The first round is a showcase just ahead of the ego's start, so even short sequences see every class.
    let showcase_spacing = (5.0 * layout.lateral).max(4.0);
    let mut reserved: Vec<(f64, f64, f64)> = Vec::new();
    let mut cycle = 0usize;
    let mut attempts = 0;
    let mut s = margin + 3.0;
    while s < length - 20.0 {
        let k = sides_per_section
            .partition_point(|sec| sec.1 <= s)
            .min(sides_per_section.len() - 1);
        let (s0, s1, sides) = &sides_per_section[k];
        // Small things first: they are the easiest to lose behind parked cars or beyond 50 m.
        // Small grids see a shorter stretch and plenty of fences and people anyway.
        let order: [usize; 9] = if layout.lateral < 0.5 {
            [2, 3, 4, 7, 8, 5, 1, 0, 6]
        } else {
            [2, 3, 6, 4, 7, 8, 5, 1, 0]
        };
        let slot = order[cycle % 9];
        let placed = if slot == 5 {
            let sd = &sides[0];
            b.sign(&road, s, sd.sign * (sd.parking + 0.35));
            reserved.push((s - 4.0, s + 4.0, sd.sign));
            true
        } else if slot == 6 {
            let sd = &sides[0];
            let fence = Material::Mesh { p_hit: 0.8 };
            b.run(
                &road,
                s,
                s + 10.0,
                sd.sign * (sd.strip + 0.4),
                0.04,
                (0.0, 1.8),
                ids::FENCE,
                fence,
                2.0,
            );
            true
        } else {
            let kind = match slot {
                0 => Kind::OtherVehicle,
                1 => Kind::Truck,
                2 => Kind::Motorcyclist,
                3 => Kind::Motorcycle,
                4 => Kind::Bicycle,
                7 => Kind::Person,
                _ => Kind::Bicyclist,
            };
            let hl = kind.half_length();
            // The object covers [s, s + 2 hl]; the next one starts after it.
            let c = s + hl;
            let spot = sides
                .iter()
                .find(|sd| sd.has_parking && s > *s0 && c + hl < *s1);
            let placed = match spot {
                Some(sd) => {
                    b.place(
                        &road,
                        kind,
                        c,
                        sd.sign * 0.5 * (sd.road + sd.parking),
                        false,
                    );
                    // A clear gap around it, so parked cars do not hide it.
                    reserved.push((s - 2.5, c + hl + 2.5, sd.sign));
                    true
                }
                None if hl <= 1.0 => {
                    let sd = &sides[0];
                    b.place(&road, kind, c, sd.sign * (sd.sidewalk - 0.5), false);
                    true
                }
                None => false,
            };
            if placed {
                s += 2.0 * hl;
            }
            placed
        };
        // A kind that does not fit (no parking strip here) is tried a little further on, then waits for
        // the next round.
        if placed || attempts >= 4 {
            cycle += 1;
            attempts = 0;
            let spacing = if cycle <= 9 {
                showcase_spacing
            } else {
                rare_spacing
            };
            s += if placed { spacing } else { 0.0 };
        } else {
            attempts += 1;
            s += 3.0;
        }
    }
    for (s0, s1, sides) in &sides_per_section {
        let (s0, s1) = (*s0, *s1);
        for side in sides {
            let sg = side.sign;
            // Parking strip: rows of parked vehicles around the reserved rare slots.
            if side.has_parking {
                let d = sg * 0.5 * (side.road + side.parking);
                let mut s = s0 + uniform(b.rng, 0.5, 4.0);
                while s < s1 - 2.5 {
                    let kind = match b.rng.next_u32() % 100 {
                        0..=84 => Kind::Car,
                        // Trucks were 4.8x too common against the real scans' labels (5% of slots).
                        85..=86 => Kind::Truck,
                        87..=93 => Kind::OtherVehicle,
                        94..=96 => Kind::Motorcycle,
                        _ => Kind::Bicycle,
                    };
                    let hl = kind.half_length();
                    if s + 2.0 * hl > s1 {
                        break;
                    }
                    if let Some(r) = reserved
                        .iter()
                        .find(|r| r.2 == sg && r.0 < s + 2.0 * hl && r.1 > s)
                    {
                        s = r.1 + 0.3;
                        continue;
                    }
                    let reverse = chance(b.rng, 0.3);
                    if chance(b.rng, 0.45) || kind != Kind::Car {
                        b.place(&road, kind, s + hl, d, reverse);
                    }
                    s += 2.0 * hl + uniform(b.rng, 1.0, 8.0);
                }
            }
            // Sidewalk: lamp poles, signs near the kerb, standing people, parked bicycles.
            let walk_mid = 0.5 * (side.parking + side.sidewalk);
            let mut s = s0 + uniform(b.rng, 2.0, 20.0);
            while s < s1 {
                b.pole(&road, s, sg * (side.sidewalk - 0.35), sg);
                s += uniform(b.rng, 22.0, 38.0);
            }
            let mut s = s0 + uniform(b.rng, 2.0, 30.0);
            while s < s1 {
                b.sign(&road, s, sg * (side.parking + 0.35));
                s += uniform(b.rng, 25.0, 60.0);
            }
            let mut s = s0 + uniform(b.rng, 0.0, 10.0);
            while s < s1 {
                let reverse = chance(b.rng, 0.5);
                match b.rng.next_u32() % 30 {
                    0..=2 => b.place(&road, Kind::Person, s, sg * walk_mid, reverse),
                    3 => b.place(&road, Kind::Bicycle, s, sg * (side.sidewalk - 0.3), false),
                    4 => b.place(&road, Kind::Bicyclist, s, sg * (side.sidewalk - 0.5), false),
                    _ => {}
                }
                s += uniform(b.rng, 8.0, 20.0);
            }
            // Strip beside the sidewalk: trees and bushes, hedges on its outer edge.
            let strip_mid = 0.5 * (side.sidewalk + side.strip);
            let tree_gap = match side.strip_kind {
                Strip::Planted => (5.0, 9.0),
                Strip::Grass => (8.0, 16.0),
                Strip::Paved => (12.0, 30.0),
            };
            let mut s = s0 + uniform(b.rng, 0.0, tree_gap.0);
            while s < s1 {
                b.tree(&road, s, sg * strip_mid);
                let offset = uniform(b.rng, 1.5, 3.5);
                if side.strip_kind != Strip::Paved && chance(b.rng, 0.85) {
                    b.bush(&road, s + offset, sg * strip_mid);
                }
                s += uniform(b.rng, tree_gap.0, tree_gap.1);
            }
            let boundary = side.strip + layout.w(0.4, 0.2);
            let kind = b.rng.next_u32() % 10;
            let (cut0, cut1) = (uniform(b.rng, 0.0, 6.0), uniform(b.rng, 0.0, 5.0));
            let (width, height) = (uniform(b.rng, 0.8, 1.5), uniform(b.rng, 0.9, 2.2));
            match kind {
                0..=2 => b.run(
                    &road,
                    s0,
                    s1 - cut0,
                    sg * boundary,
                    0.5 * width,
                    (0.0, height),
                    ids::VEGETATION,
                    Material::Porous {
                        mean_free_path: 0.25,
                    },
                    2.0,
                ),
                3..=7 => b.run(
                    &road,
                    s0 + cut1,
                    s1,
                    sg * boundary,
                    0.04,
                    (0.0, height.max(1.2)),
                    ids::FENCE,
                    Material::Mesh { p_hit: 0.8 },
                    2.0,
                ),
                _ => {}
            }
            // Beyond: buildings with gaps, or open land with trees; vegetation behind.
            let front = boundary + layout.w(uniform(b.rng, 0.5, 4.0), 0.3);
            if side.at_start || chance(b.rng, 0.8) {
                // Front yards fenced off in half the streets.
                if chance(b.rng, 0.5) {
                    let h = uniform(b.rng, 1.0, 2.0);
                    let fence = Material::Mesh { p_hit: 0.8 };
                    b.run(
                        &road,
                        s0,
                        s1,
                        sg * (front - 0.25),
                        0.04,
                        (0.0, h),
                        ids::FENCE,
                        fence,
                        2.0,
                    );
                }
                let mut s = s0 + uniform(b.rng, 0.0, 5.0);
                while s < s1 {
                    let len = uniform(b.rng, 10.0, 32.0).min(s1 - s + 4.0);
                    if len > 4.0 {
                        let depth = uniform(b.rng, 8.0, 18.0);
                        b.building(&road, s, len, front, depth, sg);
                        let back = uniform(b.rng, 0.0, 4.0);
                        if chance(b.rng, 0.5) {
                            b.tree(&road, s + len + 2.0, sg * (front + back));
                        }
                    }
                    s += len + uniform(b.rng, 2.0, 9.0);
                }
            } else {
                let mut s = s0;
                while s < s1 {
                    let d = front + uniform(b.rng, 0.0, 20.0 * layout.lateral + 2.0);
                    if chance(b.rng, 0.6) {
                        b.tree(&road, s, sg * d);
                    } else {
                        b.bush(&road, s, sg * d);
                    }
                    s += uniform(b.rng, 2.0, 6.0);
                }
            }
            // A band of trees far out, as in suburban KITTI.
            let mut s = s0 + uniform(b.rng, 0.0, 6.0);
            while s < s1 {
                let d = front + layout.w(uniform(b.rng, 8.0, 22.0), 6.0);
                b.tree(&road, s, sg * d);
                b.bush(&road, s + 1.5, sg * (d - 2.0));
                s += uniform(b.rng, 2.5, 6.0);
            }
        }
    }

    // Traffic: cars ahead in the ego lane (faster than the ego), oncoming vehicles, cyclists at the kerb,
    // pedestrians walking on the sidewalks.
    let ego_s0 = margin;
    let mut s = ego_s0 + uniform(b.rng, 15.0, 40.0);
    while s < length {
        let v = ego_speed * uniform(b.rng, 1.05, 1.4);
        b.mover(Kind::Car, s, ego_d, v);
        s += uniform(b.rng, 40.0, 120.0);
    }
    let mut s = uniform(b.rng, 0.0, 30.0);
    while s < length + 200.0 {
        let kind = match b.rng.next_u32() % 20 {
            0 | 1 => Kind::Truck,
            2 => Kind::OtherVehicle,
            3 => Kind::Motorcyclist,
            _ => Kind::Car,
        };
        let v = -uniform(b.rng, 7.0, 13.0);
        b.mover(kind, s, -ego_d, v);
        s += uniform(b.rng, 25.0, 70.0);
    }
    let mut s = ego_s0 + uniform(b.rng, 60.0, 300.0);
    while s < length {
        let v = uniform(b.rng, 3.0, 5.5);
        b.mover(Kind::Bicyclist, s, -(road_half_width - 0.35), v);
        s += uniform(b.rng, 200.0, 500.0);
    }
    let mut s = uniform(b.rng, 0.0, 20.0);
    while s < length {
        let sec = road.section(s);
        let side_d = sec
            .zones
            .iter()
            .find(|z| z.label == ids::SIDEWALK && z.d0 > 0.0)
            .map(|z| 0.5 * (z.d0 + z.d1))
            .unwrap_or(road_half_width + 1.5);
        let d = if chance(b.rng, 0.5) { side_d } else { -side_d };
        let v = uniform(b.rng, 0.9, 1.6) * if chance(b.rng, 0.5) { 1.0 } else { -1.0 };
        b.mover(Kind::Person, s, d, v);
        s += uniform(b.rng, 60.0, 150.0);
    }
    let Builder { prims, movers, .. } = b;
    // Drawn last, so the layout of a seed's world is what it was before tilts existed.
    let tilt = Tilt::draw(rng);
    Scene {
        world: World::new(road, prims, movers),
        ego_s0,
        ego_speed,
        ego_d,
        road_half_width,
        tilt,
    }
}
