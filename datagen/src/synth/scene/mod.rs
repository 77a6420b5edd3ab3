//! Procedural street scenes: a curving road with lanes, parking strips, kerbs and sidewalks, terrain and
//! paved strips, trees, hedges, fences, poles and signs, buildings set back with gaps, parked and moving
//! vehicles, pedestrians and cyclists, and the ego car's trajectory along its lane.
//!
//! Everything comes from one ChaCha stream per sequence, so a seed fixes the scene. Lateral distances
//! shrink with the grid (`Layout`), so small test grids still see every class; object sizes do not.
//!
//! [`generate`] tells the story in draw order; the rooms: `street` (centreline and cross-sections),
//! `templates` (objects in their own frame), `builder` (placing things at road coordinates), `rare`
//! (the rare classes' rhythm), `furnish` (each section side's contents) and `traffic` (the movers).

mod builder;
mod furnish;
mod rare;
mod street;
mod templates;
mod traffic;

use super::pose::{EgoPose, Tilt};
use super::random::uniform;
use super::world::World;
use builder::Builder;
use rand_chacha::ChaCha8Rng;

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

/// Generates a sequence's scene long enough for `duration` seconds of driving. The draws come in a
/// fixed order (ego speed, street, rare classes, furnishing, traffic, tilt): a seed's scene depends on
/// it, byte for byte.
pub fn generate(rng: &mut ChaCha8Rng, layout: Layout, duration: f64) -> Scene {
    let ego_speed = uniform(rng, 5.5, 8.5);
    let margin = 130.0;
    let length = 2.0 * margin + ego_speed * duration;
    let street = street::lay_out(rng, layout, length, margin);
    let road_half_width = street.road_half_width;
    let ego_d = -0.5 * road_half_width;
    let ego_s0 = margin;
    let mut b = Builder::new(rng);
    let reserved = rare::place(&mut b, &street, layout, margin, length);
    furnish::furnish(&mut b, &street, layout, &reserved);
    traffic::add(&mut b, &street, length, ego_s0, ego_speed, ego_d);
    let (prims, movers) = b.finish();
    // Drawn last, so the layout of a seed's world is what it was before tilts existed.
    let tilt = Tilt::draw(rng);
    Scene {
        world: World::new(street.road, prims, movers),
        ego_s0,
        ego_speed,
        ego_d,
        road_half_width,
        tilt,
    }
}
