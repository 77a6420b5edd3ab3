//! C API of the LMSC runtime, for robot software in C and C++ (ROS 2 nodes and the like).
//!
//! Every function returns an `LMSC_*` status code (0 = success) and on failure leaves a message for
//! [`lmsc_last_error`]. No Rust panic crosses the boundary (each body runs under `catch_unwind`), every
//! pointer argument is checked for null, and inputs arrive as plain integers (never as C enums, whose
//! out-of-range values would be undefined behaviour on the Rust side).
//!
//! Thread safety: one `LmscEngine` may be used by several threads at once; `lmsc_complete_*` take it as
//! `const`, and calls on the same scale beyond `sessions_per_graph` wait for a free session.
//! `lmsc_engine_free` must not race with other calls on the same engine. Completions are independent
//! objects, freed with `lmsc_completion_free` on any thread. Error messages are per thread.
//!
//! The work itself is [`lmsc_runtime::embed`]: a C++ caller gets the same bytes as a Rust one.

use anyhow::{anyhow, Context, Result};
use lmsc_runtime::embed::{check_point_input, complete_grid, SceneCompletion};
use lmsc_runtime::engine::{Engine, EngineOptions, Kernels};
use lmsc_runtime::formats::pointcloud2::{voxelize_cloud, PointCloud2, PointField};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::voxelize::SensorPose;
use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

// The 2D occupancy grid of a completion (`lmsc_occupancy_grid`), apart from the engine's calls.
mod occupancy;
pub use occupancy::*;

/// Version of this library (also returned by `lmsc_version`).
pub const LMSC_VERSION_MAJOR: u32 = 0;
pub const LMSC_VERSION_MINOR: u32 = 1;
pub const LMSC_VERSION_PATCH: u32 = 0;
/// Bumped whenever a struct layout or a function signature in this header changes incompatibly;
/// compare with `lmsc_abi_version()` at start-up to catch a header/library mismatch.
pub const LMSC_ABI_VERSION: u32 = 2;

/// Success.
pub const LMSC_OK: i32 = 0;
/// A required pointer argument was NULL.
pub const LMSC_ERROR_NULL_ARGUMENT: i32 = 1;
/// An argument is wrong: an unknown scale, a grid of the wrong size, a malformed point-cloud layout, a
/// pose that is not rigid, a string that is not UTF-8, an options struct of another ABI.
pub const LMSC_ERROR_INVALID_ARGUMENT: i32 = 2;
/// The models directory (or `.onnx` file) could not be opened as LMSC graphs.
pub const LMSC_ERROR_OPEN: i32 = 3;
/// Inference failed (ONNX Runtime or the graph).
pub const LMSC_ERROR_INFERENCE: i32 = 4;
/// A bug inside the library was caught before it could cross into the caller.
pub const LMSC_ERROR_INTERNAL: i32 = 5;

/// `LmscEngineOptions::kernels`: the native kernels around an ONNX Runtime trunk (the default).
pub const LMSC_KERNELS_NATIVE: u32 = 0;
/// `LmscEngineOptions::kernels`: ONNX Runtime runs the whole graph.
pub const LMSC_KERNELS_ONNX: u32 = 1;
/// `LmscEngineOptions::kernels`: native kernels with an int8 trunk (labels may differ where two classes
/// are nearly tied).
pub const LMSC_KERNELS_NATIVE_INT8: u32 = 2;
/// `LmscEngineOptions::kernels`: per scale, the int8 trunk where `lmsc-runtime bench --tune` measured it
/// faster on this CPU (`tuning.json` in the models directory), else the float native path.
pub const LMSC_KERNELS_AUTO: u32 = 3;

/// `sensor_msgs/PointField` datatypes, for `LmscPointField::datatype`.
pub const LMSC_INT8: u8 = 1;
pub const LMSC_UINT8: u8 = 2;
pub const LMSC_INT16: u8 = 3;
pub const LMSC_UINT16: u8 = 4;
pub const LMSC_INT32: u8 = 5;
pub const LMSC_UINT32: u8 = 6;
pub const LMSC_FLOAT32: u8 = 7;
pub const LMSC_FLOAT64: u8 = 8;

/// An open set of LMSC graphs (opaque).
pub struct LmscEngine {
    engine: Engine,
    classes: Vec<(CString, [u8; 3], u16)>,
}

