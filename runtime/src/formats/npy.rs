//! NumPy `.npy` arrays (u8, u16, f32), used to exchange grids with the Python reference tooling.
//!
//! The declared shape is checked against the file length before anything is allocated, and only C-order
//! arrays are accepted, so a hostile or mistaken header cannot make us allocate more than the file holds.

use super::{file_len, read_all};
use crate::error::{bail, ensure, invalid, Context, Result};
use crate::fsutil::write_atomic_with;
use ndarray::{ArrayD, IxDyn};
use npyz::WriterBuilder;
use std::path::Path;

/// Element types this project stores in `.npy` files.
pub trait NpyElem: npyz::Deserialize + npyz::AutoSerialize + Copy + sealed::Sealed {
    /// NumPy's name, for error messages.
    const NAME: &'static str;
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for u8 {}
    impl Sealed for u16 {}
    impl Sealed for f32 {}
}

impl NpyElem for u8 {
    const NAME: &'static str = "uint8";
}
impl NpyElem for u16 {
    const NAME: &'static str = "uint16";
}
impl NpyElem for f32 {
    const NAME: &'static str = "float32";
}

/// Reads an array as a flat C-order `Vec` and its shape.
pub fn read_npy_vec<T: NpyElem>(path: &Path) -> Result<(Vec<T>, Vec<usize>)> {
    let len = file_len(path)?;
    parse_npy_vec(&read_all(path, len as usize)?, path)
}

/// [`read_npy_vec`] on the file's bytes in memory; `path` labels them in errors.
pub fn parse_npy_vec<T: NpyElem>(bytes: &[u8], path: &Path) -> Result<(Vec<T>, Vec<usize>)> {
    let len = bytes.len() as u64;
    check_header(bytes, path)?;
    let npy = npyz::NpyFile::new(bytes)
        .with_context(|| format!("{}: not a valid .npy file", path.display()))?;
    let shape: Vec<usize> = npy
        .shape()
        .iter()
        .map(|&d| usize::try_from(d))
        .collect::<Result<_, _>>()
        .with_context(|| {
            format!(
                "{}: shape {:?} does not fit in memory",
                path.display(),
                npy.shape()
            )
        })?;
    let elem = npy.dtype().num_bytes().ok_or_else(|| {
        invalid!(
            "{}: unsupported dtype {:?}, expected {}",
            path.display(),
            npy.dtype(),
            T::NAME
        )
    })?;
    shape
        .iter()
        .try_fold(elem, |acc, &d| acc.checked_mul(d))
        .filter(|&b| b as u64 <= len)
        .ok_or_else(|| {
            invalid!(
                "{}: header declares shape {shape:?} of {elem}-byte elements, more than the file's {len} bytes",
                path.display()
            )
        })?;
    if shape.len() > 1 && npy.order() == npyz::Order::Fortran {
        bail!(invalid!(
            "{}: Fortran-order array; save it with np.ascontiguousarray(...) first",
            path.display()
        ));
    }
    let data = npy.into_vec::<T>().with_context(|| {
        format!(
            "{}: reading as {} (is the dtype right?)",
            path.display(),
            T::NAME
        )
    })?;
    Ok((data, shape))
}

/// Largest header we read. NumPy itself refuses headers above 10 000 bytes unless told otherwise.
const MAX_HEADER_BYTES: u64 = 64 << 10;
/// Deepest bracket nesting a header may have; ours need two (the dict and the shape tuple).
const MAX_HEADER_NESTING: usize = 8;

