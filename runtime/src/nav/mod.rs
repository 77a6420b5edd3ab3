//! Navigation-ready outputs of a completion: a 2D occupancy grid (what `nav_msgs/OccupancyGrid` and
//! map_server's PGM + YAML maps carry, [`map_server`]) and an OctoMap `.bt` tree of the occupied voxels
//! ([`octomap`]). A planner wants "can I drive here", not 20 classes per voxel; this is the one rule that
//! turns one into the other, so the CLI, the C API and the ROS node publish the same cells.
//!
//! # The projection
//!
//! The 2D grid covers the completion's x/y extent at its resolution: cell (i, j) is the column of voxels
//! (x = i, y = j), its centre at `origin + (i + 0.5, j + 0.5) * resolution` in the grid frame (REP-103:
//! x forward, y left, z up). `data` is row-major with row 0 the lowest y, as `nav_msgs/OccupancyGrid`
//! stores it; values are map_server's: [`FREE`] 0, [`OCCUPIED`] 100, [`UNKNOWN`] -1. Per column:
//!
//! 1. **Ground level**: the top face of the column's lowest voxel of a ground class (road, parking,
//!    sidewalk, other-ground, terrain by default). A column without one takes
//!    [`OccupancyOptions::nominal_ground_z`], the grid-frame height of the road under the sensor
//!    ([`KITTI_GROUND_Z`]: KITTI's HDL-64E sits 1.73 m above it).
//! 2. **Band**: a voxel is in the band when its vertical extent, measured from the ground level,
//!    overlaps `(band_min, band_max)`. Overlap, not the centre, so a coarse voxel (1.6 m at 1:8) that
//!    reaches into the band counts.
//! 3. **Occupied** (100): a voxel of an obstacle class (vehicles, person, riders, building, fence,
//!    vegetation, trunk, pole, traffic-sign by default) is in the band.
//! 4. **Free** (0): no obstacle in the band, the column has a ground voxel, and no voxel of a class that
//!    is in neither list is in the band. Obstacles outside the band (a canopy above it) do not block.
//! 5. **Unknown** (-1): everything else. A column with no ground voxel and no obstacle in the band has
//!    no surface the completion vouches for (an empty column, or only a canopy); a class in neither list
//!    inside the band is one the caller has not said blocks or not. With the default lists every one of
//!    the 19 SemanticKITTI classes is in one of them, so only the first case occurs.
//!
//! Class ids are the training ids ([`crate::labels::CLASS_NAMES`]; 0 = empty is in no list).

pub mod map_server;
pub mod octomap;
mod octree;

use crate::embed::SceneCompletion;
use crate::error::{ensure, invalid};
use crate::grid::GridDims;
use crate::Result;

/// A cell nothing blocks (map_server's and `nav_msgs/OccupancyGrid`'s value).
pub const FREE: i8 = 0;
/// A cell an obstacle blocks.
pub const OCCUPIED: i8 = 100;
/// A cell the completion says nothing about.
pub const UNKNOWN: i8 = -1;

/// Classes that block by default: car, bicycle, motorcycle, truck, other-vehicle, person, bicyclist,
/// motorcyclist, building, fence, vegetation, trunk, pole, traffic-sign.
pub const DEFAULT_OBSTACLE_CLASSES: [u8; 14] = [1, 2, 3, 4, 5, 6, 7, 8, 13, 14, 15, 16, 18, 19];
/// Classes a vehicle drives on by default: road, parking, sidewalk, other-ground, terrain.
pub const DEFAULT_GROUND_CLASSES: [u8; 5] = [9, 10, 11, 12, 17];
/// Grid-frame z of the road under KITTI's HDL-64E (mounted 1.73 m above it; with the default mount the
/// grid frame is the sensor frame).
pub const KITTI_GROUND_Z: f32 = -1.73;

/// What blocks, what carries, and which heights matter. [`Default`] suits a car on SemanticKITTI.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyOptions {
    /// Classes whose voxels in the band make a cell occupied.
    pub obstacle_classes: Vec<u8>,
    /// Classes that are ground: they set a column's ground level and never block.
    pub ground_classes: Vec<u8>,
    /// Lower edge of the band, metres above the ground level (negative reaches below it).
    pub band_min: f32,
    /// Upper edge of the band, metres above the ground level: what the robot's height clears.
    pub band_max: f32,
    /// Grid-frame z of the ground where a column has no ground voxel; also the grid's plane
    /// ([`OccupancyGrid::origin`] z).
    pub nominal_ground_z: f32,
}

