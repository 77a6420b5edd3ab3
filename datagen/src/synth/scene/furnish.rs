//! Furnishing each section side: parked vehicles (around the rare slots), lamp poles, signs and
//! people on the sidewalk, trees and bushes on the strip, a hedge or fence at its edge, buildings or
//! open land beyond, and a band of trees far out.

use super::super::random::{chance, uniform};
use super::super::world::{ids, Material};
use super::builder::Builder;
use super::rare::Reserved;
use super::street::{Street, Strip};
use super::templates::Kind;
use super::Layout;
use rand::RngCore;

/// Furnishes every section of `street`, leaving the `reserved` stretches free of parked vehicles.
pub(super) fn furnish(b: &mut Builder, street: &Street, layout: Layout, reserved: &[Reserved]) {
    let road = &street.road;
    for sec in &street.sides {
        let (s0, s1) = (sec.s0, sec.s1);
        for side in &sec.sides {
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
                        b.place(road, kind, s + hl, d, reverse);
                    }
                    s += 2.0 * hl + uniform(b.rng, 1.0, 8.0);
                }
            }
            // Sidewalk: lamp poles, signs near the kerb, standing people, parked bicycles.
            let walk_mid = 0.5 * (side.parking + side.sidewalk);
            let mut s = s0 + uniform(b.rng, 2.0, 20.0);
            while s < s1 {
                b.pole(road, s, sg * (side.sidewalk - 0.35), sg);
                s += uniform(b.rng, 22.0, 38.0);
            }
            let mut s = s0 + uniform(b.rng, 2.0, 30.0);
            while s < s1 {
                b.sign(road, s, sg * (side.parking + 0.35));
                s += uniform(b.rng, 25.0, 60.0);
            }
            let mut s = s0 + uniform(b.rng, 0.0, 10.0);
            while s < s1 {
                let reverse = chance(b.rng, 0.5);
                match b.rng.next_u32() % 30 {
                    0..=2 => b.place(road, Kind::Person, s, sg * walk_mid, reverse),
                    3 => b.place(road, Kind::Bicycle, s, sg * (side.sidewalk - 0.3), false),
                    4 => b.place(road, Kind::Bicyclist, s, sg * (side.sidewalk - 0.5), false),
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
                b.tree(road, s, sg * strip_mid);
                let offset = uniform(b.rng, 1.5, 3.5);
                if side.strip_kind != Strip::Paved && chance(b.rng, 0.85) {
                    b.bush(road, s + offset, sg * strip_mid);
                }
                s += uniform(b.rng, tree_gap.0, tree_gap.1);
            }
            let boundary = side.strip + layout.w(0.4, 0.2);
            let kind = b.rng.next_u32() % 10;
            let (cut0, cut1) = (uniform(b.rng, 0.0, 6.0), uniform(b.rng, 0.0, 5.0));
            let (width, height) = (uniform(b.rng, 0.8, 1.5), uniform(b.rng, 0.9, 2.2));
            match kind {
                0..=2 => b.run(
                    road,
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
                    road,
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
                        road,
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
                        b.building(road, s, len, front, depth, sg);
                        let back = uniform(b.rng, 0.0, 4.0);
                        if chance(b.rng, 0.5) {
                            b.tree(road, s + len + 2.0, sg * (front + back));
                        }
                    }
                    s += len + uniform(b.rng, 2.0, 9.0);
                }
            } else {
                let mut s = s0;
                while s < s1 {
                    let d = front + uniform(b.rng, 0.0, 20.0 * layout.lateral + 2.0);
                    if chance(b.rng, 0.6) {
                        b.tree(road, s, sg * d);
                    } else {
                        b.bush(road, s, sg * d);
                    }
                    s += uniform(b.rng, 2.0, 6.0);
                }
            }
            // A band of trees far out, as in suburban KITTI.
            let mut s = s0 + uniform(b.rng, 0.0, 6.0);
            while s < s1 {
                let d = front + layout.w(uniform(b.rng, 8.0, 22.0), 6.0);
                b.tree(road, s, sg * d);
                b.bush(road, s + 1.5, sg * (d - 2.0));
                s += uniform(b.rng, 2.5, 6.0);
            }
        }
    }
}
