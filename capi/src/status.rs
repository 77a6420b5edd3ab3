//! Status codes and the per-thread message: how a Rust error or panic becomes what a C caller sees.
//! A library error maps to a code by its kind ([`lmsc_runtime::Error`]), never by its text.

use super::{
    LMSC_ERROR_INFERENCE, LMSC_ERROR_INTERNAL, LMSC_ERROR_INVALID_ARGUMENT,
    LMSC_ERROR_NULL_ARGUMENT, LMSC_ERROR_OPEN, LMSC_OK,
};
use lmsc_runtime::Error;
use std::cell::RefCell;
use std::ffi::{c_char, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

/// A failed call: its status code and why.
pub(crate) struct Failure(pub(crate) i32, pub(crate) String);

impl Failure {
    pub(crate) fn invalid(msg: impl Into<String>) -> Self {
        Failure(LMSC_ERROR_INVALID_ARGUMENT, msg.into())
    }
}

/// Opening models: a bad option is the caller's argument; anything else (missing, refused, unreadable
/// graphs, no ONNX Runtime) means the models could not be opened.
pub(crate) fn at_open(e: Error) -> Failure {
    match e {
        Error::InvalidInput(_) => Failure(LMSC_ERROR_INVALID_ARGUMENT, e.to_string()),
        e => Failure(LMSC_ERROR_OPEN, e.to_string()),
    }
}

/// Completing a scene: bad input, or a scale the engine does not hold, is the caller's argument;
/// anything else failed running the model.
pub(crate) fn at_run(e: Error) -> Failure {
    match e {
        Error::InvalidInput(_) | Error::ModelNotFound(_) => {
            Failure(LMSC_ERROR_INVALID_ARGUMENT, e.to_string())
        }
        e => Failure(LMSC_ERROR_INFERENCE, e.to_string()),
    }
}

/// The caller's argument was wrong, whatever the library called it.
pub(crate) fn bad_argument(e: Error) -> Failure {
    Failure(LMSC_ERROR_INVALID_ARGUMENT, e.to_string())
}

fn set_error(msg: &str) {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    // `try_with`: during thread teardown the slot may be gone; the code alone must do then.
    let _ = LAST_ERROR.try_with(|e| {
        if let Ok(mut slot) = e.try_borrow_mut() {
            *slot = c;
        }
    });
}

/// Runs a body, turning its error or panic into a status code and a message. Everything, the
/// message's storage included, runs under `catch_unwind`: no unwind ever reaches C.
pub(crate) fn guard(f: impl FnOnce() -> Result<(), Failure>) -> i32 {
    let run = catch_unwind(AssertUnwindSafe(|| match f() {
        Ok(()) => LMSC_OK,
        Err(Failure(code, msg)) => {
            set_error(&msg);
            code
        }
    }));
    run.unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        let msg = format!("internal error (a bug in lmsc, please report it): {what}");
        let _ = catch_unwind(AssertUnwindSafe(|| set_error(&msg)));
        LMSC_ERROR_INTERNAL
    })
}

pub(crate) fn null(name: &str) -> Failure {
    Failure(
        LMSC_ERROR_NULL_ARGUMENT,
        format!("{name} is NULL; it must point to valid memory"),
    )
}

/// The message of the last failed call on this thread ("" if none failed yet). Valid until the next
/// failing call on the same thread; copy it to keep it.
#[no_mangle]
pub extern "C" fn lmsc_last_error() -> *const c_char {
    catch_unwind(|| {
        LAST_ERROR
            .try_with(|e| e.try_borrow().map(|s| s.as_ptr()).ok())
            .ok()
            .flatten()
    })
    .ok()
    .flatten()
    .unwrap_or(c"(the thread is exiting)".as_ptr())
}
