//! The PointCloud2 layout parser and reader fed hostile layouts (unknown datatypes, offsets past the
//! point, row_step and data sizes that lie, duplicate or missing x/y/z, zero sizes) over random or
//! float-filled data: every message gives `Ok` with the grid a naive reader written here gives, or an
//! explained `Err`; never a panic or an outsized allocation.

#[path = "common/hostile.rs"]
mod hostile;

use hostile::{cases, runner, Tally};
use lmsc_runtime::formats::pointcloud2::{
    datatype, datatype_size, voxelize_cloud, PointCloud2, PointField,
};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::{filter_reason, point_to_voxel, Voxelized};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

const NAMES: [&str; 6] = ["x", "y", "z", "intensity", "ring", ""];

#[derive(Clone, Debug)]
struct Case {
    fields: Vec<(usize, u32, u8, u32)>,
    point_step: u32,
    width: u32,
    height: u32,
    row_pad: i32,
    data_delta: i32,
    big_endian: bool,
    fill: u8,
    seed: u64,
}

fn case() -> impl Strategy<Value = Case> {
    let field = (0..NAMES.len(), 0u32..40, 0u8..10, 0u32..3);
    // Mostly plausible layouts (xyz present, near-valid sizes) so the reader itself gets exercised.
    let plausible = (
        prop::collection::vec(field.clone(), 0..3),
        prop_oneof![Just(datatype::FLOAT32), Just(datatype::FLOAT64)],
        prop::sample::select(vec![0u32, 4, 8]),
    )
        .prop_map(|(extra, dt, gap)| {
            let s = datatype_size(dt).unwrap() as u32;
            let mut f = vec![
                (0, gap, dt, 1),
                (1, gap + s, dt, 1),
                (2, gap + 2 * s, dt, 1),
            ];
            f.extend(extra);
            f
        });
    (
        prop_oneof![plausible, prop::collection::vec(field, 0..6)],
        0u32..48,
        0u32..24,
        0u32..5,
        prop_oneof![Just(0i32), -8i32..8],
        prop_oneof![Just(0i32), -8i32..8],
        any::<bool>(),
        0u8..3,
        any::<u64>(),
    )
        .prop_map(
            |(fields, point_step, width, height, row_pad, data_delta, big_endian, fill, seed)| {
                Case {
                    fields,
                    point_step,
                    width,
                    height,
                    row_pad,
                    data_delta,
                    big_endian,
                    fill,
                    seed,
                }
            },
        )
}

/// The data bytes: random, or every 4/8-byte slot an encoded float in the grid's neighbourhood.
fn data(c: &Case, len: usize) -> Vec<u8> {
    let mut s = c.seed | 1;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let mut out = vec![0u8; len];
    match c.fill {
        0 => out.iter_mut().for_each(|b| *b = next() as u8),
        f => {
            let w = if f == 1 { 4 } else { 8 };
            for chunk in out.chunks_mut(w) {
                let v = (next() % 800) as f64 * 0.1 - 20.0;
                let b: Vec<u8> = match (w, c.big_endian) {
                    (4, false) => (v as f32).to_le_bytes().to_vec(),
                    (4, true) => (v as f32).to_be_bytes().to_vec(),
                    (_, false) => v.to_le_bytes().to_vec(),
                    (_, true) => v.to_be_bytes().to_vec(),
                };
                let n = chunk.len();
                chunk.copy_from_slice(&b[..n]);
            }
        }
    }
    out
}

/// Reads the cloud point by point, by the message's definition, and applies the voxelizer's rule.
fn naive(cloud: &PointCloud2<'_>, dims: GridDims) -> Vec<u8> {
    let mut grid = vec![0u8; dims.len()];
    let find = |n: &str| cloud.fields.iter().find(|f| f.name == n).unwrap();
    let (fx, fy, fz) = (find("x"), find("y"), find("z"));
    for r in 0..cloud.height as usize {
        for col in 0..cloud.width as usize {
            let base = r * cloud.row_step as usize + col * cloud.point_step as usize;
            let read = |f: &PointField<'_>| {
                let at = &cloud.data[base + f.offset as usize..];
                if f.datatype == datatype::FLOAT32 {
                    let b = [at[0], at[1], at[2], at[3]];
                    if cloud.is_bigendian {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    }
                } else {
                    let b: [u8; 8] = at[..8].try_into().unwrap();
                    (if cloud.is_bigendian {
                        f64::from_be_bytes(b)
                    } else {
                        f64::from_le_bytes(b)
                    }) as f32
                }
            };
            let p = [read(fx), read(fy), read(fz)];
            if filter_reason(p).is_none() {
                if let Some(v) = point_to_voxel(p, dims) {
                    grid[v] = 1;
                }
            }
        }
    }
    grid
}

fn check(cloud: &PointCloud2<'_>, v: &Voxelized, dims: GridDims) -> Result<(), TestCaseError> {
    let s = v.stats;
    prop_assert_eq!(s.points, (cloud.width * cloud.height) as usize);
    prop_assert_eq!(
        s.kept
            + s.dropped_non_finite
            + s.dropped_range
            + s.dropped_ego_car
            + s.dropped_outside_grid,
        s.points
    );
    prop_assert_eq!(v.grid.iter().filter(|&&b| b == 1).count(), s.occupied);
    prop_assert!(
        v.grid == naive(cloud, dims),
        "grid differs from the naive reader"
    );
    Ok(())
}

#[test]
fn hostile_pointcloud2_layouts() {
    let dims = GridDims::new(128, 128, 32);
    let n = cases(3000);
    let tally = Tally::default();
    runner(n)
        .run(&case(), |c| {
            let names: Vec<PointField<'_>> = c
                .fields
                .iter()
                .map(|&(name, offset, datatype, count)| PointField {
                    name: NAMES[name],
                    offset,
                    datatype,
                    count,
                })
                .collect();
            let row_step = (c.width * c.point_step) as i64 + c.row_pad as i64;
            let row_step = row_step.clamp(0, u32::MAX as i64) as u32;
            let len = (row_step as i64 * c.height as i64 + c.data_delta as i64).max(0) as usize;
            let bytes = data(&c, len);
            let cloud = PointCloud2 {
                fields: &names,
                point_step: c.point_step,
                row_step,
                width: c.width,
                height: c.height,
                is_bigendian: c.big_endian,
                is_dense: c.seed % 2 == 0,
                data: &bytes,
            };
            let r = voxelize_cloud(&cloud, None, dims);
            tally.record(&r)?;
            if let Ok(v) = &r {
                check(&cloud, v, dims)?;
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("PointCloud2: {e}"));
    tally.report("PointCloud2 layout + voxelize", n);
    let accepted = tally.accepted.load(std::sync::atomic::Ordering::Relaxed);
    assert!(
        accepted > n as usize / 20,
        "only {accepted} of {n} layouts accepted: the strategy is too hostile to test the reader"
    );
}
