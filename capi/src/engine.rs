//! Opening an engine from C: its options struct, the engine handle and its class table.

use crate::args::{deref, text};
use crate::status::{at_open, at_run, guard, null, Failure};
use crate::{LMSC_ABI_VERSION, LMSC_VERIFY_STRICT, LMSC_VERIFY_WARN};
use crate::{LMSC_GATE_AUTO, LMSC_GATE_OFF, LMSC_GATE_ON};
use crate::{LMSC_KERNELS_AUTO, LMSC_KERNELS_NATIVE, LMSC_KERNELS_NATIVE_INT8, LMSC_KERNELS_ONNX};
use lmsc_runtime::engine::{Engine, EngineOptions, Gate, Kernels, Verify};
use lmsc_runtime::grid::Scale;
use std::ffi::{c_char, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

/// An open set of LMSC graphs (opaque).
pub struct LmscEngine {
    pub(crate) engine: Engine,
    pub(crate) classes: Vec<(CString, [u8; 3], u16)>,
}

/// How to open an engine. Start from `lmsc_engine_options_default()` and change what you need.
///
/// ABI 4 (48 bytes): `struct_size` and `abi_version` are read first, and only when both name a
/// layout this library knows is any other field read. ABI 3's 40-byte layout is still read (`gate`
/// then auto); the 32-byte layouts of ABI 1 and 2 (identical sizes, different fields) cannot be told
/// apart and are refused with a message (capi/README.md, "ABI versions").
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscEngineOptions {
    /// `sizeof(LmscEngineOptions)`, set by `lmsc_engine_options_default`.
    pub struct_size: u32,
    /// `LMSC_ABI_VERSION` of the header the caller built against, set by `lmsc_engine_options_default`;
    /// every later layout keeps these two fields first.
    pub abi_version: u32,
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
    /// `LMSC_VERIFY_STRICT` (the default): refuse a graph whose sha256 no `manifest.json` records (a
    /// lone `.onnx`, a manifest without digests); `LMSC_VERIFY_WARN` opens it. A recorded digest that
    /// does not match is refused under both.
    pub verify: u32,
    /// One of `LMSC_GATE_*`: whether the 1:1 head is computed only near what the coarse heads and the
    /// scan see (`LMSC_GATE_AUTO`, the default: where measured faster).
    pub gate: u32,
    /// Path of `libonnxruntime.so`; NULL searches (`ORT_DYLIB_PATH`, `.lmsc/` above the executable, the
    /// set-up cache; never the working directory). A library that group or others can write is
    /// refused unless `LMSC_ALLOW_UNSAFE_ORT=1`.
    pub ort_library: *const c_char,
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

/// Default options: ONNX Runtime's threads, one session per graph, native kernels, every scale, the
/// observed-voxel rule on, unverified graphs refused.
#[no_mangle]
pub extern "C" fn lmsc_engine_options_default() -> LmscEngineOptions {
    LmscEngineOptions {
        struct_size: std::mem::size_of::<LmscEngineOptions>() as u32,
        abi_version: LMSC_ABI_VERSION,
        threads: 0,
        sessions_per_graph: 1,
        kernels: LMSC_KERNELS_NATIVE,
        scales_mask: 0,
        observed: 1,
        verify: LMSC_VERIFY_STRICT,
        gate: LMSC_GATE_AUTO,
        ort_library: std::ptr::null(),
    }
}

/// ABI 3's `LmscEngineOptions` (40 bytes): ABI 4 without `gate`. Callers built against an ABI 3
/// `lmsc.h` keep working unchanged.
#[repr(C)]
#[derive(Clone, Copy)]
struct LmscEngineOptionsV3 {
    struct_size: u32,
    abi_version: u32,
    threads: u32,
    sessions_per_graph: u32,
    kernels: u32,
    scales_mask: u32,
    observed: u32,
    verify: u32,
    ort_library: *const c_char,
}

impl From<LmscEngineOptionsV3> for LmscEngineOptions {
    fn from(o: LmscEngineOptionsV3) -> Self {
        LmscEngineOptions {
            struct_size: o.struct_size,
            abi_version: o.abi_version,
            threads: o.threads,
            sessions_per_graph: o.sessions_per_graph,
            kernels: o.kernels,
            scales_mask: o.scales_mask,
            observed: o.observed,
            verify: o.verify,
            gate: LMSC_GATE_AUTO,
            ort_library: o.ort_library,
        }
    }
}

/// The options at `p`, read only after the leading `struct_size` and `abi_version` say they have this
/// library's layout (reading a shorter, older struct whole would read past the caller's memory).
///
/// # Safety
/// `p` is NULL or points to at least 8 readable bytes, and to a whole `LmscEngineOptions` when those
/// bytes say so.
unsafe fn read_options(p: *const LmscEngineOptions) -> Result<LmscEngineOptions, Failure> {
    if p.is_null() {
        return Err(null("options"));
    }
    if !p.is_aligned() {
        return Err(Failure::invalid("options is not aligned for its type"));
    }
    let want = std::mem::size_of::<LmscEngineOptions>();
    let v3 = std::mem::size_of::<LmscEngineOptionsV3>();
    // SAFETY: every layout starts with `uint32_t struct_size`; `p` is non-null and aligned.
    let size = unsafe { p.cast::<u32>().read() } as usize;
    if size != want && size != v3 {
        let why = match size {
            32 => "the 32-byte layout of ABI 1 and 2, which this library cannot tell apart and no longer reads".into(),
            s => format!("{s} bytes, a layout this library does not know"),
        };
        return Err(Failure::invalid(format!(
            "options.struct_size is {why}; this library (ABI {LMSC_ABI_VERSION}) reads {want}-byte \
             LmscEngineOptions (and ABI 3's {v3}-byte ones): rebuild against its lmsc.h and start \
             from lmsc_engine_options_default()"
        )));
    }
    // SAFETY: `struct_size` says the caller's struct is one of the two layouts, so its second field
    // is there.
    let abi = unsafe { p.cast::<u32>().add(1).read() };
    match (size, abi) {
        // SAFETY: size and version say this is a whole `LmscEngineOptions`.
        (s, LMSC_ABI_VERSION) if s == want => Ok(unsafe { p.read() }),
        // SAFETY: size and version say this is a whole ABI 3 struct (which is no larger).
        (s, 3) if s == v3 => Ok(unsafe { p.cast::<LmscEngineOptionsV3>().read() }.into()),
        _ => Err(Failure::invalid(format!(
            "options.abi_version is {abi} with struct_size {size}, but this library reads ABI \
             {LMSC_ABI_VERSION} ({want} bytes) or ABI 3 ({v3} bytes): rebuild against its lmsc.h \
             and start from lmsc_engine_options_default()"
        ))),
    }
}

fn engine_options(o: &LmscEngineOptions) -> Result<EngineOptions, Failure> {
    let bad = Failure::invalid;
    let kernels = match o.kernels {
        LMSC_KERNELS_NATIVE => Kernels::Native,
        LMSC_KERNELS_ONNX => Kernels::Onnx,
        LMSC_KERNELS_NATIVE_INT8 => Kernels::NativeInt8,
        LMSC_KERNELS_AUTO => Kernels::Auto,
        k => {
            return Err(bad(format!(
            "options.kernels {k}: expected LMSC_KERNELS_NATIVE (0), _ONNX (1), _NATIVE_INT8 (2) or _AUTO (3)"
        )))
        }
    };
    if o.scales_mask & !0xF != 0 {
        return Err(bad(format!(
            "options.scales_mask {:#x}: only bits 0..3 (1:1, 1:2, 1:4, 1:8) exist",
            o.scales_mask
        )));
    }
    let verify = match o.verify {
        LMSC_VERIFY_STRICT => Verify::Strict,
        LMSC_VERIFY_WARN => Verify::Warn,
        v => {
            return Err(bad(format!(
                "options.verify {v}: expected LMSC_VERIFY_STRICT (0) or LMSC_VERIFY_WARN (1)"
            )))
        }
    };
    let observed = match o.observed {
        0 => false,
        1 => true,
        v => {
            return Err(bad(format!(
                "options.observed {v}: expected 0 (off) or 1 (on)"
            )))
        }
    };
    let gate = match o.gate {
        LMSC_GATE_OFF => Gate::Off,
        LMSC_GATE_ON => Gate::On,
        LMSC_GATE_AUTO => Gate::Auto,
        g => {
            return Err(bad(format!(
                "options.gate {g}: expected LMSC_GATE_OFF (0), _ON (1) or _AUTO (2)"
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
        verify,
        gate,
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
            EngineOptions {
                verify: Verify::Strict,
                ..EngineOptions::default()
            }
        } else {
            engine_options(&unsafe { read_options(options) }?)?
        };
        let engine = Engine::open_with(dir, &opts)
            .map_err(|e| at_open(e.context(format!("cannot open {dir:?} as LMSC models"))))?;
        let classes = class_table(&engine).map_err(at_open)?;
        let handle = Box::new(LmscEngine { engine, classes });
        unsafe { out.write_unaligned(Box::into_raw(handle)) };
        Ok(())
    })
}

fn class_table(engine: &Engine) -> lmsc_runtime::Result<Vec<(CString, [u8; 3], u16)>> {
    let info = engine.graphs().next().ok_or_else(|| {
        lmsc_runtime::Error::ModelNotFound("the engine has no graph loaded".into())
    })?;
    (0..info.num_classes)
        .map(|c| {
            let name = info.class_names.get(c).cloned().unwrap_or_default();
            let color = info.class_colors.get(c).copied().unwrap_or([0; 3]);
            let id = info.raw_id(c as u8)?;
            let name = CString::new(name.replace('\0', " ")).unwrap_or_default();
            Ok((name, color, id))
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

/// Runs every scale once on a full grid so the first real scan is not the cold one (its buffers
/// allocated, its pages first touched: about twice a warm run for the gated 1:1 graph). Call it once
/// after `lmsc_engine_open`, before a deadline matters; it takes about a second on 2 cores.
/// `out_ms`, when not NULL, receives the slowest scale's warm-up time in milliseconds.
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `out_ms` is NULL or points to a writable `double`.
#[no_mangle]
pub unsafe extern "C" fn lmsc_engine_warm_up(engine: *const LmscEngine, out_ms: *mut f64) -> i32 {
    guard(|| {
        let e = unsafe { deref(engine, "engine") }?;
        let slowest = e
            .engine
            .warm_up()
            .map_err(at_run)?
            .iter()
            .map(|(_, t)| t.as_secs_f64() * 1e3)
            .fold(0.0, f64::max);
        if !out_ms.is_null() {
            unsafe { out_ms.write_unaligned(slowest) };
        }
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
            Failure::invalid(format!(
                "class {class_id}: the model has {} classes",
                e.classes.len()
            ))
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
