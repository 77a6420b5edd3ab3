//! The C API called as C would call it: results equal the Rust engine's on a real scan, and hostile
//! inputs (NULL pointers, wrong sizes, lying layouts, a models dir that is not one) give an error code
//! and a message, never a crash.

mod common;

use lmsc::*;
use lmsc_runtime::engine::{Engine, EngineOptions, Gate, Kernels, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::voxelize::voxelize;
use ndarray::ArrayView3;
use std::ffi::{c_char, CStr, CString};
use std::ptr::{null, null_mut};

fn last_error() -> String {
    unsafe { CStr::from_ptr(lmsc_last_error()) }
        .to_string_lossy()
        .into_owned()
}

/// Asserts a call failed with `code` and a message containing `needle`.
fn fails(got: i32, code: i32, needle: &str) {
    let msg = last_error();
    assert_eq!(got, code, "expected code {code}, got {got}: {msg}");
    assert!(
        msg.contains(needle),
        "message {msg:?} should mention {needle:?}"
    );
}

struct Engine_(*mut LmscEngine);

impl Drop for Engine_ {
    fn drop(&mut self) {
        unsafe { lmsc_engine_free(self.0) };
    }
}

// The C API documents an engine as shareable between threads; the tests do exactly that.
unsafe impl Send for Engine_ {}
unsafe impl Sync for Engine_ {}

fn open(dir: &std::path::Path, mask: u32) -> Engine_ {
    let dir = CString::new(dir.to_str().unwrap()).unwrap();
    let mut opts = lmsc_engine_options_default();
    opts.scales_mask = mask;
    opts.threads = 2;
    let mut e = null_mut();
    let code = unsafe { lmsc_engine_open(dir.as_ptr(), &opts, &mut e) };
    assert_eq!(code, LMSC_OK, "{}", last_error());
    assert!(!e.is_null());
    Engine_(e)
}

/// A PointCloud2 over `data` in the padded layout of `common::padded_cloud`.
struct Cloud {
    names: Vec<CString>,
    fields: Vec<LmscPointField>,
}

impl Cloud {
    fn padded() -> Cloud {
        let spec = [
            ("x", 0, LMSC_FLOAT32),
            ("y", 4, LMSC_FLOAT32),
            ("z", 8, LMSC_FLOAT32),
            ("intensity", 16, LMSC_FLOAT32),
            ("ring", 20, LMSC_UINT16),
        ];
        let names: Vec<CString> = spec.iter().map(|s| CString::new(s.0).unwrap()).collect();
        let fields = spec
            .iter()
            .zip(&names)
            .map(|(s, n)| LmscPointField {
                name: n.as_ptr(),
                offset: s.1,
                datatype: s.2,
                count: 1,
            })
            .collect();
        Cloud { names, fields }
    }

    fn msg(&self, data: &[u8]) -> LmscPointCloud2 {
        let n = (data.len() / common::POINT_STEP) as u32;
        LmscPointCloud2 {
            fields: self.fields.as_ptr(),
            num_fields: self.fields.len(),
            point_step: common::POINT_STEP as u32,
            row_step: n * common::POINT_STEP as u32,
            width: n,
            height: 1,
            is_bigendian: 0,
            is_dense: 1,
            data: data.as_ptr(),
            data_len: data.len(),
        }
    }
}

struct Completion(*mut LmscCompletion);

impl Completion {
    fn get(&self) -> &LmscCompletion {
        unsafe { &*self.0 }
    }
    fn labels(&self) -> &[u8] {
        let c = self.get();
        unsafe { std::slice::from_raw_parts(c.labels, c.num_labels) }
    }
    fn centres(&self) -> &[LmscVoxelCentre] {
        let c = self.get();
        unsafe { std::slice::from_raw_parts(c.centres, c.num_centres) }
    }
}

impl Drop for Completion {
    fn drop(&mut self) {
        unsafe { lmsc_completion_free(self.0) };
    }
}

fn points(e: &Engine_, cloud: &LmscPointCloud2, pose: *const f64, scale: u32) -> (i32, Completion) {
    let mut out = std::ptr::dangling_mut::<LmscCompletion>(); // must be overwritten, with NULL on failure
    let code = unsafe { lmsc_complete_points(e.0, cloud, pose, scale, &mut out) };
    (code, Completion(out))
}

fn grid(e: &Engine_, g: &[u8], scale: u32) -> (i32, Completion) {
    let mut out = std::ptr::dangling_mut::<LmscCompletion>();
    let code = unsafe { lmsc_complete_grid(e.0, g.as_ptr(), g.len(), scale, &mut out) };
    (code, Completion(out))
}

#[test]
fn real_scan_through_the_c_api_equals_the_rust_engine() {
    let scan = common::scan("000000");
    let data = common::padded_cloud(&scan);
    let e = open(&common::models(), 0b1100);
    let mut mask = 0;
    assert_eq!(unsafe { lmsc_engine_scales(e.0, &mut mask) }, LMSC_OK);
    assert_eq!(mask, 0b1100);
    let mut dims = [0u32; 3];
    assert_eq!(
        unsafe { lmsc_engine_grid_dims(e.0, dims.as_mut_ptr()) },
        LMSC_OK
    );
    assert_eq!(dims, [256, 256, 32]);
    // Warmed up first, so the comparisons below also check that the warm-up leaves no trace.
    let mut warm_ms = -1.0f64;
    assert_eq!(
        unsafe { lmsc_engine_warm_up(e.0, &mut warm_ms) },
        LMSC_OK,
        "{}",
        last_error()
    );
    assert!(
        warm_ms > 0.0 && warm_ms.is_finite(),
        "warm-up took {warm_ms} ms"
    );
    assert_eq!(unsafe { lmsc_engine_warm_up(e.0, null_mut()) }, LMSC_OK);

    let opts = EngineOptions {
        threads: Some(2),
        scales: Some(vec![Scale::S1_4, Scale::S1_8]),
        ..EngineOptions::default()
    };
    let rust = Engine::open_with(common::models(), &opts).unwrap();
    let input = voxelize(&scan, None, GridDims::SEMANTIC_KITTI).unwrap();
    let cloud = Cloud::padded();
    for (factor, scale) in [(8u32, Scale::S1_8), (4, Scale::S1_4)] {
        let want = rust
            .complete_one(
                ArrayView3::from_shape(rust.grid().shape(), &input.grid).unwrap(),
                scale,
                Want::LABELS,
            )
            .unwrap();
        let want: Vec<u8> = want.labels.iter().copied().collect();
        assert!(
            want.iter().filter(|&&c| c != 0).count() > 100,
            "{scale}: too few labels to compare"
        );

        let (code, c) = points(&e, &cloud.msg(&data), null(), factor);
        assert_eq!(code, LMSC_OK, "{}", last_error());
        assert_eq!(
            c.labels(),
            &want[..],
            "{scale}: C API labels differ from the Rust engine's"
        );
        let g = c.get();
        assert_eq!(g.scale, factor);
        let d = 256 / factor;
        assert_eq!(g.dims, [d, d, 32 / factor]);
        assert!((g.voxel_size - 0.2 * factor as f32).abs() < 1e-6);
        assert_eq!(g.origin, [0.0, -25.6, -2.0]);
        assert_eq!((g.points_in, g.points_kept), (scan.len(), input.stats.kept));
        // One centre per non-empty voxel, at its centre, with its class.
        let occupied: Vec<(usize, u8)> = want
            .iter()
            .copied()
            .enumerate()
            .filter(|&(_, c)| c != 0)
            .collect();
        assert_eq!(c.centres().len(), occupied.len());
        let (dy, dz) = (d as usize, (32 / factor) as usize);
        for (centre, &(n, class)) in c.centres().iter().zip(&occupied) {
            assert_eq!(centre.class_id, class);
            let idx = [n / (dy * dz), (n / dz) % dy, n % dz];
            for (axis, v) in [centre.x, centre.y, centre.z].into_iter().enumerate() {
                let at = (v - g.origin[axis]) / g.voxel_size - 0.5;
                assert!(
                    (at - idx[axis] as f32).abs() < 1e-3,
                    "{centre:?} is not voxel {idx:?}"
                );
            }
        }
        // The grid entry point gives the same labels.
        let (code, cg) = grid(&e, &input.grid, factor);
        assert_eq!(code, LMSC_OK, "{}", last_error());
        assert_eq!(cg.labels(), &want[..]);
        assert_eq!((cg.get().points_in, cg.get().points_kept), (0, 0));
    }

    // The class table is the model's.
    let info = rust.info(Scale::S1_8).unwrap();
    let mut n = 0;
    assert_eq!(unsafe { lmsc_engine_num_classes(e.0, &mut n) }, LMSC_OK);
    assert_eq!(n as usize, info.num_classes);
    for c in 0..n {
        let mut class = LmscClass {
            name: null(),
            color: [0; 3],
            semantic_kitti_id: 0,
        };
        assert_eq!(unsafe { lmsc_engine_class(e.0, c, &mut class) }, LMSC_OK);
        let name = unsafe { CStr::from_ptr(class.name) }.to_str().unwrap();
        assert_eq!(name, info.class_names[c as usize]);
        assert_eq!(class.color, info.class_colors[c as usize]);
        assert_eq!(
            class.semantic_kitti_id,
            info.inverse_learning_map[c as usize]
        );
    }

    // A pose moves the input; the centres come back in the sensor frame.
    let pose: [f64; 16] = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0.4, 0., 0., 0., 1.,
    ];
    let (code, posed) = points(&e, &cloud.msg(&data), pose.as_ptr(), 8);
    assert_eq!(code, LMSC_OK, "{}", last_error());
    let (_, plain) = points(&e, &cloud.msg(&data), null(), 8);
    assert_ne!(posed.labels(), plain.labels());
    let c0 = posed.centres()[0];
    let frac = ((c0.z + 0.4 + 2.0) / 1.6) - 0.5;
    assert!(
        (frac - frac.round()).abs() < 1e-3,
        "{c0:?} not mapped back to the sensor frame"
    );
}