/// How to open an engine. Start from `lmsc_engine_options_default()` and change what you need.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscEngineOptions {
    /// `sizeof(LmscEngineOptions)`, set by `lmsc_engine_options_default`; guards against a header of
    /// another ABI version.
    pub struct_size: u32,
    /// Intra-op threads per session; 0 lets ONNX Runtime choose (one per physical core).
    pub threads: u32,
    /// Sessions per graph: how many calls on the same scale may run at once; 0 means 1.
    pub sessions_per_graph: u32,
    /// One of `LMSC_KERNELS_*`.
    pub kernels: u32,
    /// Scales to load, as a bit mask (bit 0: 1:1, bit 1: 1:2, bit 2: 1:4, bit 3: 1:8); 0 loads all.
    pub scales_mask: u32,
    /// 1 (the default): the observed-voxel rule, no voxel the scan hit is labelled empty (the ground
    /// truth labels every such voxel; README, "Observed voxels"). 0: the graph's own arg-max.
    pub observed: u32,
    /// Path of `libonnxruntime.so`; NULL searches (`ORT_DYLIB_PATH`, then the usual places).
    pub ort_library: *const c_char,
}

/// One `sensor_msgs/PointField`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscPointField {
    /// NUL-terminated UTF-8 name ("x", "y", "z", "intensity", ...).
    pub name: *const c_char,
    pub offset: u32,
    /// One of `LMSC_INT8` .. `LMSC_FLOAT64`.
    pub datatype: u8,
    pub count: u32,
}

/// A `sensor_msgs/PointCloud2` message, borrowed: fill it from the message without copying `data`.
/// x, y and z must be float32 or float64; other fields are skipped.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscPointCloud2 {
    pub fields: *const LmscPointField,
    pub num_fields: size_t,
    pub point_step: u32,
    pub row_step: u32,
    pub width: u32,
    pub height: u32,
    /// Non-zero: multi-byte values are big-endian.
    pub is_bigendian: u8,
    /// The publisher's claim; NaN points are dropped either way.
    pub is_dense: u8,
    pub data: *const u8,
    /// Bytes at `data`; must equal `row_step * height`.
    pub data_len: size_t,
}

#[allow(non_camel_case_types)]
type size_t = usize;

/// A non-empty output voxel: its centre (metres) and class.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LmscVoxelCentre {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    /// Training class, 1 .. num_classes - 1 (see `lmsc_engine_class`).
    pub class_id: u8,
}

/// One entry of the class table.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscClass {
    /// NUL-terminated name, owned by the engine (valid until `lmsc_engine_free`).
    pub name: *const c_char,
    /// Display colour, RGB.
    pub color: [u8; 3],
    /// The SemanticKITTI label id written to `.label` files for this class.
    pub semantic_kitti_id: u16,
}

/// A completed scene at one scale. Owned by the library: free with `lmsc_completion_free`.
#[repr(C)]
#[derive(Debug)]
pub struct LmscCompletion {
    /// Scale factor: 1, 2, 4 or 8.
    pub scale: u32,
    /// Output grid, voxels along x, y, z.
    pub dims: [u32; 3],
    /// Edge of one output voxel, metres.
    pub voxel_size: f32,
    /// Grid-frame position of the grid's minimum corner, metres.
    pub origin: [f32; 3],
    /// `dims[0] * dims[1] * dims[2]` classes (0 = empty), index `(x * dims[1] + y) * dims[2] + z`.
    pub labels: *const u8,
    pub num_labels: size_t,
    /// The non-empty voxels' centres, in label order; in the sensor frame when a pose was given, else in
    /// the grid frame (which then is the sensor frame).
    pub centres: *const LmscVoxelCentre,
    pub num_centres: size_t,
    /// Points in the input cloud (0 for a grid input).
    pub points_in: size_t,
    /// Points that passed the filters and landed in the grid.
    pub points_kept: size_t,
}

