//! What robot software calls: a point cloud (or grid) in, a label grid with its geometry and the list of
//! non-empty voxel centres out. The C API (`capi/`) is a thin shell over these functions, so C++ and Rust
//! callers get the same bytes.

use crate::engine::{Engine, Want};
use crate::error::{ensure, invalid, Context, Result};
use crate::formats::pointcloud2::{voxelize_cloud, PointCloud2};
use crate::grid::{GridDims, Scale, GRID_ORIGIN, VOXEL_SIZE};
use crate::voxelize::{SensorPose, VoxelizeStats};
use ndarray::ArrayView3;

/// A completed scene at one scale, in the grid frame.
#[derive(Clone, Debug)]
pub struct SceneCompletion {
    pub scale: Scale,
    /// Output grid at `scale`.
    pub dims: GridDims,
    /// Edge of one output voxel in metres (the input voxel size times the scale factor).
    pub voxel_size: f32,
    /// Grid-frame position of the grid's minimum corner.
    pub origin: [f32; 3],
    /// Class per voxel (0 = empty), file layout (x, y, z), C order.
    pub labels: Vec<u8>,
    /// How the input points were voxelized; `None` when a grid came in.
    pub input: Option<VoxelizeStats>,
}

/// One non-empty voxel: its centre in metres and its class (1..).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VoxelCentre {
    pub xyz: [f32; 3],
    pub class: u8,
}

impl SceneCompletion {
    /// Centres of the non-empty voxels, in file order: what a node publishes as a PointCloud2 or marker
    /// array. `pose` given: mapped back to the sensor frame (the inverse of the pose the cloud came in
    /// with); `None`: grid frame.
    pub fn voxel_centres(&self, pose: Option<&SensorPose>) -> Vec<VoxelCentre> {
        let mut out = Vec::new();
        self.for_each_centre(pose, |c| out.push(c));
        out
    }

    /// Number of non-empty voxels.
    pub fn occupied(&self) -> usize {
        self.labels.iter().filter(|&&c| c != 0).count()
    }

    /// Calls `f` for every non-empty voxel's centre (see [`SceneCompletion::voxel_centres`]).
    pub fn for_each_centre(&self, pose: Option<&SensorPose>, mut f: impl FnMut(VoxelCentre)) {
        let d = self.dims;
        let pose = pose.filter(|p| !p.is_identity());
        let h = self.voxel_size as f64;
        let at = |o: f32, i: usize| (o as f64 + (i as f64 + 0.5) * h) as f32;
        for (n, &class) in self.labels.iter().enumerate() {
            if class == 0 {
                continue;
            }
            let (x, rest) = (n / (d.y * d.z), n % (d.y * d.z));
            let (y, z) = (rest / d.z, rest % d.z);
            let g = [
                at(self.origin[0], x),
                at(self.origin[1], y),
                at(self.origin[2], z),
            ];
            let xyz = match pose {
                Some(p) => p.apply_inverse(g),
                None => g,
            };
            f(VoxelCentre { xyz, class });
        }
    }
}

/// Checks that `scale`'s graph was trained on the voxelizer's geometry (SemanticKITTI's 0.2 m voxels
/// from [`GRID_ORIGIN`]); a graph of another geometry can only take grids made for it.
pub fn check_point_input(engine: &Engine, scale: Scale) -> Result<()> {
    let info = engine.info(scale)?;
    ensure!(
        info.voxel_size == VOXEL_SIZE && info.grid_origin == GRID_ORIGIN,
        invalid!(
            "{} was trained on voxels of {} m from origin {:?}, but points are voxelized with the \
         SemanticKITTI geometry ({VOXEL_SIZE} m from {GRID_ORIGIN:?}); pass it grids instead",
            info.path.display(),
            info.voxel_size,
            info.grid_origin
        )
    );
    Ok(())
}

/// Voxelizes `cloud` (sensor frame, `pose` into the grid frame) and completes it at `scale`.
pub fn complete_cloud(
    engine: &Engine,
    cloud: &PointCloud2<'_>,
    pose: Option<&SensorPose>,
    scale: Scale,
) -> Result<SceneCompletion> {
    check_point_input(engine, scale)?;
    let v = voxelize_cloud(cloud, pose, engine.grid())?;
    let mut out = complete_grid(engine, &v.grid, scale)?;
    out.input = Some(v.stats);
    Ok(out)
}

/// Completes a 0/1 occupancy grid (file layout, the engine's input dims) at `scale`.
pub fn complete_grid(engine: &Engine, occupancy: &[u8], scale: Scale) -> Result<SceneCompletion> {
    let grid = engine.grid();
    ensure!(
        occupancy.len() == grid.len(),
        invalid!(
            "occupancy grid has {} voxels but the engine expects {grid} = {}",
            occupancy.len(),
            grid.len()
        )
    );
    let info = engine.info(scale)?;
    let (voxel_size, origin) = (info.voxel_size * scale.factor() as f32, info.grid_origin);
    let view = ArrayView3::from_shape(grid.shape(), occupancy).context("occupancy grid shape")?;
    let c = engine.complete_one(view, scale, Want::LABELS)?;
    let labels = if c.labels.is_standard_layout() {
        c.labels.into_raw_vec_and_offset().0
    } else {
        c.labels.iter().copied().collect()
    };
    ensure!(
        labels.len() == c.dims.len(),
        invalid!(
            "the engine returned {} labels for a {} grid",
            labels.len(),
            c.dims
        )
    );
    Ok(SceneCompletion {
        scale,
        dims: c.dims,
        voxel_size,
        origin,
        labels,
        input: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centres_sit_in_the_middle_of_their_voxels() {
        let dims = GridDims::new(4, 2, 2);
        let mut labels = vec![0u8; dims.len()];
        labels[dims.index(3, 1, 0)] = 9;
        labels[dims.index(0, 0, 1)] = 1;
        let s = SceneCompletion {
            scale: Scale::S1_8,
            dims,
            voxel_size: 1.6,
            origin: [0.0, -25.6, -2.0],
            labels,
            input: None,
        };
        let c = s.voxel_centres(None);
        assert_eq!(c.len(), 2);
        let near = |a: [f32; 3], b: [f32; 3]| a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert_eq!((c[0].class, c[1].class), (1, 9));
        assert!(near(c[0].xyz, [0.8, -24.8, 0.4]), "{:?}", c[0]);
        assert!(near(c[1].xyz, [5.6, -23.2, -1.2]), "{:?}", c[1]);
        // A sensor 1 m lower than KITTI's (grid z = sensor z - 1): in its frame the centres sit 1 m higher.
        let pose = SensorPose::from_matrix([
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, -1.0],
            [0.0, 0.0, 0.0, 1.0],
        ])
        .unwrap();
        let up = s.voxel_centres(Some(&pose));
        assert!((up[1].xyz[2] - (-0.2)).abs() < 1e-6, "{:?}", up[1]);
        assert_eq!(s.occupied(), 2);
    }
}