#[test]
fn one_engine_serves_several_threads() {
    let e = open(&common::contract(), 0);
    let grids: Vec<Vec<u8>> = (0..4u32)
        .map(|s| {
            (0..16 * 16 * 8u32)
                .map(|i| ((i.wrapping_mul(2654435761) ^ s.wrapping_mul(97)) % 11 == 0) as u8)
                .collect()
        })
        .collect();
    let serial: Vec<Vec<u8>> = grids
        .iter()
        .map(|g| {
            let (code, c) = grid(&e, g, 1);
            assert_eq!(code, LMSC_OK, "{}", last_error());
            c.labels().to_vec()
        })
        .collect();
    std::thread::scope(|s| {
        for _ in 0..3 {
            s.spawn(|| {
                for (g, want) in grids.iter().zip(&serial) {
                    let (code, c) = grid(&e, g, 1);
                    assert_eq!(code, LMSC_OK, "{}", last_error());
                    assert_eq!(c.labels(), &want[..]);
                }
                // Errors stay on their own thread.
                let (code, _) = grid(&e, &grids[0][1..], 1);
                assert_eq!(code, LMSC_ERROR_INVALID_ARGUMENT);
                assert!(last_error().contains("occupancy holds 2047 bytes"));
            });
        }
    });
}

#[test]
fn hostile_calls_give_a_code_and_a_message() {
    let e = open(&common::contract(), 0);
    let mut out = null_mut();
    let dir = CString::new(common::contract().to_str().unwrap()).unwrap();

    // Opening.
    fails(
        unsafe { lmsc_engine_open(null(), null(), &mut out) },
        LMSC_ERROR_NULL_ARGUMENT,
        "models_dir",
    );
    assert!(out.is_null());
    fails(
        unsafe { lmsc_engine_open(dir.as_ptr(), null(), null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT,
        "out",
    );
    let junk = tempfile::tempdir().unwrap();
    std::fs::write(junk.path().join("notes.txt"), "not a model").unwrap();
    let junk_dir = CString::new(junk.path().to_str().unwrap()).unwrap();
    fails(
        unsafe { lmsc_engine_open(junk_dir.as_ptr(), null(), &mut out) },
        LMSC_ERROR_OPEN,
        "cannot open",
    );
    assert!(out.is_null());
    std::fs::write(junk.path().join("lmsc_1_1.onnx"), b"\x08\x07garbage").unwrap();
    fails(
        unsafe { lmsc_engine_open(junk_dir.as_ptr(), null(), &mut out) },
        LMSC_ERROR_OPEN,
        "lmsc_1_1.onnx",
    );
    let missing = CString::new("/nonexistent/lmsc-models").unwrap();
    fails(
        unsafe { lmsc_engine_open(missing.as_ptr(), null(), &mut out) },
        LMSC_ERROR_OPEN,
        "lmsc-models",
    );
    let not_utf8 = [0xffu8, 0xfe, 0];
    fails(
        unsafe { lmsc_engine_open(not_utf8.as_ptr() as *const c_char, null(), &mut out) },
        LMSC_ERROR_INVALID_ARGUMENT,
        "UTF-8",
    );
    let mut o = lmsc_engine_options_default();
    o.struct_size = 8;
    fails(
        unsafe { lmsc_engine_open(dir.as_ptr(), &o, &mut out) },
        LMSC_ERROR_INVALID_ARGUMENT,
        "struct_size",
    );
    let mut o = lmsc_engine_options_default();
    o.kernels = 9;
    fails(
        unsafe { lmsc_engine_open(dir.as_ptr(), &o, &mut out) },
        LMSC_ERROR_INVALID_ARGUMENT,
        "kernels 9",
    );
    let mut o = lmsc_engine_options_default();
    o.scales_mask = 0x30;
    fails(
        unsafe { lmsc_engine_open(dir.as_ptr(), &o, &mut out) },
        LMSC_ERROR_INVALID_ARGUMENT,
        "scales_mask",
    );
    let mut o = lmsc_engine_options_default();
    assert_eq!(o.observed, 1, "the observed-voxel rule is on by default");
    o.observed = 2;
    fails(
        unsafe { lmsc_engine_open(dir.as_ptr(), &o, &mut out) },
        LMSC_ERROR_INVALID_ARGUMENT,
        "observed 2",
    );
    assert!(out.is_null());

    // Queries.
    let mut v = 0u32;
    fails(
        unsafe { lmsc_engine_warm_up(null(), null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT,
        "engine",
    );
    fails(
        unsafe { lmsc_engine_scales(null(), &mut v) },
        LMSC_ERROR_NULL_ARGUMENT,
        "engine",
    );
    fails(
        unsafe { lmsc_engine_scales(e.0, null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT,
        "out_mask",
    );
    fails(
        unsafe { lmsc_engine_grid_dims(e.0, null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT,
        "out_dims",
    );
    fails(
        unsafe { lmsc_engine_num_classes(null(), &mut v) },
        LMSC_ERROR_NULL_ARGUMENT,
        "engine",
    );
    let mut class = LmscClass {
        name: null(),
        color: [0; 3],
        semantic_kitti_id: 0,
    };
    fails(
        unsafe { lmsc_engine_class(e.0, 20, &mut class) },
        LMSC_ERROR_INVALID_ARGUMENT,
        "class 20",
    );
    fails(
        unsafe { lmsc_engine_class(e.0, 0, null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT,
        "out",
    );

    // Grids.
    let g = vec![0u8; 16 * 16 * 8];
    let check = |(code, c): (i32, Completion), want: i32, needle: &str| {
        fails(code, want, needle);
        assert!(c.0.is_null(), "*out must be NULL after a failure");
    };
    check(
        grid(&e, &g[..100], 1),
        LMSC_ERROR_INVALID_ARGUMENT,
        "occupancy holds 100 bytes",
    );
    check(grid(&e, &g, 3), LMSC_ERROR_INVALID_ARGUMENT, "scale 3");
    let mut two = g.clone();
    two[5] = 2;
    check(grid(&e, &two, 1), LMSC_ERROR_INVALID_ARGUMENT, "0 or 1");
    let mut out_c = std::ptr::dangling_mut::<LmscCompletion>();
    fails(
        unsafe { lmsc_complete_grid(e.0, null(), 2048, 1, &mut out_c) },
        LMSC_ERROR_NULL_ARGUMENT,
        "occupancy",
    );
    assert!(out_c.is_null());
    fails(
        unsafe { lmsc_complete_grid(null(), g.as_ptr(), 2048, 1, &mut out_c) },
        LMSC_ERROR_NULL_ARGUMENT,
        "engine",
    );
    fails(
        unsafe { lmsc_complete_grid(e.0, g.as_ptr(), 2048, 1, null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT,
        "out",
    );
    let one = open(&common::contract(), 0b1000);
    check(grid(&one, &g, 1), LMSC_ERROR_INVALID_ARGUMENT, "not loaded");

    // Point clouds that lie about themselves.
    let scan = common::scan("000005");
    let data = common::padded_cloud(&scan[..1000]);
    let cloud = Cloud::padded();
    let ok = cloud.msg(&data);
    let (code, c) = points(&e, &ok, null(), 2);
    assert_eq!(code, LMSC_OK, "{}", last_error());
    assert_eq!(c.get().points_in, 1000);
    let lie_with = |f: &dyn Fn(&mut LmscPointCloud2), code: i32, needle: &str| {
        let mut m = ok;
        f(&mut m);
        check(points(&e, &m, null(), 2), code, needle);
    };
    let lie = |f: &dyn Fn(&mut LmscPointCloud2), needle: &str| {
        lie_with(f, LMSC_ERROR_INVALID_ARGUMENT, needle)
    };
    lie(&|m| m.row_step -= 1, "row_step");
    lie(&|m| m.data_len -= 1, "data is");
    lie(&|m| m.width += 1, "row_step");
    lie(&|m| m.height = 2, "declares");
    lie(&|m| m.point_step = 20, "\"ring\"");
    lie(&|m| m.point_step = 18, "\"intensity\"");
    lie(&|m| m.num_fields = 2, "no field \"z\"");
    lie_with(
        &|m| m.data = null(),
        LMSC_ERROR_NULL_ARGUMENT,
        "cloud->data",
    );
    lie_with(
        &|m| m.fields = null(),
        LMSC_ERROR_NULL_ARGUMENT,
        "cloud->fields",
    );
    lie(&|m| m.num_fields = 1 << 40, "num_fields");
    let mut bad = Cloud::padded();
    bad.fields[3].name = null();
    let m = bad.msg(&data);
    check(
        points(&e, &m, null(), 2),
        LMSC_ERROR_NULL_ARGUMENT,
        "fields[3].name",
    );
    let mut bad = Cloud::padded();
    bad.fields[1].datatype = LMSC_INT16;
    check(
        points(&e, &bad.msg(&data), null(), 2),
        LMSC_ERROR_INVALID_ARGUMENT,
        "\"y\"",
    );
    let mut bad = Cloud::padded();
    bad.fields[4].datatype = 0;
    check(
        points(&e, &bad.msg(&data), null(), 2),
        LMSC_ERROR_INVALID_ARGUMENT,
        "\"ring\"",
    );
    drop(bad.names);
    check(
        points(&e, &ok, null(), 0),
        LMSC_ERROR_INVALID_ARGUMENT,
        "scale 0",
    );
    let skew: [f64; 16] = [
        2., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];
    check(
        points(&e, &ok, skew.as_ptr(), 2),
        LMSC_ERROR_INVALID_ARGUMENT,
        "orthonormal",
    );
    let nan: [f64; 16] = [f64::NAN; 16];
    check(
        points(&e, &ok, nan.as_ptr(), 2),
        LMSC_ERROR_INVALID_ARGUMENT,
        "non-finite",
    );
    let mut out_c = std::ptr::dangling_mut::<LmscCompletion>();
    fails(
        unsafe { lmsc_complete_points(e.0, null(), null(), 2, &mut out_c) },
        LMSC_ERROR_NULL_ARGUMENT,
        "cloud",
    );
    assert!(out_c.is_null());
    fails(
        unsafe { lmsc_complete_points(null(), &ok, null(), 2, &mut out_c) },
        LMSC_ERROR_NULL_ARGUMENT,
        "engine",
    );
    fails(
        unsafe { lmsc_complete_points(e.0, &ok, null(), 2, null_mut()) },
        LMSC_ERROR_NULL_ARGUMENT,
        "out",
    );
    // An empty cloud is a valid (empty) scene.
    let mut empty = ok;
    (empty.data, empty.data_len, empty.width, empty.row_step) = (null(), 0, 0, 0);
    let (code, c) = points(&e, &empty, null(), 2);
    assert_eq!(code, LMSC_OK, "{}", last_error());
    assert_eq!(c.get().points_in, 0);

    // Freeing NULL is a no-op.
    unsafe {
        lmsc_engine_free(null_mut());
        lmsc_completion_free(null_mut());
    }
}

/// `LmscEngineOptions::gate` reaches the engine: at 1:1 the C labels under `LMSC_GATE_OFF` / `_ON`
/// equal the Rust engine's under `Gate::Off` / `On`, which differ on this frame (so an option that
/// was ignored would fail one of the two).
#[test]
fn the_gate_option_selects_the_gated_1_1_head() {
    let scan = common::scan("000000");
    let input = voxelize(&scan, None, GridDims::SEMANTIC_KITTI).unwrap();
    let rust = |gate| {
        let opts = EngineOptions {
            threads: Some(2),
            scales: Some(vec![Scale::S1_1]),
            kernels: Kernels::Native,
            gate,
            ..EngineOptions::default()
        };
        let e = Engine::open_with(common::models(), &opts).unwrap();
        let grid = ArrayView3::from_shape(e.grid().shape(), &input.grid).unwrap();
        let c = e.complete_one(grid, Scale::S1_1, Want::LABELS).unwrap();
        // The stages the bench prints: each ran, and only the gated head built a gate.
        let t = e
            .last_stages(Scale::S1_1)
            .expect("a native 1:1 call has stage times");
        assert!(
            !t.trunk.is_zero() && !t.coarse.is_zero() && !t.head.is_zero(),
            "{t:?}"
        );
        assert_eq!(t.gate.is_zero(), gate == Gate::Off, "{gate:?}: {t:?}");
        c.labels.iter().copied().collect::<Vec<u8>>()
    };
    let (off, on) = (rust(Gate::Off), rust(Gate::On));
    assert_ne!(
        off, on,
        "the gated and exact 1:1 labels agree on this frame: pick a frame where they do not"
    );
    let dir = CString::new(common::models().to_str().unwrap()).unwrap();
    for (gate, want) in [(LMSC_GATE_OFF, &off), (LMSC_GATE_ON, &on)] {
        let mut opts = lmsc_engine_options_default();
        opts.scales_mask = 1;
        opts.threads = 2;
        opts.kernels = LMSC_KERNELS_NATIVE;
        opts.gate = gate;
        let mut raw = null_mut();
        let code = unsafe { lmsc_engine_open(dir.as_ptr(), &opts, &mut raw) };
        assert_eq!(code, LMSC_OK, "{}", last_error());
        let e = Engine_(raw);
        let (code, c) = grid(&e, &input.grid, 1);
        assert_eq!(code, LMSC_OK, "{}", last_error());
        assert!(
            c.labels() == &want[..],
            "gate {gate}: C labels differ from the Rust engine's"
        );
    }
}

#[path = "../../runtime/tests/common/graph_meta.rs"]
mod graph_meta;

/// Points for a graph trained on another voxel geometry: an invalid-argument error saying so.
#[test]
fn points_for_a_graph_of_another_geometry_are_refused() {
    let model = std::fs::read(common::contract().join("lmsc_1_8.onnx")).unwrap();
    let model = graph_meta::with_key(&model, "lmsc.grid_origin", Some("[0.0, -12.8, -2.0]"));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lmsc_1_8.onnx");
    std::fs::write(&path, model).unwrap();
    // An edited graph has no recorded digest: opened under verify=warn.
    let c_path = CString::new(path.to_str().unwrap()).unwrap();
    let mut opts = lmsc_engine_options_default();
    opts.verify = LMSC_VERIFY_WARN;
    let mut raw = null_mut();
    let code = unsafe { lmsc_engine_open(c_path.as_ptr(), &opts, &mut raw) };
    assert_eq!(code, LMSC_OK, "{}", last_error());
    let e = Engine_(raw);
    let scan = common::scan("000000");
    let data = common::padded_cloud(&scan[..100]);
    let cloud = Cloud::padded();
    let (code, c) = points(&e, &cloud.msg(&data), null(), 8);
    fails(code, LMSC_ERROR_INVALID_ARGUMENT, "-12.8");
    assert!(c.0.is_null());
    let (code, _) = grid(&e, &[0u8; 2048], 8);
    assert_eq!(code, LMSC_OK, "{}", last_error());
}
