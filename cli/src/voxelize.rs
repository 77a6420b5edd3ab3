//! `lmsc-runtime voxelize`: one scan to a bit-packed SemanticKITTI input grid, through
//! [`lmsc_runtime::voxelize`], optionally cut to fewer layers first ([`lmsc_runtime::beams`]).

use crate::choice::choice;
use anyhow::{Context, Result};
use lmsc_runtime::beams::keep_layers;
use lmsc_runtime::formats::velodyne::{read_point_labels, read_scan};
use lmsc_runtime::formats::voxel::{write_packed, Release};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::voxelize;
use std::path::PathBuf;

/// Options of `lmsc-runtime voxelize`.
#[derive(clap::Args, Debug)]
pub struct VoxelizeArgs {
    /// Scan: f32 little-endian (x, y, z, intensity) per point.
    #[arg(long)]
    pub input: PathBuf,
    /// Output grid, bit-packed MSB first, file layout (x, y, z).
    #[arg(long = "out", alias = "output")]
    pub output: PathBuf,
    /// Per-point SemanticKITTI labels (u32); with them a voxel is occupied only if its majority label is
    /// non-zero, which reproduces the official inputs. Without them any point occupies its voxel.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Release convention of the written file (v1.1 unless a v1.0 tool must read it).
    #[arg(long, default_value = "v1.1", value_parser = choice::<Release>())]
    pub release: Release,
    /// Keep only N of the scan's layers (rings) before voxelizing: every k-th ring, k = rings / N, as
    /// the LMSCNet paper cut KITTI's 64 layers to 32, 16 and 8. Rings come from the scan order (KITTI
    /// stores a scan ring by ring), or from a `.pcd` cloud's `ring` field [default: every layer].
    #[arg(long, value_name = "N")]
    pub layers: Option<usize>,
    /// Grid size in voxels (for tests and experiments; the network expects 256x256x32).
    #[arg(long, default_value = "256x256x32", hide = true)]
    pub grid: GridDims,
}

/// `lmsc-runtime voxelize`: one scan to a packed input grid, with a summary of what was dropped.
pub fn voxelize_command(a: &VoxelizeArgs) -> Result<()> {
    a.grid.validate()?;
    let (points, ring_ids) = if a.input.extension().is_some_and(|e| e == "pcd") {
        lmsc_runtime::formats::pcd::read_pcd_with_rings(&a.input)?
    } else {
        (read_scan(&a.input)?, None)
    };
    let labels = match &a.labels {
        Some(p) => Some(read_point_labels(p, points.len())?),
        None => None,
    };
    let (points, labels) = match a.layers {
        None => (points, labels),
        Some(n) => {
            let s = keep_layers(&points, labels.as_deref(), ring_ids.as_deref(), n)
                .with_context(|| format!("--layers {n} of {}", a.input.display()))?;
            println!(
                "{}: kept {n} of {} layers (rings 0, {}, {}, ...): {} of {} points",
                a.input.display(),
                s.rings,
                s.stride,
                2 * s.stride,
                s.points.len(),
                points.len()
            );
            (s.points, s.labels)
        }
    };
    let mut v = voxelize(&points, labels.as_deref(), a.grid)
        .with_context(|| format!("voxelizing {}", a.input.display()))?;
    a.release.from_v11(&mut v.grid);
    write_packed(&a.output, &v.grid, a.grid)?;
    let s = v.stats;
    println!(
        "{}: {} points, {} in the grid; dropped: {} non-finite, {} out of range, {} ego car, {} outside grid",
        a.input.display(),
        s.points,
        s.kept,
        s.dropped_non_finite,
        s.dropped_range,
        s.dropped_ego_car,
        s.dropped_outside_grid
    );
    let rule = if labels.is_some() {
        format!(
            "majority label non-zero; {} voxels with an unlabeled majority left empty",
            s.majority_unlabeled
        )
    } else {
        "any point".to_string()
    };
    println!(
        "wrote {} ({} grid, {}): {} occupied voxels ({:.2}%), rule: {rule}",
        a.output.display(),
        a.grid,
        a.release,
        s.occupied,
        100.0 * s.occupied as f64 / a.grid.len() as f64
    );
    Ok(())
}