/// The allocation behind an `LmscCompletion*`: the public part first, so the pointers are the same.
#[repr(C)]
struct OwnedCompletion {
    public: LmscCompletion,
    labels: Vec<u8>,
    centres: Vec<LmscVoxelCentre>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

/// A failed call: its status code and why.
struct Failure(i32, anyhow::Error);

trait Code<T> {
    fn code(self, code: i32) -> Result<T, Failure>;
}

impl<T> Code<T> for Result<T> {
    fn code(self, code: i32) -> Result<T, Failure> {
        self.map_err(|e| Failure(code, e))
    }
}

fn set_error(msg: String) {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// Runs a body, turning its error or panic into a status code and a message.
fn guard(f: impl FnOnce() -> Result<(), Failure>) -> i32 {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => LMSC_OK,
        Ok(Err(Failure(code, e))) => {
            set_error(format!("{e:#}"));
            code
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_error(format!(
                "internal error (a bug in lmsc, please report it): {what}"
            ));
            LMSC_ERROR_INTERNAL
        }
    }
}

fn null(name: &str) -> Failure {
    Failure(
        LMSC_ERROR_NULL_ARGUMENT,
        anyhow!("{name} is NULL; it must point to valid memory"),
    )
}

/// `&*p`, or a null-argument failure naming `name`.
///
/// # Safety
/// `p` is null or points to a valid, aligned `T` for the returned lifetime.
unsafe fn deref<'a, T>(p: *const T, name: &str) -> Result<&'a T, Failure> {
    if p.is_null() {
        return Err(null(name));
    }
    if !p.is_aligned() {
        return Err(Failure(
            LMSC_ERROR_INVALID_ARGUMENT,
            anyhow!("{name} is not aligned for its type"),
        ));
    }
    Ok(unsafe { &*p })
}

/// A UTF-8 string argument.
///
/// # Safety
/// `p` is null or a NUL-terminated string.
unsafe fn text<'a>(p: *const c_char, name: &str) -> Result<&'a str, Failure> {
    if p.is_null() {
        return Err(null(name));
    }
    unsafe { CStr::from_ptr(p) }.to_str().map_err(|e| {
        Failure(
            LMSC_ERROR_INVALID_ARGUMENT,
            anyhow!("{name} is not UTF-8: {e}"),
        )
    })
}

/// A byte slice argument; NULL is accepted only with length 0.
///
/// # Safety
/// `p` is null or points to `len` readable bytes.
unsafe fn bytes<'a>(p: *const u8, len: usize, name: &str) -> Result<&'a [u8], Failure> {
    if p.is_null() {
        if len == 0 {
            return Ok(&[]);
        }
        return Err(null(name));
    }
    if len > isize::MAX as usize {
        return Err(Failure(
            LMSC_ERROR_INVALID_ARGUMENT,
            anyhow!("{name}: length {len} is larger than any buffer can be"),
        ));
    }
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

fn scale_of(factor: u32) -> Result<Scale, Failure> {
    match factor {
        1 => Ok(Scale::S1_1),
        2 => Ok(Scale::S1_2),
        4 => Ok(Scale::S1_4),
        8 => Ok(Scale::S1_8),
        f => Err(Failure(
            LMSC_ERROR_INVALID_ARGUMENT,
            anyhow!("scale {f}: expected 1, 2, 4 or 8 (1:1 .. 1:8)"),
        )),
    }
}

/// The ABI version this library was built with (compare with `LMSC_ABI_VERSION`).
#[no_mangle]
pub extern "C" fn lmsc_abi_version() -> u32 {
    LMSC_ABI_VERSION
}

/// The library version as "MAJOR.MINOR.PATCH" (static storage).
#[no_mangle]
pub extern "C" fn lmsc_version() -> *const c_char {
    static VERSION: &CStr = c"0.1.0";
    VERSION.as_ptr()
}

/// The message of the last failed call on this thread ("" if none failed yet). Valid until the next
/// failing call on the same thread; copy it to keep it.
#[no_mangle]
pub extern "C" fn lmsc_last_error() -> *const c_char {
    LAST_ERROR
        .try_with(|e| e.borrow().as_ptr())
        .unwrap_or(c"(the thread is exiting)".as_ptr())
}

/// Default options: ONNX Runtime's threads, one session per graph, native kernels, every scale, the
/// observed-voxel rule on.
#[no_mangle]
pub extern "C" fn lmsc_engine_options_default() -> LmscEngineOptions {
    LmscEngineOptions {
        struct_size: std::mem::size_of::<LmscEngineOptions>() as u32,
        threads: 0,
        sessions_per_graph: 1,
        kernels: LMSC_KERNELS_NATIVE,
        scales_mask: 0,
        observed: 1,
        ort_library: std::ptr::null(),
    }
}

fn engine_options(o: &LmscEngineOptions) -> Result<EngineOptions, Failure> {
    let bad = |e: anyhow::Error| Failure(LMSC_ERROR_INVALID_ARGUMENT, e);
    if o.struct_size as usize != std::mem::size_of::<LmscEngineOptions>() {
        return Err(bad(anyhow!(
            "options.struct_size is {} but this library's LmscEngineOptions is {} bytes: start from \
             lmsc_engine_options_default() and build against the header of the library you link",
            o.struct_size,
            std::mem::size_of::<LmscEngineOptions>()
        )));
    }
    let kernels = match o.kernels {
        LMSC_KERNELS_NATIVE => Kernels::Native,
        LMSC_KERNELS_ONNX => Kernels::Onnx,
        LMSC_KERNELS_NATIVE_INT8 => Kernels::NativeInt8,
        LMSC_KERNELS_AUTO => Kernels::Auto,
        k => {
            return Err(bad(anyhow!(
            "options.kernels {k}: expected LMSC_KERNELS_NATIVE (0), _ONNX (1), _NATIVE_INT8 (2) or _AUTO (3)"
        )))
        }
    };
    if o.scales_mask & !0xF != 0 {
        return Err(bad(anyhow!(
            "options.scales_mask {:#x}: only bits 0..3 (1:1, 1:2, 1:4, 1:8) exist",
            o.scales_mask
        )));
    }
    let observed = match o.observed {
        0 => false,
        1 => true,
        v => {
            return Err(bad(anyhow!(
                "options.observed {v}: expected 0 (off) or 1 (on)"
            )))
        }
    };
    let scales = (o.scales_mask != 0).then(|| {
        Scale::ALL
            .iter()
            .enumerate()
            .filter(|(i, _)| o.scales_mask & (1 << i) != 0)
            .map(|(_, &s)| s)
            .collect()
    });
    let ort_library = if o.ort_library.is_null() {
        None
    } else {
        Some(PathBuf::from(unsafe {
            text(o.ort_library, "options.ort_library")
        }?))
    };
    Ok(EngineOptions {
        ort_library,
        threads: (o.threads != 0).then_some(o.threads as usize),
        sessions_per_graph: o.sessions_per_graph.max(1) as usize,
        scales,
        kernels,
        observed,
        ..EngineOptions::default()
    })
}

/// Opens a models directory (`manifest.json` and `lmsc_1_*.onnx`) or a single `.onnx` graph.
/// `options` may be NULL (the defaults). On success `*out` holds the engine; free it with
/// `lmsc_engine_free`. On failure `*out` is set to NULL.
///
/// # Safety
/// `models_dir` is a NUL-terminated string; `options` is NULL or points to an `LmscEngineOptions`;
/// `out` points to writable storage for a pointer.
#[no_mangle]
pub unsafe extern "C" fn lmsc_engine_open(
    models_dir: *const c_char,
    options: *const LmscEngineOptions,
    out: *mut *mut LmscEngine,
) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        unsafe { out.write_unaligned(std::ptr::null_mut()) };
        let dir = unsafe { text(models_dir, "models_dir") }?;
        let opts = if options.is_null() {
            EngineOptions::default()
        } else {
            engine_options(unsafe { deref(options, "options") }?)?
        };
        let engine = Engine::open_with(dir, &opts)
            .with_context(|| format!("cannot open {dir:?} as LMSC models"))
            .code(LMSC_ERROR_OPEN)?;
        let classes = class_table(&engine).code(LMSC_ERROR_OPEN)?;
        let handle = Box::new(LmscEngine { engine, classes });
        unsafe { out.write_unaligned(Box::into_raw(handle)) };
        Ok(())
    })
}

