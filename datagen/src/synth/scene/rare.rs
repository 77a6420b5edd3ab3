//! The rare classes (other-vehicle, truck, motorcycle(-ist), bicycle(-ist), person, sign, fence) on
//! a fixed rhythm along the street, ego side first, so every class shows up in short sequences and on
//! small grids; the slots they take are kept free of parked cars.

use super::super::world::{ids, Material};
use super::builder::Builder;
use super::street::{SectionSides, Street};
use super::templates::Kind;
use super::Layout;

/// A stretch of one side kept clear around a rare object: `(s0, s1, side sign)`.
pub(super) type Reserved = (f64, f64, f64);

/// Places the rare classes from just after the ego's start (`margin`) to near the street's end, and
/// returns the stretches the parking rows must leave free.
pub(super) fn place(
    b: &mut Builder,
    street: &Street,
    layout: Layout,
    margin: f64,
    length: f64,
) -> Vec<Reserved> {
    let rare_spacing = (60.0 * layout.lateral).max(4.0);
    // The first round is a showcase just ahead of the ego's start, so even short sequences see every class.
    let showcase_spacing = (5.0 * layout.lateral).max(4.0);
    let road = &street.road;
    let mut reserved: Vec<Reserved> = Vec::new();
    let mut cycle = 0usize;
    let mut attempts = 0;
    let mut s = margin + 3.0;
    while s < length - 20.0 {
        let k = street
            .sides
            .partition_point(|sec| sec.s1 <= s)
            .min(street.sides.len() - 1);
        let SectionSides { s0, s1, sides } = &street.sides[k];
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
            b.sign(road, s, sd.sign * (sd.parking + 0.35));
            reserved.push((s - 4.0, s + 4.0, sd.sign));
            true
        } else if slot == 6 {
            let sd = &sides[0];
            let fence = Material::Mesh { p_hit: 0.8 };
            b.run(
                road,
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
                    b.place(road, kind, c, sd.sign * 0.5 * (sd.road + sd.parking), false);
                    // A clear gap around it, so parked cars do not hide it.
                    reserved.push((s - 2.5, c + hl + 2.5, sd.sign));
                    true
                }
                None if hl <= 1.0 => {
                    let sd = &sides[0];
                    b.place(road, kind, c, sd.sign * (sd.sidewalk - 0.5), false);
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
    reserved
}
