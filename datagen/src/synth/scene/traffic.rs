//! Traffic: cars ahead in the ego lane (faster than the ego), oncoming vehicles, cyclists at the kerb
//! and pedestrians walking on the sidewalks, as movers along the road.

use super::super::random::{chance, uniform};
use super::super::world::ids;
use super::builder::Builder;
use super::street::Street;
use super::templates::Kind;
use rand::RngCore;

/// Adds the movers of a street `length` m long for an ego starting at `ego_s0` in lane offset `ego_d`
/// at `ego_speed` m/s.
pub(super) fn add(
    b: &mut Builder,
    street: &Street,
    length: f64,
    ego_s0: f64,
    ego_speed: f64,
    ego_d: f64,
) {
    let (road, road_half_width) = (&street.road, street.road_half_width);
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
}
