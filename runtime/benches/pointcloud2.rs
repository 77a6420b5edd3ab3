//! PointCloud2 voxelization against the `.bin` voxelizer on the real fixture scan (~124k points), the
//! two alternated call by call in one run so machine drift hits both alike. Prints medians and the
//! ratio; the PointCloud2 path reads straight from the message bytes, the `.bin` path from the parsed
//! `Vec<[f32; 4]>` (its best case: file parsing not counted) and with parsing.
//! Run: `cargo bench -p lmsc-runtime --bench pointcloud2`.

#[path = "../tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::pointcloud2::{datatype, voxelize_cloud, PointCloud2, PointField};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::voxelize;
use std::hint::black_box;
use std::time::Instant;

fn field(name: &str, offset: u32, dt: u8) -> PointField<'_> {
    PointField {
        name,
        offset,
        datatype: dt,
        count: 1,
    }
}

/// (median, min) in ms. On a shared machine the minimum is the closer estimate of the unloaded time.
fn median(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

fn parse(bytes: &[u8]) -> Vec<[f32; 4]> {
    bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect()
}

fn main() {
    let dims = GridDims::SEMANTIC_KITTI;
    let bytes = common::fixture_bytes("000000.bin");
    let scan = parse(&bytes);
    let n = scan.len() as u32;
    // The KITTI bytes as they are, and a 32-byte Velodyne-driver layout with padding.
    let kitti = [
        field("x", 0, datatype::FLOAT32),
        field("y", 4, datatype::FLOAT32),
        field("z", 8, datatype::FLOAT32),
        field("intensity", 12, datatype::FLOAT32),
    ];
    let mut padded = vec![0u8; scan.len() * 32];
    for (p, o) in scan.iter().zip(padded.chunks_exact_mut(32)) {
        for (i, v) in p.iter().enumerate() {
            let at = if i < 3 { i * 4 } else { 16 };
            o[at..at + 4].copy_from_slice(&v.to_le_bytes());
        }
    }
    let velodyne = [
        field("x", 0, datatype::FLOAT32),
        field("y", 4, datatype::FLOAT32),
        field("z", 8, datatype::FLOAT32),
        field("intensity", 16, datatype::FLOAT32),
        field("ring", 20, datatype::UINT16),
    ];
    let cloud = |fields, data, step: u32| PointCloud2 {
        fields,
        point_step: step,
        row_step: n * step,
        width: n,
        height: 1,
        is_bigendian: false,
        is_dense: true,
        data,
    };
    let kitti_cloud = cloud(&kitti, &bytes, 16);
    let velodyne_cloud = cloud(&velodyne, &padded, 32);
    assert_eq!(
        voxelize_cloud(&velodyne_cloud, None, dims).unwrap().grid,
        voxelize(&scan, None, dims).unwrap().grid
    );

    let rounds = 60;
    let mut t: [Vec<f64>; 4] = Default::default();
    let time = |f: &mut dyn FnMut()| {
        let s = Instant::now();
        f();
        s.elapsed().as_secs_f64() * 1e3
    };
    // The three in-place paths alternate in a rotated order, so drift and position hit all alike. The
    // path through a point vector allocates 2 MB per call, which disturbs whatever runs after it, so it
    // is timed in its own loop afterwards.
    for r in 0..rounds {
        for k in 0..3 {
            let v = [0, 2, 3][(r + k) % 3];
            let ms = match v {
                0 => time(&mut || {
                    black_box(voxelize(black_box(&scan), None, dims).unwrap());
                }),
                2 => time(&mut || {
                    black_box(voxelize_cloud(black_box(&kitti_cloud), None, dims).unwrap());
                }),
                _ => time(&mut || {
                    black_box(voxelize_cloud(black_box(&velodyne_cloud), None, dims).unwrap());
                }),
            };
            t[v].push(ms);
        }
    }
    for _ in 0..rounds {
        t[1].push(time(&mut || {
            black_box(voxelize(&parse(black_box(&bytes)), None, dims).unwrap());
        }));
    }
    let [bin, bin_parse, pc_kitti, pc_velodyne] = t.map(median);
    println!("{n} points, {rounds} rounds, median (min) ms:");
    let row = |name: &str, (med, min): (f64, f64)| {
        println!(
            "  {name:<44} {med:.3} ({min:.3})  {:.2}x ({:.2}x) the parsed .bin path",
            med / bin.0,
            min / bin.1
        )
    };
    row(".bin voxelize (parsed Vec<[f32; 4]>)", bin);
    row(".bin parse + voxelize", bin_parse);
    row("PointCloud2, 16-byte KITTI layout", pc_kitti);
    row("PointCloud2, 32-byte padded Velodyne layout", pc_velodyne);
}
