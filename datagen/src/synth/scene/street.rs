//! The street: the centreline (straights and arcs) and the sections along it, each with its
//! cross-section of zones (road, parking, sidewalk, strip, terrain) and the sides the furnishing reads.

use super::super::random::{chance, uniform};
use super::super::world::{ids, Road, Section, Zone};
use super::Layout;
use rand::RngCore;
use rand_chacha::ChaCha8Rng;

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
pub(super) enum Strip {
    Grass,
    Paved,
    Planted,
}

/// One side's cross-section edges (absolute lateral offsets) and contents.
#[derive(Clone, Copy, Debug)]
pub(super) struct Side {
    pub sign: f64,
    pub road: f64,
    pub parking: f64,
    pub sidewalk: f64,
    pub strip: f64,
    pub strip_kind: Strip,
    pub has_parking: bool,
    /// Where the ego starts: always built up, like KITTI's residential streets.
    pub at_start: bool,
}

/// The street a scene is built along: the road (centreline and sections) and each section's sides.
pub(super) struct Street {
    pub road: Road,
    pub road_half_width: f64,
    /// One per section of `road`, in order.
    pub sides: Vec<SectionSides>,
}

/// A section's extent along the road and its two sides (right, then left).
pub(super) struct SectionSides {
    pub s0: f64,
    pub s1: f64,
    pub sides: Vec<Side>,
}

/// Lays out a street `length` m long whose ego starts at arc length `margin`: the centreline, the road
/// width, then section by section the cross-sections (the one where the ego starts is long and built
/// up, with parking on the ego's side for the rare-class showcase).
pub(super) fn lay_out(rng: &mut ChaCha8Rng, layout: Layout, length: f64, margin: f64) -> Street {
    let (pts, hds) = centreline(rng, length);
    let road_half_width = if layout.lateral < 0.5 {
        3.25
    } else {
        *[4.0, 5.0, 6.0, 7.0]
            .get((rng.next_u32() % 4) as usize)
            .unwrap_or(&4.0)
    };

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
        sides_per_section.push(SectionSides { s0: s, s1, sides });
        s = s1;
    }
    Street {
        road: Road::new(pts, hds, sections),
        road_half_width,
        sides: sides_per_section,
    }
}