impl Default for OccupancyOptions {
    /// The default lists, a band from the ground to 2 m (a car's height with a margin), the KITTI mount.
    fn default() -> Self {
        OccupancyOptions {
            obstacle_classes: DEFAULT_OBSTACLE_CLASSES.to_vec(),
            ground_classes: DEFAULT_GROUND_CLASSES.to_vec(),
            band_min: 0.0,
            band_max: 2.0,
            nominal_ground_z: KITTI_GROUND_Z,
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Other,
    Ground,
    Obstacle,
}

impl OccupancyOptions {
    /// Checks the options as [`occupancy_grid`] would, so a command line or a node's parameters can be
    /// refused at start rather than at the first scan.
    pub fn check(&self) -> Result<()> {
        self.kinds().map(|_| ())
    }

    /// The class table, after checking the options a caller (or a C or ROS parameter) filled in.
    fn kinds(&self) -> Result<[Kind; 256]> {
        ensure!(
            self.band_min.is_finite() && self.band_max.is_finite() && self.band_min < self.band_max,
            invalid!(
                "occupancy band ({}, {}) m: both edges must be finite and band_min below band_max",
                self.band_min,
                self.band_max
            )
        );
        ensure!(
            self.nominal_ground_z.is_finite(),
            invalid!(
                "nominal ground z {} is not a finite height",
                self.nominal_ground_z
            )
        );
        let mut kinds = [Kind::Other; 256];
        for (list, kind, name) in [
            (&self.ground_classes, Kind::Ground, "ground"),
            (&self.obstacle_classes, Kind::Obstacle, "obstacle"),
        ] {
            for &c in list {
                ensure!(
                    c != 0,
                    invalid!("class 0 in the {name} classes: 0 is empty space, list classes 1..")
                );
                ensure!(
                    kinds[c as usize] == Kind::Other || kinds[c as usize] == kind,
                    invalid!("class {c} is in both the ground and the obstacle classes: pick one")
                );
                kinds[c as usize] = kind;
            }
        }
        Ok(kinds)
    }
}

/// A completion's labels and geometry, borrowed: what the projections read (a [`SceneCompletion`], or
/// the fields of a C `LmscCompletion`).
#[derive(Clone, Copy, Debug)]
pub struct LabelView<'a> {
    pub dims: GridDims,
    /// Edge of one voxel, metres.
    pub voxel_size: f32,
    /// Grid-frame position of the grid's minimum corner.
    pub origin: [f32; 3],
    /// Class per voxel, file layout (x, y, z), C order.
    pub labels: &'a [u8],
}

impl<'a> From<&'a SceneCompletion> for LabelView<'a> {
    fn from(c: &'a SceneCompletion) -> Self {
        LabelView {
            dims: c.dims,
            voxel_size: c.voxel_size,
            origin: c.origin,
            labels: &c.labels,
        }
    }
}

impl LabelView<'_> {
    /// Checks that the geometry is usable and the labels fill it.
    pub fn check(&self) -> Result<()> {
        let d = self.dims;
        // Not `d.is_empty()`: its product may overflow on dims from outside.
        ensure!(
            d.x > 0 && d.y > 0 && d.z > 0,
            invalid!("the completion's grid {d} has no voxels")
        );
        let n = d.x.checked_mul(d.y).and_then(|n| n.checked_mul(d.z));
        ensure!(
            n == Some(self.labels.len()),
            invalid!(
                "the completion holds {} labels but its grid {d} has {}",
                self.labels.len(),
                n.map_or("more than can be addressed".into(), |n| n.to_string())
            )
        );
        ensure!(
            self.voxel_size.is_finite() && self.voxel_size > 0.0,
            invalid!(
                "voxel size {} m: must be a positive length",
                self.voxel_size
            )
        );
        ensure!(
            self.origin.iter().all(|v| v.is_finite()),
            invalid!("grid origin {:?} is not finite", self.origin)
        );
        Ok(())
    }
}

