//! What the C API adds over the Rust engine call: `lmsc_complete_grid` against `Engine::complete_one`
//! on the real fixture scan's grid, alternated call by call in one run, per loaded scale.
//! Run: `cargo bench -p lmsc-capi --bench overhead [-- SCALES]` (default `8,4`; e.g. `8,4,2,1`).

#[path = "../tests/common/mod.rs"]
mod common;

use lmsc::*;
use lmsc_runtime::engine::{Engine, EngineOptions, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::voxelize::voxelize;
use ndarray::ArrayView3;
use std::ffi::{CStr, CString};
use std::hint::black_box;
use std::time::Instant;

fn main() {
    let factors: Vec<u32> = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .unwrap_or_else(|| "8,4".into())
        .split(',')
        .map(|s| s.trim().parse().expect("scales like 8,4"))
        .collect();
    let scales: Vec<Scale> = factors
        .iter()
        .map(|&f| {
            Scale::ALL
                .into_iter()
                .find(|s| s.factor() == f as usize)
                .expect("1, 2, 4 or 8")
        })
        .collect();
    let grid = voxelize(&common::scan("000000"), None, GridDims::SEMANTIC_KITTI)
        .unwrap()
        .grid;
    let opts = EngineOptions {
        threads: Some(2),
        scales: Some(scales.clone()),
        ..EngineOptions::default()
    };
    let rust = Engine::open_with(common::models(), &opts).unwrap();
    let dir = CString::new(common::models().to_str().unwrap()).unwrap();
    let mut o = lmsc_engine_options_default();
    o.threads = 2;
    o.scales_mask = scales
        .iter()
        .map(|s| 1 << s.factor().trailing_zeros())
        .sum();
    let mut c_engine = std::ptr::null_mut();
    let code = unsafe { lmsc_engine_open(dir.as_ptr(), &o, &mut c_engine) };
    assert_eq!(code, LMSC_OK, "{:?}", unsafe {
        CStr::from_ptr(lmsc_last_error())
    });

    for (&factor, &scale) in factors.iter().zip(&scales) {
        let runs = if factor >= 4 { 30 } else { 8 };
        let (mut r, mut c) = (Vec::new(), Vec::new());
        for i in 0..runs + 1 {
            let t = Instant::now();
            let view = ArrayView3::from_shape(rust.grid().shape(), &grid).unwrap();
            black_box(rust.complete_one(view, scale, Want::LABELS).unwrap());
            let rust_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let mut out = std::ptr::null_mut();
            let code = unsafe {
                lmsc_complete_grid(c_engine, grid.as_ptr(), grid.len(), factor, &mut out)
            };
            assert_eq!(code, LMSC_OK);
            unsafe { lmsc_completion_free(black_box(out)) };
            let c_ms = t.elapsed().as_secs_f64() * 1e3;
            if i > 0 {
                r.push(rust_ms);
                c.push(c_ms);
            }
        }
        r.sort_by(f64::total_cmp);
        c.sort_by(f64::total_cmp);
        // What lmsc_complete_grid does besides the engine call, timed alone: the 0/1 check over the grid
        // and the voxel-centre list (the copy of the labels is shared with embed::complete_grid).
        let scene = lmsc_runtime::embed::complete_grid(&rust, &grid, scale).unwrap();
        let mut extra = Vec::new();
        for _ in 0..runs {
            let t = Instant::now();
            black_box(black_box(&grid).iter().fold(0u8, |m, &v| m.max(v)));
            let mut n = 0usize;
            scene.for_each_centre(None, |c| n += c.class as usize);
            black_box(n);
            extra.push(t.elapsed().as_secs_f64() * 1e3);
        }
        extra.sort_by(f64::total_cmp);
        println!(
            "{scale}: the C API's own work (0/1 check + centres) {:.3} ms = {:.2}% of the engine call",
            extra[extra.len() / 2],
            extra[extra.len() / 2] / r[r.len() / 2] * 100.0
        );
        let (rm, cm) = (r[r.len() / 2], c[c.len() / 2]);
        println!(
            "{scale}: Engine::complete_one median {rm:.2} ms (min {:.2}), lmsc_complete_grid median {cm:.2} ms \
             (min {:.2}): C API overhead {:+.2}% median, {:+.2}% min ({runs} alternated calls)",
            r[0],
            c[0],
            (cm / rm - 1.0) * 100.0,
            (c[0] / r[0] - 1.0) * 100.0
        );
    }
    unsafe { lmsc_engine_free(c_engine) };
}
