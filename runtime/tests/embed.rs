//! `embed::complete_cloud` on a real scan: the same labels as voxelizing the `.bin` scan and completing
//! the grid, the geometry of the scale, and one centre per non-empty voxel.

mod common;
#[path = "common/graph_meta.rs"]
mod graph_meta;

use lmsc_runtime::embed::{complete_cloud, complete_grid};
use lmsc_runtime::engine::{Engine, EngineOptions};
use lmsc_runtime::formats::pointcloud2::{datatype, PointCloud2, PointField};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::voxelize::{voxelize, SensorPose};
use std::path::Path;

#[test]
fn a_cloud_completes_like_its_bin_scan() {
    let dir = tempfile::tempdir().unwrap();
    let path = common::fixture_file(dir.path(), "000005.bin");
    let bytes = std::fs::read(&path).unwrap();
    let scan = read_scan(&path).unwrap();
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let opts = EngineOptions {
        threads: Some(2),
        scales: Some(vec![Scale::S1_8]),
        ..EngineOptions::default()
    };
    let engine = Engine::open_with(&models, &opts).unwrap();
    let f = |name, offset| PointField {
        name,
        offset,
        datatype: datatype::FLOAT32,
        count: 1,
    };
    let fields = [f("x", 0), f("y", 4), f("z", 8), f("intensity", 12)];
    let n = scan.len() as u32;
    let cloud = PointCloud2 {
        fields: &fields,
        point_step: 16,
        row_step: 16 * n,
        width: n,
        height: 1,
        is_bigendian: false,
        is_dense: true,
        data: &bytes,
    };
    let got = complete_cloud(&engine, &cloud, None, Scale::S1_8).unwrap();
    let input = voxelize(&scan, None, engine.grid()).unwrap();
    let want = complete_grid(&engine, &input.grid, Scale::S1_8).unwrap();
    assert_eq!(got.labels, want.labels);
    assert_eq!(got.input, Some(input.stats));
    assert_eq!(want.input, None);
    assert_eq!((got.dims.x, got.dims.y, got.dims.z), (32, 32, 4));
    assert!((got.voxel_size - 1.6).abs() < 1e-6);
    let centres = got.voxel_centres(None);
    assert_eq!(centres.len(), got.occupied());
    assert!(centres.len() > 100, "{} centres", centres.len());
    // With a pose, the input moves and the centres are mapped back by its inverse.
    let pose = SensorPose::from_matrix([
        [0.0, -1.0, 0.0, 20.0],
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ])
    .unwrap();
    let turned = complete_cloud(&engine, &cloud, Some(&pose), Scale::S1_8).unwrap();
    assert_ne!(turned.labels, got.labels);
    let back = turned.voxel_centres(Some(&pose));
    let grid_frame = turned.voxel_centres(None);
    for (b, g) in back.iter().zip(&grid_frame) {
        let again = pose.apply(b.xyz);
        assert!(
            again.iter().zip(&g.xyz).all(|(a, b)| (a - b).abs() < 1e-4),
            "{b:?} {g:?}"
        );
    }
    assert!(complete_grid(&engine, &input.grid[1..], Scale::S1_8).is_err());
    assert!(complete_cloud(&engine, &cloud, None, Scale::S1_1).is_err());
}

/// A graph trained on another voxel geometry takes grids, but points would be voxelized wrongly for it:
/// `complete_cloud` refuses with the reason.
#[test]
fn points_for_a_graph_of_another_geometry_are_refused() {
    let model = std::fs::read(common::contract().join("lmsc_1_8.onnx")).unwrap();
    let model = graph_meta::with_key(&model, "lmsc.voxel_size", Some("0.4"));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lmsc_1_8.onnx");
    std::fs::write(&path, model).unwrap();
    let engine = Engine::open(&path).unwrap();
    let grid = vec![0u8; engine.grid().len()];
    assert!(complete_grid(&engine, &grid, Scale::S1_8).is_ok());
    let f = |name, offset| PointField {
        name,
        offset,
        datatype: datatype::FLOAT32,
        count: 1,
    };
    let fields = [f("x", 0), f("y", 4), f("z", 8)];
    let data = [0u8; 12];
    let cloud = PointCloud2 {
        fields: &fields,
        point_step: 12,
        row_step: 12,
        width: 1,
        height: 1,
        is_bigendian: false,
        is_dense: true,
        data: &data,
    };
    let e = format!(
        "{:#}",
        complete_cloud(&engine, &cloud, None, Scale::S1_8).unwrap_err()
    );
    assert!(e.contains("voxels of 0.4 m"), "{e}");
}
