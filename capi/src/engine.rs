//! Opening an engine from C: its options struct, the engine handle and its class table.

use crate::args::{deref, text};
use crate::status::{at_open, guard, null, Failure};
use crate::{LMSC_KERNELS_AUTO, LMSC_KERNELS_NATIVE, LMSC_KERNELS_NATIVE_INT8, LMSC_KERNELS_ONNX};
use lmsc_runtime::engine::{Engine, EngineOptions, Kernels};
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
    let bad = Failure::invalid;
    if o.struct_size as usize != std::mem::size_of::<LmscEngineOptions>() {
        return Err(bad(format!(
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
    let observed = match o.observed {
        0 => false,
        1 => true,
        v => {
            return Err(bad(format!(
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
