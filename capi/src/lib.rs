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
//! The work itself is [`lmsc_runtime::embed`]: a C++ caller gets the same bytes as a Rust one. Files:
//! `status` (codes, messages, the panic guard), `args` (checked pointers), `engine` (options and the
//! handle), `complete` (clouds and grids in, completions out), `occupancy` (the 2D grid).

mod args;
mod complete;
mod engine;
// The fuzz target's entry (fuzz/fuzz_targets/capi_pointcloud2.rs); no C symbol.
#[doc(hidden)]
pub mod fuzzing;
// The 2D occupancy grid of a completion (`lmsc_occupancy_grid`), apart from the engine's calls.
mod occupancy;
mod status;

pub use complete::*;
pub use engine::*;
pub use occupancy::*;
pub use status::lmsc_last_error;

use std::ffi::{c_char, CStr};

#[allow(non_camel_case_types)]
pub(crate) type size_t = usize;

/// Version of this library (also returned by `lmsc_version`).
pub const LMSC_VERSION_MAJOR: u32 = 0;
pub const LMSC_VERSION_MINOR: u32 = 1;
pub const LMSC_VERSION_PATCH: u32 = 0;
/// Bumped whenever a struct layout or a function signature in this header changes incompatibly;
/// compare with `lmsc_abi_version()` at start-up to catch a header/library mismatch.
/// 3: `LmscEngineOptions` gained `abi_version` (second) and `verify`; `lmsc_ort_library`.
/// 4: `LmscEngineOptions` gained `gate` (48 bytes); a 40-byte ABI 3 struct is still read, gate auto.
pub const LMSC_ABI_VERSION: u32 = 4;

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

/// `LmscEngineOptions::verify`: refuse a graph whose sha256 no `manifest.json` records (the default).
pub const LMSC_VERIFY_STRICT: u32 = 0;
/// `LmscEngineOptions::verify`: open such a graph all the same.
pub const LMSC_VERIFY_WARN: u32 = 1;

/// `LmscEngineOptions::gate`: every voxel of the 1:1 head computed (the exact path).
pub const LMSC_GATE_OFF: u32 = 0;
/// `LmscEngineOptions::gate`: the 1:1 head computed only near what the coarse heads or the scan see;
/// labels agree with the exact path on >= 99.95% of voxels (docs/performance.md, "Gated 1:1 head").
pub const LMSC_GATE_ON: u32 = 1;
/// `LmscEngineOptions::gate`: on where it was measured faster (AVX2), else off (the default).
pub const LMSC_GATE_AUTO: u32 = 2;

/// `sensor_msgs/PointField` datatypes, for `LmscPointField::datatype`.
pub const LMSC_INT8: u8 = 1;
pub const LMSC_UINT8: u8 = 2;
pub const LMSC_INT16: u8 = 3;
pub const LMSC_UINT16: u8 = 4;
pub const LMSC_INT32: u8 = 5;
pub const LMSC_UINT32: u8 = 6;
pub const LMSC_FLOAT32: u8 = 7;
pub const LMSC_FLOAT64: u8 = 8;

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

/// The path of the ONNX Runtime library this process loaded (static storage), or NULL while no engine
/// has been opened yet. One library serves the whole process: the first engine opened chose it.
#[no_mangle]
pub extern "C" fn lmsc_ort_library() -> *const c_char {
    static PATH: std::sync::OnceLock<std::ffi::CString> = std::sync::OnceLock::new();
    std::panic::catch_unwind(|| {
        let loaded = lmsc_runtime::engine::loaded_ort_library()?;
        let c = PATH.get_or_init(|| {
            let s = loaded.to_string_lossy().replace('\0', " ");
            std::ffi::CString::new(s).unwrap_or_default()
        });
        Some(c.as_ptr())
    })
    .ok()
    .flatten()
    .unwrap_or(std::ptr::null())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::status::guard;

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
