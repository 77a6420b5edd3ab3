//! The occupancy grid the CLI's `--occupancy` writes, from the Rust library alone: each KITTI scan is
//! voxelized as a PointCloud2 (`embed::complete_cloud`, the C API's path), completed at SCALE and
//! projected with `nav`; `OUT_DIR/FRAME.yaml` + `FRAME.pgm` (`FRAME_1_S.*` below 1:1, as the CLI names
//! them) are map_server's pair. ros/test/e2e.sh compares them with the CLI's own `--occupancy` files
//! and, where the pose comes from tf (which the CLI cannot take), with lmsc_node's `~occupancy`.
//!
//! ```text
//! cargo run -p lmsc-runtime --example occupancy_reference -- MODELS_DIR SCALE OUT_DIR SCAN.bin... \
//!     [--band MIN MAX] [--ground-z Z] [--obstacles 1,2,..] [--ground 9,10,..]
//! ```
//! `LMSC_POSE="16 numbers"` (row-major sensor-to-grid 4x4) sets the pose, as lmsc_node's ~sensor_to_grid.

use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::embed::complete_cloud;
use lmsc_runtime::engine::{Engine, EngineOptions};
use lmsc_runtime::formats::pointcloud2::{datatype, PointCloud2, PointField};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::nav::map_server::write_occupancy;
use lmsc_runtime::nav::{occupancy_grid, OccupancyOptions};
use lmsc_runtime::voxelize::SensorPose;
use std::path::{Path, PathBuf};

fn classes(s: &str) -> Result<Vec<u8>> {
    s.split(',')
        .filter(|c| !c.is_empty())
        .map(|c| c.trim().parse().with_context(|| format!("class id {c:?}")))
        .collect()
}

fn pose() -> Result<Option<SensorPose>> {
    let Ok(text) = std::env::var("LMSC_POSE") else {
        return Ok(None);
    };
    let v: Vec<f64> = text
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .context("LMSC_POSE")?;
    ensure!(v.len() == 16, "LMSC_POSE must hold 16 numbers");
    let m = std::array::from_fn(|r| std::array::from_fn(|c| v[r * 4 + c]));
    Ok(Some(SensorPose::from_matrix(m)?))
}

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut options = OccupancyOptions::default();
    let mut i = 0;
    while i < args.len() {
        let flag = args[i].clone();
        let value = |k: usize| -> Result<String> {
            args.get(i + k)
                .cloned()
                .with_context(|| format!("{flag} needs a value"))
        };
        let taken = match flag.as_str() {
            "--band" => {
                options.band_min = value(1)?.parse()?;
                options.band_max = value(2)?.parse()?;
                3
            }
            "--ground-z" => {
                options.nominal_ground_z = value(1)?.parse()?;
                2
            }
            "--obstacles" => {
                options.obstacle_classes = classes(&value(1)?)?;
                2
            }
            "--ground" => {
                options.ground_classes = classes(&value(1)?)?;
                2
            }
            _ => {
                i += 1;
                continue;
            }
        };
        args.drain(i..i + taken);
    }
    let [models, scale, out, scans @ ..] = &args[..] else {
        bail!(
            "usage: occupancy_reference MODELS_DIR SCALE OUT_DIR SCAN.bin... [--band MIN MAX] ..."
        );
    };
    ensure!(!scans.is_empty(), "no scans given");
    let scale: Scale = match scale.as_str() {
        "1" => Scale::S1_1,
        "2" => Scale::S1_2,
        "4" => Scale::S1_4,
        "8" => Scale::S1_8,
        s => bail!("scale {s}: expected 1, 2, 4 or 8"),
    };
    let pose = pose()?;
    // lmsc_node's engine: 2 threads, one graph, the default kernels and observed-voxel rule.
    let engine = Engine::open_with(
        models,
        &EngineOptions {
            threads: Some(2),
            scales: Some(vec![scale]),
            ..EngineOptions::default()
        },
    )?;
    let f = |name, offset| PointField {
        name,
        offset,
        datatype: datatype::FLOAT32,
        count: 1,
    };
    let fields = [f("x", 0), f("y", 4), f("z", 8), f("intensity", 12)];
    for scan in scans {
        let bytes = std::fs::read(scan).with_context(|| format!("reading {scan}"))?;
        ensure!(bytes.len() % 16 == 0, "{scan} is not a KITTI scan");
        let n = (bytes.len() / 16) as u32;
        let cloud = PointCloud2 {
            fields: &fields,
            point_step: 16,
            row_step: 16 * n,
            width: n,
            height: 1,
            is_bigendian: false,
            is_dense: false,
            data: &bytes,
        };
        let c = complete_cloud(&engine, &cloud, pose.as_ref(), scale)?;
        let stem = Path::new(scan)
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.split('.').next())
            .context("scan name")?;
        // Named as the CLI names its outputs: the scale appended below 1:1.
        let stem = match scale {
            Scale::S1_1 => stem.to_string(),
            s => format!("{stem}_{}", s.name()),
        };
        let yaml = PathBuf::from(out).join(format!("{stem}.yaml"));
        write_occupancy(&c, &options, &yaml)?;
        let [free, occupied, unknown] = occupancy_grid(&c, &options)?.counts();
        println!(
            "{stem}: 1:{} occupancy {}: {free} free, {occupied} occupied, {unknown} unknown",
            scale.factor(),
            yaml.display()
        );
    }
    Ok(())
}
