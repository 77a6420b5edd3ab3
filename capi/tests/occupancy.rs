//! `lmsc_occupancy_grid`: on a real scan the grid equals the Rust library's `nav::occupancy_grid` cell for
//! cell (defaults and caller options), and hostile calls (NULLs, lying counts and sizes, bad options, a
//! hand-made completion that lies about its labels) give an error code and a message, never a crash.

mod common;

use lmsc::*;
use lmsc_runtime::embed::complete_grid;
use lmsc_runtime::engine::{Engine, EngineOptions};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::nav::{occupancy_grid, OccupancyOptions, FREE, OCCUPIED, UNKNOWN};
use lmsc_runtime::voxelize::voxelize;
use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};

fn last_error() -> String {
    unsafe { CStr::from_ptr(lmsc_last_error()) }
        .to_string_lossy()
        .into_owned()
}

fn fails(got: i32, code: i32, needle: &str) {
    let msg = last_error();
    assert_eq!(got, code, "expected code {code}, got {got}: {msg}");
    assert!(
        msg.contains(needle),
        "message {msg:?} should mention {needle:?}"
    );
}

/// Calls `lmsc_occupancy_grid`; `*out` must be overwritten (NULL on failure).
fn project(
    c: *const LmscCompletion,
    o: *const LmscOccupancyOptions,
) -> (i32, *mut LmscOccupancyGrid) {
    let mut out = std::ptr::dangling_mut::<LmscOccupancyGrid>();
    let code = unsafe { lmsc_occupancy_grid(c, o, &mut out) };
    if code != LMSC_OK {
        assert!(out.is_null(), "a failed call left *out set");
    }
    (code, out)
}

/// A completion made by hand, as a careless or hostile caller might.
fn fake(dims: [u32; 3], labels: &[u8]) -> LmscCompletion {
    LmscCompletion {
        scale: 1,
        dims,
        voxel_size: 0.2,
        origin: [0.0, -25.6, -2.0],
        labels: labels.as_ptr(),
        num_labels: labels.len(),
        centres: null(),
        num_centres: 0,
        points_in: 0,
        points_kept: 0,
    }
}

#[test]
fn a_real_scan_projects_to_the_rust_librarys_grid() {
    let scan = common::scan("000000");
    let input = voxelize(&scan, None, GridDims::SEMANTIC_KITTI).unwrap();
    let dir = CString::new(common::models().to_str().unwrap()).unwrap();
    let mut opts = lmsc_engine_options_default();
    opts.scales_mask = 0b0100;
    opts.threads = 2;
    let mut e = null_mut();
    assert_eq!(
        unsafe { lmsc_engine_open(dir.as_ptr(), &opts, &mut e) },
        LMSC_OK,
        "{}",
        last_error()
    );
    let mut c = null_mut();
    let code = unsafe { lmsc_complete_grid(e, input.grid.as_ptr(), input.grid.len(), 4, &mut c) };
    assert_eq!(code, LMSC_OK, "{}", last_error());

    let rust = Engine::open_with(
        common::models(),
        &EngineOptions {
            threads: Some(2),
            scales: Some(vec![Scale::S1_4]),
            ..EngineOptions::default()
        },
    )
    .unwrap();
    let completion = complete_grid(&rust, &input.grid, Scale::S1_4).unwrap();

    // The defaults, then a narrower band with vegetation as ground (a robot that drives through grass).
    let mut custom = lmsc_occupancy_options_default();
    let obstacles: Vec<u8> = lmsc_runtime::nav::DEFAULT_OBSTACLE_CLASSES
        .into_iter()
        .filter(|&c| c != 15)
        .collect();
    let ground = [9u8, 10, 11, 12, 17, 15];
    custom.obstacle_classes = obstacles.as_ptr();
    custom.num_obstacle_classes = obstacles.len();
    custom.ground_classes = ground.as_ptr();
    custom.num_ground_classes = ground.len();
    custom.band_min = 0.2;
    custom.band_max = 1.2;
    custom.nominal_ground_z = -1.5;
    let rust_custom = OccupancyOptions {
        obstacle_classes: obstacles.clone(),
        ground_classes: ground.to_vec(),
        band_min: 0.2,
        band_max: 1.2,
        nominal_ground_z: -1.5,
    };
    let mut grids = Vec::new();
    for (o, want) in [
        (null(), OccupancyOptions::default()),
        (&custom as *const _, rust_custom),
    ] {
        let want = occupancy_grid(&completion, &want).unwrap();
        let (code, g) = project(c, o);
        assert_eq!(code, LMSC_OK, "{}", last_error());
        let gr = unsafe { &*g };
        assert_eq!((gr.width, gr.height, gr.resolution), (64, 64, 0.8));
        assert_eq!(gr.origin, want.origin);
        let data = unsafe { std::slice::from_raw_parts(gr.data, gr.num_cells) };
        assert_eq!(
            data,
            &want.data[..],
            "C grid differs from the Rust library's"
        );
        let [free, occupied, unknown] = want.counts();
        assert!(
            free > 100 && occupied > 100 && unknown > 0,
            "{:?}",
            want.counts()
        );
        assert_eq!(
            [LMSC_CELL_FREE, LMSC_CELL_OCCUPIED, LMSC_CELL_UNKNOWN],
            [FREE, OCCUPIED, UNKNOWN]
        );
        grids.push(want.data);
        unsafe { lmsc_occupancy_grid_free(g) };
    }
    assert_ne!(grids[0], grids[1], "the options changed nothing");
    unsafe {
        lmsc_completion_free(c);
        lmsc_engine_free(e);
    }
}