fn class_table(engine: &Engine) -> Result<Vec<(CString, [u8; 3], u16)>> {
    let info = engine
        .graphs()
        .next()
        .context("the engine has no graph loaded")?;
    (0..info.num_classes)
        .map(|c| {
            let name = info.class_names.get(c).cloned().unwrap_or_default();
            let color = info.class_colors.get(c).copied().unwrap_or([0; 3]);
            let id = info.raw_id(c as u8)?;
            Ok((CString::new(name.replace('\0', " "))?, color, id))
        })
        .collect()
}

/// Frees an engine (NULL is ignored). No other call may be using it.
///
/// # Safety
/// `engine` is NULL or a pointer from `lmsc_engine_open` not yet freed.
#[no_mangle]
pub unsafe extern "C" fn lmsc_engine_free(engine: *mut LmscEngine) {
    if !engine.is_null() {
        // A panic in a destructor must not unwind into C either.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(engine) })));
    }
}

/// The scales this engine can complete, as a bit mask (bit 0: 1:1, bit 1: 1:2, bit 2: 1:4, bit 3: 1:8).
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `out_mask` points to a writable `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn lmsc_engine_scales(engine: *const LmscEngine, out_mask: *mut u32) -> i32 {
    guard(|| {
        let e = unsafe { deref(engine, "engine") }?;
        if out_mask.is_null() {
            return Err(null("out_mask"));
        }
        let mask = e
            .engine
            .scales()
            .iter()
            .map(|s| 1u32 << s.factor().trailing_zeros())
            .fold(0, |a, b| a | b);
        unsafe { out_mask.write_unaligned(mask) };
        Ok(())
    })
}

/// The input grid the engine expects (voxels along x, y, z; 256 x 256 x 32 for SemanticKITTI), for
/// `lmsc_complete_grid`.
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `out_dims` points to 3 writable `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn lmsc_engine_grid_dims(
    engine: *const LmscEngine,
    out_dims: *mut u32,
) -> i32 {
    guard(|| {
        let e = unsafe { deref(engine, "engine") }?;
        if out_dims.is_null() {
            return Err(null("out_dims"));
        }
        let g = e.engine.grid();
        for (i, v) in [g.x, g.y, g.z].into_iter().enumerate() {
            unsafe { out_dims.add(i).write_unaligned(v as u32) };
        }
        Ok(())
    })
}

