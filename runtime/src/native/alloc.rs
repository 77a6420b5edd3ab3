//! Checked sizes and fallible zeroed allocation for the kernels' buffers.
//!
//! Why: the kernels index their buffers unchecked on the strength of the dims stored beside them, so a
//! buffer's length must be exactly what its dims say. A product that wraps in a release build (no
//! overflow checks) would make a short buffer that claims huge dims; here every size is a checked
//! product, refused with a typed error, and memory that cannot be had is an error, not an abort.

use crate::error::{invalid, Error, Result};
use std::alloc::Layout;

/// `factors` multiplied, or an error naming `what` when the product does not fit in `usize`.
pub(crate) fn product(what: &str, factors: &[usize]) -> Result<usize> {
    factors
        .iter()
        .try_fold(1usize, |p, &f| p.checked_mul(f))
        .ok_or_else(|| {
            invalid!("{what}: {factors:?} multiply to more than this machine can address; use smaller dims")
        })
}

/// `a + b`, or an error naming `what`.
pub(crate) fn sum(what: &str, a: usize, b: usize) -> Result<usize> {
    a.checked_add(b)
        .ok_or_else(|| invalid!("{what}: {a} + {b} does not fit in usize; use smaller dims"))
}

/// `len` zeroed floats, from the allocator's zeroed pages (untouched until written, so a later
/// huge-page hint still applies), or an error when `len` floats cannot be represented or allocated.
pub(crate) fn zeroed(len: usize, what: &str) -> Result<Vec<f32>> {
    let layout = Layout::array::<f32>(len).map_err(|_| {
        invalid!("{what}: {len} floats exceed the largest possible allocation; use smaller dims")
    })?;
    if layout.size() == 0 {
        return Ok(Vec::new());
    }
    // SAFETY: `layout` has a non-zero size (checked just above).
    let ptr = unsafe { std::alloc::alloc_zeroed(layout) }.cast::<f32>();
    if ptr.is_null() {
        return Err(Error::io(
            format!(
                "{what}: cannot allocate {} MiB; free memory or use smaller dims",
                layout.size() >> 20
            ),
            std::io::ErrorKind::OutOfMemory.into(),
        ));
    }
    // SAFETY: `ptr` comes from the global allocator with the layout of `len` f32s (Vec's own layout
    // for capacity `len`), and all its bytes are zero, a valid `0.0f32` each, so all `len` are
    // initialised.
    Ok(unsafe { Vec::from_raw_parts(ptr, len, len) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_that_overflow_are_errors() {
        assert_eq!(product("t", &[2, 3, 4]).unwrap(), 24);
        assert_eq!(product("t", &[]).unwrap(), 1);
        let e = product("plane", &[1 << 32, 1 << 32]).unwrap_err();
        assert!(matches!(e, Error::InvalidInput(_)), "{e}");
        assert!(e.to_string().contains("plane"), "{e}");
        assert!(sum("t", usize::MAX, 1).is_err());
    }

    #[test]
    fn zeroed_is_zero_and_refuses_the_impossible() {
        let v = zeroed(1000, "t").unwrap();
        assert_eq!(v.len(), 1000);
        assert!(v.iter().all(|&x| x == 0.0));
        assert!(zeroed(0, "t").unwrap().is_empty());
        // More than isize::MAX bytes: not representable.
        let e = zeroed(usize::MAX / 2, "t").unwrap_err();
        assert!(matches!(e, Error::InvalidInput(_)), "{e}");
    }
}