#[test]
fn hostile_calls_fail_with_a_code_and_a_message() {
    let labels = vec![0u8; 4 * 4 * 2];
    let ok = fake([4, 4, 2], &labels);
    let (code, g) = project(&ok, null());
    assert_eq!(code, LMSC_OK, "{}", last_error());
    assert_eq!(unsafe { (*g).num_cells }, 16);
    unsafe { lmsc_occupancy_grid_free(g) };

    assert_eq!(
        unsafe { lmsc_occupancy_grid(&ok, null(), null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT
    );
    fails(
        project(null(), null()).0,
        LMSC_ERROR_NULL_ARGUMENT,
        "completion",
    );

    // A completion that lies: fewer labels than its dims, dims whose product overflows, NULL labels.
    fails(
        project(&fake([4, 4, 3], &labels), null()).0,
        LMSC_ERROR_INVALID_ARGUMENT,
        "32 labels",
    );
    fails(
        project(&fake([u32::MAX; 3], &labels), null()).0,
        LMSC_ERROR_INVALID_ARGUMENT,
        "more than can be addressed",
    );
    let mut no_labels = fake([4, 4, 2], &labels);
    no_labels.labels = null();
    fails(
        project(&no_labels, null()).0,
        LMSC_ERROR_NULL_ARGUMENT,
        "completion->labels",
    );
    let mut bad_size = fake([4, 4, 2], &labels);
    bad_size.voxel_size = f32::NAN;
    fails(
        project(&bad_size, null()).0,
        LMSC_ERROR_INVALID_ARGUMENT,
        "voxel size",
    );

    // Options: another ABI's struct, lists that lie, rules the library refuses.
    let with = |f: &dyn Fn(&mut LmscOccupancyOptions)| {
        let mut o = lmsc_occupancy_options_default();
        f(&mut o);
        project(&ok, &o).0
    };
    fails(
        with(&|o| o.struct_size = 12),
        LMSC_ERROR_INVALID_ARGUMENT,
        "struct_size",
    );
    fails(
        with(&|o| o.obstacle_classes = null()),
        LMSC_ERROR_NULL_ARGUMENT,
        "options.obstacle_classes",
    );
    fails(
        with(&|o| o.num_ground_classes = 1 << 40),
        LMSC_ERROR_INVALID_ARGUMENT,
        "at most 256",
    );
    let zero = [0u8];
    fails(
        with(&|o| o.ground_classes = zero.as_ptr()),
        LMSC_ERROR_INVALID_ARGUMENT,
        "class 0",
    );
    fails(
        with(&|o| o.band_max = o.band_min),
        LMSC_ERROR_INVALID_ARGUMENT,
        "band",
    );
    fails(
        with(&|o| o.nominal_ground_z = f32::INFINITY),
        LMSC_ERROR_INVALID_ARGUMENT,
        "nominal ground",
    );
    let car = [1u8];
    fails(
        with(&|o| {
            o.ground_classes = car.as_ptr();
            o.num_ground_classes = 1;
        }),
        LMSC_ERROR_INVALID_ARGUMENT,
        "in both",
    );
    // Empty lists are allowed (NULL with 0): nothing is ground, so every cell is unknown.
    let mut none = lmsc_occupancy_options_default();
    none.ground_classes = null();
    none.num_ground_classes = 0;
    let (code, g) = project(&ok, &none);
    assert_eq!(code, LMSC_OK, "{}", last_error());
    let data = unsafe { std::slice::from_raw_parts((*g).data, (*g).num_cells) };
    assert!(data.iter().all(|&v| v == LMSC_CELL_UNKNOWN));
    unsafe {
        lmsc_occupancy_grid_free(g);
        lmsc_occupancy_grid_free(null_mut());
    }
}