/// A 2D grid in `nav_msgs/OccupancyGrid`'s layout (see the module docs for the rule and the frame).
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyGrid {
    /// Cells along x (the completion's x dimension).
    pub width: usize,
    /// Cells along y.
    pub height: usize,
    /// Edge of one cell, metres (the completion's voxel size).
    pub resolution: f32,
    /// Grid-frame position of cell (0, 0)'s minimum corner; z is the plane the map lies in, the nominal
    /// ground height. The axes are the grid frame's (no rotation).
    pub origin: [f32; 3],
    /// `width * height` values: [`FREE`], [`OCCUPIED`] or [`UNKNOWN`], cell (i, j) at `j * width + i`.
    pub data: Vec<i8>,
}

impl OccupancyGrid {
    /// The value of cell (i, j) (i along x, j along y), `None` outside the grid.
    pub fn get(&self, i: usize, j: usize) -> Option<i8> {
        (i < self.width && j < self.height).then(|| self.data[j * self.width + i])
    }

    /// Grid-frame x, y of cell (i, j)'s centre.
    pub fn centre(&self, i: usize, j: usize) -> [f64; 2] {
        let r = self.resolution as f64;
        [
            self.origin[0] as f64 + (i as f64 + 0.5) * r,
            self.origin[1] as f64 + (j as f64 + 0.5) * r,
        ]
    }

    /// Numbers of free, occupied and unknown cells.
    pub fn counts(&self) -> [usize; 3] {
        let mut n = [0; 3];
        for &v in &self.data {
            n[match v {
                FREE => 0,
                OCCUPIED => 1,
                _ => 2,
            }] += 1;
        }
        n
    }
}

/// The occupancy grid of a completion (the rule in the module docs).
pub fn occupancy_grid(c: &SceneCompletion, options: &OccupancyOptions) -> Result<OccupancyGrid> {
    project(LabelView::from(c), options)
}

/// [`occupancy_grid`] over borrowed labels.
pub fn project(v: LabelView<'_>, options: &OccupancyOptions) -> Result<OccupancyGrid> {
    v.check()?;
    let kinds = options.kinds()?;
    let d = v.dims;
    let band = Band {
        min: options.band_min as f64,
        max: options.band_max as f64,
        res: v.voxel_size as f64,
        // Height of layer 0's bottom face above the nominal ground.
        nominal_base: v.origin[2] as f64 - options.nominal_ground_z as f64,
    };
    let mut data = vec![UNKNOWN; d.x * d.y];
    for (n, column) in v.labels.chunks_exact(d.z).enumerate() {
        let (i, j) = (n / d.y, n % d.y);
        data[j * d.x + i] = band.classify(column, &kinds);
    }
    Ok(OccupancyGrid {
        width: d.x,
        height: d.y,
        resolution: v.voxel_size,
        origin: [v.origin[0], v.origin[1], options.nominal_ground_z],
        data,
    })
}

struct Band {
    min: f64,
    max: f64,
    res: f64,
    nominal_base: f64,
}

