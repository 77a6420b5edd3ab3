//! The scene builder: places templates and static furniture (trees, bushes, runs of hedge or fence,
//! buildings, poles, signs) at road coordinates, numbering instances, and collects the movers.

use super::super::geom::Shape;
use super::super::random::uniform;
use super::super::world::{ids, Material, Mover, Prim, Road};
use super::templates::{solid, template, Kind};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// What a scene is being built into; every draw comes from the one stream `rng`.
pub(super) struct Builder<'a> {
    pub rng: &'a mut ChaCha8Rng,
    prims: Vec<Prim>,
    movers: Vec<Mover>,
    instance: u16,
}

impl<'a> Builder<'a> {
    pub(super) fn new(rng: &'a mut ChaCha8Rng) -> Self {
        Builder {
            rng,
            prims: Vec::new(),
            movers: Vec::new(),
            instance: 0,
        }
    }

    /// The static primitives and the movers placed so far.
    pub(super) fn finish(self) -> (Vec<Prim>, Vec<Mover>) {
        (self.prims, self.movers)
    }

    pub(super) fn next_instance(&mut self) -> u16 {
        self.instance = self.instance.wrapping_add(1).max(1);
        self.instance
    }

    /// Places a template at road coordinates `(s, d)` facing along the road (or against it).
    pub(super) fn place(&mut self, road: &Road, kind: Kind, s: f64, d: f64, reverse: bool) {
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

    pub(super) fn mover(&mut self, kind: Kind, s0: f64, d: f64, speed: f64) {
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

    pub(super) fn tree(&mut self, road: &Road, s: f64, d: f64) {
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

    pub(super) fn bush(&mut self, road: &Road, s: f64, d: f64) {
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
    pub(super) fn run(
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

    pub(super) fn building(
        &mut self,
        road: &Road,
        s: f64,
        len: f64,
        d_front: f64,
        depth: f64,
        sign: f64,
    ) {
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

    pub(super) fn pole(&mut self, road: &Road, s: f64, d: f64, sign: f64) {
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

    pub(super) fn sign(&mut self, road: &Road, s: f64, d: f64) {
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
