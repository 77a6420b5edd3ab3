//! Arguments from C: pointers checked for null and alignment, strings for UTF-8, lengths for sanity,
//! scale factors for range, each failure naming the argument.

use crate::status::{null, Failure};
use lmsc_runtime::grid::Scale;
use std::ffi::{c_char, CStr};

/// `&*p`, or a null-argument failure naming `name`.
///
/// # Safety
/// `p` is null or points to a valid, aligned `T` for the returned lifetime.
pub(crate) unsafe fn deref<'a, T>(p: *const T, name: &str) -> Result<&'a T, Failure> {
    if p.is_null() {
        return Err(null(name));
    }
    if !p.is_aligned() {
        return Err(Failure::invalid(format!(
            "{name} is not aligned for its type"
        )));
    }
    Ok(unsafe { &*p })
}

/// A UTF-8 string argument.
///
/// # Safety
/// `p` is null or a NUL-terminated string.
pub(crate) unsafe fn text<'a>(p: *const c_char, name: &str) -> Result<&'a str, Failure> {
    if p.is_null() {
        return Err(null(name));
    }
    unsafe { CStr::from_ptr(p) }
        .to_str()
        .map_err(|e| Failure::invalid(format!("{name} is not UTF-8: {e}")))
}

/// A byte slice argument; NULL is accepted only with length 0.
///
/// # Safety
/// `p` is null or points to `len` readable bytes.
pub(crate) unsafe fn bytes<'a>(p: *const u8, len: usize, name: &str) -> Result<&'a [u8], Failure> {
    if p.is_null() {
        if len == 0 {
            return Ok(&[]);
        }
        return Err(null(name));
    }
    if len > isize::MAX as usize {
        return Err(Failure::invalid(format!(
            "{name}: length {len} is larger than any buffer can be"
        )));
    }
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

pub(crate) fn scale_of(factor: u32) -> Result<Scale, Failure> {
    match factor {
        1 => Ok(Scale::S1_1),
        2 => Ok(Scale::S1_2),
        4 => Ok(Scale::S1_4),
        8 => Ok(Scale::S1_8),
        f => Err(Failure::invalid(format!(
            "scale {f}: expected 1, 2, 4 or 8 (1:1 .. 1:8)"
        ))),
    }
}