impl Band {
    fn classify(&self, column: &[u8], kinds: &[Kind; 256]) -> i8 {
        let ground = column
            .iter()
            .position(|&c| kinds[c as usize] == Kind::Ground);
        // Height of voxel k's bottom face above the ground level.
        let bottom = |k: usize| match ground {
            Some(g) => (k as f64 - (g + 1) as f64) * self.res,
            None => self.nominal_base + k as f64 * self.res,
        };
        let mut other = false;
        for (k, &c) in column.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let b = bottom(k);
            if b + self.res <= self.min || b >= self.max {
                continue;
            }
            match kinds[c as usize] {
                Kind::Obstacle => return OCCUPIED,
                Kind::Other => other = true,
                Kind::Ground => {}
            }
        }
        if ground.is_some() && !other {
            FREE
        } else {
            UNKNOWN
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Scale;

    const ROAD: u8 = 9;
    const TERRAIN: u8 = 17;
    const CAR: u8 = 1;
    const VEGETATION: u8 = 15;
    const POLE: u8 = 18;

    /// A 4 x 3 x 16 completion of 0.2 m voxels, origin like KITTI's (layer 0 from -2.0 m), all empty.
    fn scene() -> SceneCompletion {
        let dims = GridDims::new(4, 3, 16);
        SceneCompletion {
            scale: Scale::S1_1,
            dims,
            voxel_size: 0.2,
            origin: [0.0, -0.6, -2.0],
            labels: vec![0; dims.len()],
            input: None,
        }
    }

    fn set(s: &mut SceneCompletion, x: usize, y: usize, z: usize, class: u8) {
        let i = s.dims.index(x, y, z);
        s.labels[i] = class;
    }

    fn grid(s: &SceneCompletion, o: &OccupancyOptions) -> OccupancyGrid {
        occupancy_grid(s, o).unwrap()
    }

    #[test]
    fn obstacle_in_band_above_band_ground_only_and_empty_columns() {
        let mut s = scene();
        // (0, 0): road at layer 1 (top face -1.6 m), a car voxel right on it -> occupied.
        set(&mut s, 0, 0, 1, ROAD);
        set(&mut s, 0, 0, 2, CAR);
        // (1, 0): terrain, vegetation 2.4 m above it (layers 14..15) -> above the 2 m band: free.
        set(&mut s, 1, 0, 1, TERRAIN);
        set(&mut s, 1, 0, 14, VEGETATION);
        // (2, 0): road only -> free. (3, 0): empty column -> unknown.
        set(&mut s, 2, 0, 1, ROAD);
        // (0, 1): a pole with no ground under it: nominal ground -1.73 m, the pole at layer 3
        // (-1.4..-1.2 m, 0.33 m up) -> occupied.
        set(&mut s, 0, 1, 3, POLE);
        // (1, 1): vegetation alone, far above the nominal ground -> unknown (no surface, nothing in band).
        set(&mut s, 1, 1, 15, VEGETATION);
        let g = grid(&s, &OccupancyOptions::default());
        assert_eq!((g.width, g.height, g.resolution), (4, 3, 0.2));
        assert_eq!(g.origin, [0.0, -0.6, KITTI_GROUND_Z]);
        assert_eq!(g.get(0, 0), Some(OCCUPIED));
        assert_eq!(g.get(1, 0), Some(FREE));
        assert_eq!(g.get(2, 0), Some(FREE));
        assert_eq!(g.get(3, 0), Some(UNKNOWN));
        assert_eq!(g.get(0, 1), Some(OCCUPIED));
        assert_eq!(g.get(1, 1), Some(UNKNOWN));
        assert_eq!(g.get(4, 0), None);
        // Row-major from the lowest y: cell (0, 1) is data[4].
        assert_eq!(g.data[4], OCCUPIED);
        assert_eq!(g.counts(), [2, 2, 8]);
        let c = g.centre(3, 2);
        assert!(
            (c[0] - 0.7).abs() < 1e-6 && (c[1] - (-0.1)).abs() < 1e-6,
            "{c:?}"
        );
    }

    #[test]
    fn the_band_is_measured_from_the_lowest_ground_voxel_and_its_edges_move_the_result() {
        let mut s = scene();
        // Road at layer 2 (top face -1.4 m) and, higher in the same column, terrain at layer 6: the
        // ground level is the road's. A car voxel at layer 11 spans 1.6..1.8 m above it.
        set(&mut s, 0, 0, 2, ROAD);
        set(&mut s, 0, 0, 6, TERRAIN);
        set(&mut s, 0, 0, 11, CAR);
        let mut o = OccupancyOptions::default();
        assert_eq!(grid(&s, &o).get(0, 0), Some(OCCUPIED));
        // A band ending at 1.6 m no longer reaches it (overlap is strict), one at 1.61 m does.
        o.band_max = 1.6;
        assert_eq!(grid(&s, &o).get(0, 0), Some(FREE));
        o.band_max = 1.61;
        assert_eq!(grid(&s, &o).get(0, 0), Some(OCCUPIED));
        // A band starting above its top (1.8 m) leaves it below.
        o.band_min = 1.85;
        o.band_max = 3.0;
        assert_eq!(grid(&s, &o).get(0, 0), Some(FREE));
        // Without the road the terrain (top face -0.6 m) is the lowest ground: the car is 0.8..1.0 m up,
        // inside a band that ends at 1 m, which it was not above the road.
        o = OccupancyOptions {
            band_max: 1.0,
            ..Default::default()
        };
        assert_eq!(grid(&s, &o).get(0, 0), Some(FREE));
        set(&mut s, 0, 0, 2, 0);
        assert_eq!(grid(&s, &o).get(0, 0), Some(OCCUPIED));
    }

    #[test]
    fn the_nominal_ground_applies_only_without_a_ground_voxel() {
        let mut s = scene();
        // A car at layer 12 (0.4..0.6 m grid z): 2.13 m above the nominal ground -> above the band.
        set(&mut s, 0, 0, 12, CAR);
        let mut o = OccupancyOptions::default();
        assert_eq!(grid(&s, &o).get(0, 0), Some(UNKNOWN));
        // With the nominal ground 1 m higher (-0.73 m, a sensor mounted 1 m lower) the car is 1.13 m up.
        o.nominal_ground_z = -0.73;
        assert_eq!(grid(&s, &o).get(0, 0), Some(OCCUPIED));
        assert_eq!(grid(&s, &o).origin[2], -0.73);
    }

    #[test]
    fn the_class_lists_are_configurable_and_checked() {
        let mut s = scene();
        set(&mut s, 0, 0, 1, ROAD);
        set(&mut s, 0, 0, 2, VEGETATION);
        set(&mut s, 1, 0, 1, TERRAIN);
        let mut o = OccupancyOptions::default();
        assert_eq!(grid(&s, &o).get(0, 0), Some(OCCUPIED));
        // Vegetation in neither list: in the band it makes the cell unknown, not free.
        o.obstacle_classes.retain(|&c| c != VEGETATION);
        assert_eq!(grid(&s, &o).get(0, 0), Some(UNKNOWN));
        // Vegetation as ground (a robot that drives through grass): the column is free.
        o.ground_classes.push(VEGETATION);
        assert_eq!(grid(&s, &o).get(0, 0), Some(FREE));
        // Terrain as an obstacle: its column blocks (it is no longer ground; nominal ground applies).
        o.ground_classes.retain(|&c| c != TERRAIN);
        o.obstacle_classes.push(TERRAIN);
        assert_eq!(grid(&s, &o).get(1, 0), Some(OCCUPIED));

        let err = |o: &OccupancyOptions| occupancy_grid(&s, o).unwrap_err().to_string();
        let mut bad = OccupancyOptions::default();
        bad.ground_classes.push(CAR);
        assert!(err(&bad).contains("class 1 is in both"), "{}", err(&bad));
        bad = OccupancyOptions::default();
        bad.obstacle_classes.push(0);
        assert!(err(&bad).contains("class 0"), "{}", err(&bad));
        bad = OccupancyOptions {
            band_min: 2.0,
            band_max: 1.0,
            ..Default::default()
        };
        assert!(err(&bad).contains("band"), "{}", err(&bad));
        bad = OccupancyOptions {
            nominal_ground_z: f32::NAN,
            ..Default::default()
        };
        assert!(err(&bad).contains("nominal ground"), "{}", err(&bad));
        assert_eq!(bad.check().unwrap_err().to_string(), err(&bad));
        assert!(OccupancyOptions::default().check().is_ok());
    }

    #[test]
    fn a_coarse_voxel_that_reaches_into_the_band_counts() {
        // 1:8: four layers of 1.6 m from -2.0 m. A car in layer 0 without ground under it spans
        // -0.27..1.33 m around the nominal ground.
        let dims = GridDims::new(1, 1, 4);
        let mut labels = vec![0; 4];
        labels[0] = CAR;
        let s = SceneCompletion {
            scale: Scale::S1_8,
            dims,
            voxel_size: 1.6,
            origin: [0.0, 0.0, -2.0],
            labels,
            input: None,
        };
        assert_eq!(grid(&s, &OccupancyOptions::default()).data, vec![OCCUPIED]);
    }

    #[test]
    fn malformed_completions_are_refused() {
        let mut s = scene();
        s.labels.pop();
        let e = occupancy_grid(&s, &OccupancyOptions::default()).unwrap_err();
        assert!(matches!(e, crate::Error::InvalidInput(_)), "{e}");
        assert!(e.to_string().contains("191 labels"), "{e}");
        let mut s = scene();
        s.voxel_size = 0.0;
        assert!(occupancy_grid(&s, &OccupancyOptions::default()).is_err());
        let mut s = scene();
        s.origin[1] = f32::INFINITY;
        assert!(occupancy_grid(&s, &OccupancyOptions::default()).is_err());
    }
}