/// Number of classes (including 0 = empty).
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `out_count` points to a writable `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn lmsc_engine_num_classes(
    engine: *const LmscEngine,
    out_count: *mut u32,
) -> i32 {
    guard(|| {
        let e = unsafe { deref(engine, "engine") }?;
        if out_count.is_null() {
            return Err(null("out_count"));
        }
        unsafe { out_count.write_unaligned(e.classes.len() as u32) };
        Ok(())
    })
}

/// Name, colour and SemanticKITTI id of class `class_id`.
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `out` points to a writable `LmscClass`.
#[no_mangle]
pub unsafe extern "C" fn lmsc_engine_class(
    engine: *const LmscEngine,
    class_id: u32,
    out: *mut LmscClass,
) -> i32 {
    guard(|| {
        let e = unsafe { deref(engine, "engine") }?;
        if out.is_null() {
            return Err(null("out"));
        }
        let (name, color, id) = e.classes.get(class_id as usize).ok_or_else(|| {
            Failure(
                LMSC_ERROR_INVALID_ARGUMENT,
                anyhow!(
                    "class {class_id}: the model has {} classes",
                    e.classes.len()
                ),
            )
        })?;
        unsafe {
            out.write_unaligned(LmscClass {
                name: name.as_ptr(),
                color: *color,
                semantic_kitti_id: *id,
            })
        };
        Ok(())
    })
}

/// Reads a borrowed PointCloud2 and calls `f` with it (the field list is copied, the data is not).
///
/// # Safety
/// As `lmsc_complete_points`.
unsafe fn with_cloud<T>(
    c: &LmscPointCloud2,
    f: impl FnOnce(&PointCloud2<'_>) -> Result<T, Failure>,
) -> Result<T, Failure> {
    let bad = |e: anyhow::Error| Failure(LMSC_ERROR_INVALID_ARGUMENT, e);
    if c.fields.is_null() && c.num_fields != 0 {
        return Err(null("cloud->fields"));
    }
    if !c.fields.is_aligned() {
        return Err(bad(anyhow!(
            "cloud->fields is not aligned for LmscPointField"
        )));
    }
    if c.num_fields > 4096 {
        return Err(bad(anyhow!(
            "cloud->num_fields is {}: no point has that many fields",
            c.num_fields
        )));
    }
    let raw: &[LmscPointField] = if c.num_fields == 0 {
        &[]
    } else {
        unsafe { std::slice::from_raw_parts(c.fields, c.num_fields) }
    };
    let mut fields = Vec::with_capacity(raw.len());
    for (i, rf) in raw.iter().enumerate() {
        let name = unsafe { text(rf.name, &format!("cloud->fields[{i}].name")) }?;
        fields.push(PointField {
            name,
            offset: rf.offset,
            datatype: rf.datatype,
            count: rf.count,
        });
    }
    let data = unsafe { bytes(c.data, c.data_len, "cloud->data") }?;
    f(&PointCloud2 {
        fields: &fields,
        point_step: c.point_step,
        row_step: c.row_step,
        width: c.width,
        height: c.height,
        is_bigendian: c.is_bigendian != 0,
        is_dense: c.is_dense != 0,
        data,
    })
}

/// Hands a completion to C.
fn publish(s: SceneCompletion, pose: Option<&SensorPose>, out: *mut *mut LmscCompletion) {
    let mut centres = Vec::with_capacity(s.occupied());
    s.for_each_centre(pose, |c| {
        centres.push(LmscVoxelCentre {
            x: c.xyz[0],
            y: c.xyz[1],
            z: c.xyz[2],
            class_id: c.class,
        })
    });
    let input = s.input.unwrap_or_default();
    let owned = Box::new(OwnedCompletion {
        public: LmscCompletion {
            scale: s.scale.factor() as u32,
            dims: [s.dims.x as u32, s.dims.y as u32, s.dims.z as u32],
            voxel_size: s.voxel_size,
            origin: s.origin,
            labels: s.labels.as_ptr(),
            num_labels: s.labels.len(),
            centres: centres.as_ptr(),
            num_centres: centres.len(),
            points_in: input.points,
            points_kept: input.kept,
        },
        labels: s.labels,
        centres,
    });
    // Moving the Vecs into the box kept their heap buffers, so the pointers above stay valid.
    unsafe { out.write_unaligned(Box::into_raw(owned).cast::<LmscCompletion>()) };
}

/// Checks that the engine has `scale` loaded: asking for another one is the caller's mistake.
fn loaded(e: &LmscEngine, scale: Scale) -> Result<(), Failure> {
    e.engine
        .info(scale)
        .map(|_| ())
        .code(LMSC_ERROR_INVALID_ARGUMENT)
}

/// Voxelizes a PointCloud2 (the SemanticKITTI filters: 2.5-70 m, the ego-car box, NaN points) and
/// completes it at `scale` (1, 2, 4 or 8). `sensor_to_grid` is NULL (the sensor is mounted like KITTI's
/// HDL-64E) or 16 doubles, a row-major rigid 4x4 transform from the sensor frame into the grid frame.
/// On success `*out` holds the completion (free with `lmsc_completion_free`); on failure NULL.
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `cloud` points to an `LmscPointCloud2` whose `fields` hold
/// `num_fields` entries with NUL-terminated names and whose `data` holds `data_len` readable bytes;
/// `sensor_to_grid` is NULL or points to 16 doubles; `out` points to writable storage for a pointer.
#[no_mangle]
pub unsafe extern "C" fn lmsc_complete_points(
    engine: *const LmscEngine,
    cloud: *const LmscPointCloud2,
    sensor_to_grid: *const f64,
    scale: u32,
    out: *mut *mut LmscCompletion,
) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        unsafe { out.write_unaligned(std::ptr::null_mut()) };
        let e = unsafe { deref(engine, "engine") }?;
        let c = unsafe { deref(cloud, "cloud") }?;
        let scale = scale_of(scale)?;
        let pose = if sensor_to_grid.is_null() {
            None
        } else {
            let mut m = [[0f64; 4]; 4];
            for (i, v) in m.iter_mut().flatten().enumerate() {
                *v = unsafe { sensor_to_grid.add(i).read_unaligned() };
            }
            Some(SensorPose::from_matrix(m).code(LMSC_ERROR_INVALID_ARGUMENT)?)
        };
        loaded(e, scale)?;
        check_point_input(&e.engine, scale).code(LMSC_ERROR_INVALID_ARGUMENT)?;
        let grid = e.engine.grid();
        let v = unsafe {
            with_cloud(c, |cloud| {
                voxelize_cloud(cloud, pose.as_ref(), grid).code(LMSC_ERROR_INVALID_ARGUMENT)
            })
        }?;
        // What is left to fail is the model run: the grid is valid by construction.
        let mut s = complete_grid(&e.engine, &v.grid, scale).code(LMSC_ERROR_INFERENCE)?;
        s.input = Some(v.stats);
        publish(s, pose.as_ref(), out);
        Ok(())
    })
}

/// Completes a 0/1 occupancy grid (`len` bytes, the engine's input dims, file layout
/// `(x * Y + y) * Z + z`) at `scale` (1, 2, 4 or 8). On success `*out` holds the completion.
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `occupancy` points to `len` readable bytes; `out` points to
/// writable storage for a pointer.
#[no_mangle]
pub unsafe extern "C" fn lmsc_complete_grid(
    engine: *const LmscEngine,
    occupancy: *const u8,
    len: size_t,
    scale: u32,
    out: *mut *mut LmscCompletion,
) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        unsafe { out.write_unaligned(std::ptr::null_mut()) };
        let e = unsafe { deref(engine, "engine") }?;
        if occupancy.is_null() {
            return Err(null("occupancy"));
        }
        let grid = unsafe { bytes(occupancy, len, "occupancy") }?;
        let scale = scale_of(scale)?;
        loaded(e, scale)?;
        let want = e.engine.grid();
        if grid.len() != want.len() {
            return Err(Failure(
                LMSC_ERROR_INVALID_ARGUMENT,
                anyhow!(
                    "occupancy holds {} bytes but the engine's grid {want} has {} voxels",
                    grid.len(),
                    want.len()
                ),
            ));
        }
        if let Some(bad) = grid.iter().fold(0u8, |m, &v| m.max(v)).checked_sub(2) {
            return Err(Failure(
                LMSC_ERROR_INVALID_ARGUMENT,
                anyhow!("occupancy values must be 0 or 1, found {}: pass one byte per voxel, not bit-packed", bad + 2),
            ));
        }
        let s = complete_grid(&e.engine, grid, scale).code(LMSC_ERROR_INFERENCE)?;
        publish(s, None, out);
        Ok(())
    })
}

/// Frees a completion (NULL is ignored).
///
/// # Safety
/// `completion` is NULL or a pointer from `lmsc_complete_*` not yet freed.
#[no_mangle]
pub unsafe extern "C" fn lmsc_completion_free(completion: *mut LmscCompletion) {
    if !completion.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(completion.cast::<OwnedCompletion>()) })
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_constants_match_the_crate() {
        let v = format!("{LMSC_VERSION_MAJOR}.{LMSC_VERSION_MINOR}.{LMSC_VERSION_PATCH}");
        assert_eq!(v, env!("CARGO_PKG_VERSION"));
        let s = unsafe { CStr::from_ptr(lmsc_version()) }.to_str().unwrap();
        assert_eq!(s, v);
        assert_eq!(lmsc_abi_version(), LMSC_ABI_VERSION);
    }

    #[test]
    fn panics_become_an_error_code_and_message() {
        let code = guard(|| panic!("boom {}", 7));
        assert_eq!(code, LMSC_ERROR_INTERNAL);
        let msg = unsafe { CStr::from_ptr(lmsc_last_error()) }
            .to_str()
            .unwrap();
        assert!(msg.contains("boom 7"), "{msg}");
    }

    #[test]
    fn datatype_constants_match_the_runtime() {
        use lmsc_runtime::formats::pointcloud2::datatype;
        assert_eq!(
            [
                LMSC_INT8,
                LMSC_UINT8,
                LMSC_INT16,
                LMSC_UINT16,
                LMSC_INT32,
                LMSC_UINT32,
                LMSC_FLOAT32,
                LMSC_FLOAT64
            ],
            [
                datatype::INT8,
                datatype::UINT8,
                datatype::INT16,
                datatype::UINT16,
                datatype::INT32,
                datatype::UINT32,
                datatype::FLOAT32,
                datatype::FLOAT64
            ]
        );
    }
}
