//! Object templates: every vehicle, person and rider as labelled primitives in its own frame (x
//! forward, ground at z = 0), with its size for spacing rows of them.

use super::super::geom::{Shape, V3};
use super::super::random::{chance, uniform};
use super::super::world::{ids, Material, Prim};
use rand_chacha::ChaCha8Rng;

pub(super) fn solid(shape: Shape, label: u16, reflectivity: f32) -> Prim {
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
pub(super) fn template(kind: Kind, rng: &mut ChaCha8Rng, moving: bool) -> Vec<Prim> {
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
pub(super) enum Kind {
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
    pub(super) fn half_length(self) -> f64 {
        match self {
            Kind::Car => 2.3,
            Kind::Truck => 5.0,
            Kind::OtherVehicle => 5.6,
            Kind::Motorcycle | Kind::Bicycle | Kind::Bicyclist | Kind::Motorcyclist => 1.0,
            Kind::Person => 0.3,
        }
    }
}