/// Validates the preamble and the declared shape before npyz parses the file. npyz allocates whatever
/// header length the preamble declares (a 12-byte file can ask for 4 GiB), its parser backtracks for
/// minutes on deeply nested brackets, and it multiplies the dimensions unchecked (a panic in debug builds,
/// a wrapped count in release), so it must only ever see a header we have bounded.
fn check_header(bytes: &[u8], path: &Path) -> Result<()> {
    let file_len = bytes.len() as u64;
    let not_npy = || {
        invalid!(
            "{}: not a .npy file (it should start with \\x93NUMPY and a version); save it with numpy.save",
            path.display()
        )
    };
    let pre = &bytes[..bytes.len().min(12)];
    ensure!(pre.len() >= 10 && pre.starts_with(b"\x93NUMPY"), not_npy());
    let (start, header_len) = match (pre[6], pre.len()) {
        (1, _) => (10u64, u16::from_le_bytes([pre[8], pre[9]]) as u64),
        (2 | 3, 12) => (
            12,
            u32::from_le_bytes([pre[8], pre[9], pre[10], pre[11]]) as u64,
        ),
        (v, _) => bail!(invalid!(
            "{}: .npy format version {v}.{} is not supported (expected 1.0, 2.0 or 3.0)",
            path.display(),
            pre[7]
        )),
    };
    ensure!(
        header_len <= MAX_HEADER_BYTES && start + header_len <= file_len,
        invalid!("{}: the header declares {header_len} bytes but the file holds {file_len} (at most {MAX_HEADER_BYTES} \
         are accepted); the file is truncated or not a .npy array",
        path.display()));
    let raw = &bytes[start as usize..(start + header_len) as usize];
    let text = std::str::from_utf8(raw)
        .ok()
        .ok_or_else(|| invalid!("{}: the header is not text", path.display()))?;
    let mut depth = 0usize;
    for c in text.chars() {
        match c {
            '(' | '[' | '{' => depth += 1,
            ')' | ']' | '}' => depth = depth.saturating_sub(1),
            _ => {}
        }
        ensure!(
            depth <= MAX_HEADER_NESTING,
            invalid!("{}: the header nests brackets deeper than {MAX_HEADER_NESTING}; not a plain numeric array",
            path.display()));
    }
    let shape = declared_shape(text).ok_or_else(|| invalid!("{}: the header has no readable 'shape': (d0, d1, ...) entry of non-negative integers; it \
             begins {:?}",
            path.display(),
            text.chars().take(120).collect::<String>()))?;
    // Zero-sized axes count as 1 here: npyz also multiplies the other axes (for strides).
    let fits = shape
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d.max(1)))
        .is_some_and(|n| n <= file_len);
    ensure!(
        fits,
        invalid!("{}: the header declares shape {shape:?}, more elements than the file's {file_len} bytes can hold",
        path.display()));
    Ok(())
}

/// The dimensions of the header's single `'shape': (...)` entry, if it is one.
fn declared_shape(text: &str) -> Option<Vec<u64>> {
    let mut keys = text
        .match_indices("'shape'")
        .chain(text.match_indices("\"shape\""));
    let (at, key) = keys.next()?;
    if keys.next().is_some() {
        return None;
    }
    let rest = text[at + key.len()..].trim_start().strip_prefix(':')?;
    let inner = rest.trim_start().strip_prefix('(')?;
    let inner = &inner[..inner.find(')')?];
    let mut dims = Vec::new();
    let mut parts: Vec<&str> = inner.split(',').map(str::trim).collect();
    if parts.last() == Some(&"") {
        parts.pop();
    }
    for p in parts {
        dims.push(p.parse::<u64>().ok()?);
    }
    Some(dims)
}

/// Reads an array as an `ndarray::ArrayD`.
pub fn read_npy<T: NpyElem>(path: &Path) -> Result<ArrayD<T>> {
    let len = file_len(path)?;
    parse_npy(&read_all(path, len as usize)?, path)
}

/// [`read_npy`] on the file's bytes in memory; `path` labels them in errors.
pub fn parse_npy<T: NpyElem>(bytes: &[u8], path: &Path) -> Result<ArrayD<T>> {
    let (data, shape) = parse_npy_vec::<T>(bytes, path)?;
    ArrayD::from_shape_vec(IxDyn(&shape), data)
        .with_context(|| format!("{}: data does not match shape {shape:?}", path.display()))
}

