//! Speed of the per-sample data path: voxelizing a real scan, (un)packing a full grid, majority pooling.
//! Run: `cargo bench -p lmsc-runtime --bench formats`. Prints the median of N runs per step.

#[path = "../tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::voxel::{pack_bits, unpack_bits};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::pooling::pool_labels;
use lmsc_runtime::voxelize::voxelize;
use std::hint::black_box;

/// The median in ms and a "median (min)" text.
fn timed(runs: usize, f: impl FnMut()) -> (f64, String) {
    let (med, min) = common::time_ms(runs, f);
    (med, format!("median {med:.3} ms (min {min:.3})"))
}

fn main() {
    let dims = GridDims::SEMANTIC_KITTI;
    let bytes = common::fixture_bytes("000000.bin");
    let scan: Vec<[f32; 4]> = bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect();
    let lbytes = common::fixture_bytes("000000.label");
    let labels: Vec<u32> = lbytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let n = 51;

    for (name, l) in [("labelled ", Some(labels.as_slice())), ("any-point", None)] {
        let (_, t) = timed(n, || {
            black_box(voxelize(black_box(&scan), l, dims).unwrap());
        });
        println!(
            "voxelize fixture 000000 ({} points), {name}: {t} (target <= 2)",
            scan.len()
        );
    }

    let grid = voxelize(&scan, Some(&labels), dims).unwrap().grid;
    let packed = pack_bits(&grid);
    let (_, t) = timed(n, || {
        black_box(pack_bits(black_box(&grid)));
    });
    println!("pack   256x256x32: {t} (target <= 1)");
    let (_, t) = timed(n, || {
        black_box(unpack_bits(black_box(&packed), dims.len()));
    });
    println!("unpack 256x256x32: {t} (target <= 1)");

    for (name, grid) in [
        ("street scene", street_scene(dims)),
        ("iid noise (worst case)", noise(dims)),
    ] {
        let mut total = 0.0;
        for s in [Scale::S1_2, Scale::S1_4, Scale::S1_8] {
            let (ms, t) = timed(11, || {
                black_box(pool_labels(black_box(&grid), dims, s).unwrap());
            });
            total += ms;
            println!("pool {name}, 1:1 -> {s}: {t}");
        }
        println!("pool {name}, all three: {total:.3} ms median wall (target well under 50)");
    }
}

/// A spatially coherent label grid: ground classes in lateral stripes, building blocks, empty air, and
/// invalid (255) far away and high up, roughly the make-up of real SemanticKITTI ground truth.
fn street_scene(d: GridDims) -> Vec<u8> {
    let mut g = vec![0u8; d.len()];
    for x in 0..d.x {
        for y in 0..d.y {
            let off = y.abs_diff(d.y / 2);
            for z in 0..d.z {
                g[d.index(x, y, z)] = if x > 200 || (z >= 20 && x > 150) {
                    255
                } else if z < 8 {
                    match off {
                        0..=39 => 9,
                        40..=54 => 11,
                        _ => 17,
                    }
                } else if z < 20 && off >= 55 && (x / 32 + y / 32) % 3 == 0 {
                    13
                } else {
                    0
                };
            }
        }
    }
    g
}

/// Independent labels per voxel: ~45% empty, ~30% invalid, the rest semantic; no block is uniform.
fn noise(d: GridDims) -> Vec<u8> {
    let mut state = 7u32;
    (0..d.len())
        .map(|i| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            match state >> 24 {
                0..=114 => 0,
                115..=191 => 255,
                _ => ((i / 4096) % 19 + 1) as u8,
            }
        })
        .collect()
}