/// Reads an array and checks it has exactly `expected` shape.
pub fn read_npy_shaped<T: NpyElem>(path: &Path, expected: &[usize]) -> Result<ArrayD<T>> {
    let len = file_len(path)?;
    parse_npy_shaped(&read_all(path, len as usize)?, expected, path)
}

/// [`read_npy_shaped`] on the file's bytes in memory; `path` labels them in errors.
pub fn parse_npy_shaped<T: NpyElem>(
    bytes: &[u8],
    expected: &[usize],
    path: &Path,
) -> Result<ArrayD<T>> {
    let a = parse_npy::<T>(bytes, path)?;
    if a.shape() != expected {
        bail!(invalid!(
            "{}: expected shape {expected:?}, found {:?}",
            path.display(),
            a.shape()
        ));
    }
    Ok(a)
}

/// Writes a flat C-order buffer with the given shape.
pub fn write_npy<T: NpyElem>(path: &Path, data: &[T], shape: &[usize]) -> Result<()> {
    let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if n != Some(data.len()) {
        bail!(invalid!(
            "cannot write {}: shape {shape:?} does not hold {} elements",
            path.display(),
            data.len()
        ));
    }
    let shape64: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    write_atomic_with(path, |w| {
        let mut npy = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&shape64)
            .writer(w)
            .begin_nd()?;
        npy.extend(data.iter().copied())?;
        npy.finish()?;
        Ok(())
    })
}

/// Writes an `ndarray` array (any layout; stored C-order).
pub fn write_npy_array<T: NpyElem>(path: &Path, a: &ArrayD<T>) -> Result<()> {
    let data: Vec<T> = a.iter().copied().collect();
    write_npy(path, &data, a.shape())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_shape_checks() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        let data: Vec<u16> = (0..24).collect();
        write_npy(&p, &data, &[2, 3, 4]).unwrap();
        let (v, s) = read_npy_vec::<u16>(&p).unwrap();
        assert_eq!((v, s), (data.clone(), vec![2, 3, 4]));
        let a = read_npy_shaped::<u16>(&p, &[2, 3, 4]).unwrap();
        assert_eq!(a[[1, 2, 3]], 23);
        assert!(
            format!("{:#}", read_npy_shaped::<u16>(&p, &[4, 3, 2]).unwrap_err())
                .contains("expected shape")
        );
        // Wrong dtype is an error, not a silent cast.
        assert!(read_npy_vec::<f32>(&p).is_err());
        assert!(write_npy(&p, &data, &[5, 5]).is_err());

        let f = dir.path().join("f.npy");
        let arr =
            ArrayD::from_shape_vec(IxDyn(&[3, 2]), vec![0.5f32, 1.0, -2.0, 3.0, 4.0, 5.0]).unwrap();
        write_npy_array(&f, &arr.t().to_owned().into_dyn()).unwrap();
        let back = read_npy::<f32>(&f).unwrap();
        assert_eq!(back, arr.t().to_owned().into_dyn());
        let b = dir.path().join("b.npy");
        write_npy::<u8>(&b, &[1, 2, 3], &[3]).unwrap();
        assert_eq!(read_npy_vec::<u8>(&b).unwrap().0, vec![1, 2, 3]);
    }

    #[test]
    fn rejects_huge_declared_shape() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("huge.npy");
        let header =
            "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000, 100000), }";
        let mut h = header.to_string();
        while !(10 + h.len() + 1).is_multiple_of(64) {
            h.push(' ');
        }
        h.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
        bytes.extend_from_slice(h.as_bytes());
        bytes.extend_from_slice(&[0u8; 16]);
        std::fs::write(&p, bytes).unwrap();
        let e = format!("{:#}", read_npy_vec::<f32>(&p).unwrap_err());
        assert!(
            e.contains("huge.npy") && e.contains("[100000, 100000, 100000]"),
            "{e}"
        );
    }
}
