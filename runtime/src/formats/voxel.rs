//! Voxel grid files: bit-packed occupancy/masks (`.bin`, `.invalid`, `.occluded`, `.invalid_1_X`) and
//! uint16 label grids (`.label` raw ids, `.label_1_X` already remapped), all in file layout (x, y, z).
//!
//! Grids in memory are always in the v1.1 convention; [`Release`] converts grids read from, or written for,
//! the original v1.0 release, whose writer stored voxel `n` at position `n + 1`.

use super::{check_size, read_exact_size};
use crate::error::{bail, invalid, Result};
use crate::fsutil::{write_atomic, write_atomic_with};
use crate::grid::{GridDims, Scale, IGNORE_LABEL, NUM_CLASSES};
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Byte `b` -> its 8 voxels as 0/1 bytes, in memory order (MSB first).
static UNPACK_LUT: [[u8; 8]; 256] = build_unpack_lut();

const fn build_unpack_lut() -> [[u8; 8]; 256] {
    let mut lut = [[0u8; 8]; 256];
    let mut b = 0;
    while b < 256 {
        let mut j = 0;
        while j < 8 {
            lut[b][j] = ((b >> (7 - j)) & 1) as u8;
            j += 1;
        }
        b += 1;
    }
    lut
}

/// Packs one value per voxel (any non-zero = set) into bits, MSB first; a partial last byte is zero-padded.
pub fn pack_bits(values: &[u8]) -> Vec<u8> {
    const LOW7: u64 = 0x7f7f_7f7f_7f7f_7f7f;
    const HIGH: u64 = 0x8080_8080_8080_8080;
    // Moves bit 8i (byte i's flag) to bit 63 - i, so byte 0 ends up as the MSB of the top byte.
    const GATHER: u64 = 0x8040_2010_0804_0201;
    let mut out = Vec::with_capacity(values.len().div_ceil(8));
    let mut chunks = values.chunks_exact(8);
    for c in &mut chunks {
        let x = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        // High bit of each byte set iff that byte is non-zero (no carries cross bytes).
        let nz = (((x & LOW7) + LOW7) | x) & HIGH;
        out.push(((nz >> 7).wrapping_mul(GATHER) >> 56) as u8);
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        let mut byte = 0u8;
        for (j, &v) in rest.iter().enumerate() {
            if v != 0 {
                byte |= 0x80 >> j;
            }
        }
        out.push(byte);
    }
    out
}

/// Unpacks `n` voxels (0/1) from MSB-first bits. Voxels beyond the end of `bytes` read as 0; the file
/// readers check sizes first, so that only matters for hand-built inputs.
pub fn unpack_bits(bytes: &[u8], n: usize) -> Vec<u8> {
    let mut out = vec![0u8; n];
    let full = (n / 8).min(bytes.len());
    for (dst, &b) in out.chunks_exact_mut(8).zip(&bytes[..full]) {
        dst.copy_from_slice(&UNPACK_LUT[b as usize]);
    }
    let done = full * 8;
    if done < n {
        if let Some(&b) = bytes.get(full) {
            let lut = &UNPACK_LUT[b as usize];
            for (j, dst) in out[done..].iter_mut().take(8).enumerate() {
                *dst = lut[j];
            }
        }
    }
    out
}

/// Which SemanticKITTI voxel release a file follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Release {
    /// Original release (2019): every value stored one element late, i.e. one voxel too high in z.
    V1_0,
    /// Fixed release (Aug 2020) and everything this project writes.
    #[default]
    V1_1,
}

impl fmt::Display for Release {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Release::V1_0 => "v1.0",
            Release::V1_1 => "v1.1",
        })
    }
}

impl FromStr for Release {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().trim_start_matches(['v', 'V']) {
            "1.0" | "1" => Ok(Release::V1_0),
            "1.1" => Ok(Release::V1_1),
            _ => bail!(invalid!("release {s:?}: expected v1.0 or v1.1")),
        }
    }
}

impl Release {
    /// Converts a grid as read from a file of this release to v1.1, in place.
    ///
    /// v1.0 stored voxel `n` at `n + 1`, so `v11[n] = file[n + 1]`; the last voxel (the top of the far
    /// corner column) was never written and becomes 0/`T::default()`. Because z is the fastest axis this is
    /// "shift down one z layer", and it also moves each column's wrapped top voxel back where it belongs.
    pub fn to_v11<T: Copy + Default>(self, grid: &mut [T]) {
        if self == Release::V1_0 && !grid.is_empty() {
            let n = grid.len();
            grid.copy_within(1.., 0);
            grid[n - 1] = T::default();
        }
    }

    /// Converts a v1.1 grid to this release's file content, in place (the inverse of [`Self::to_v11`],
    /// reproducing the v1.0 writer: position 0 is empty and the last voxel is dropped).
    pub fn from_v11<T: Copy + Default>(self, grid: &mut [T]) {
        if self == Release::V1_0 && !grid.is_empty() {
            let n = grid.len();
            grid.copy_within(..n - 1, 1);
            grid[0] = T::default();
        }
    }
}

/// Whether files read as v1.1 look like the old v1.0 release. Every v1.0 `.bin` and `.invalid` has an
/// empty z-layer 0 (the one-voxel shift). A real v1.1 `.invalid` marks most of layer 0 (the unobserved
/// space under the road) and a real v1.1 scan usually touches it, while a simulated scan on flat ground
/// never does: so a frame counts as v1.0-like only when all of its files at hand have layer 0 empty.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReleaseSignature {
    pub frames: usize,
    /// Of those, frames whose grids have nothing in z-layer 0.
    pub layer0_empty: usize,
}

fn layer0_empty(stored: &[u8], dims: GridDims) -> bool {
    dims.z > 0 && stored.chunks_exact(dims.z).all(|col| col[0] == 0)
}

impl ReleaseSignature {
    /// Counts one frame from its grids exactly as stored in their files (no release conversion).
    pub fn observe(&mut self, stored: &[&[u8]], dims: GridDims) {
        if stored.is_empty() {
            return;
        }
        self.frames += 1;
        self.layer0_empty += stored.iter().all(|g| layer0_empty(g, dims)) as usize;
    }

    /// [`Self::observe`] on the packed files of one frame (`.bin`, `.invalid`); files that are missing or
    /// unreadable are left out (the caller's own read reports them).
    pub fn observe_files(&mut self, paths: &[PathBuf], dims: GridDims) {
        let grids: Vec<Vec<u8>> = paths
            .iter()
            .filter_map(|p| read_packed(p, dims).ok())
            .collect();
        let refs: Vec<&[u8]> = grids.iter().map(|g| g.as_slice()).collect();
        self.observe(&refs, dims);
    }

    /// A notice when the files were read as v1.1 and every frame carries the v1.0 signature; `what`
    /// names them ("voxel inputs", "ground-truth frames").
    pub fn notice(&self, release: Release, what: &str) -> Option<String> {
        (release == Release::V1_1 && self.frames > 0 && self.layer0_empty == self.frames).then(|| {
            format!(
                "notice: all {} {what} read have an empty z-layer 0, the signature of SemanticKITTI's \
                 original v1.0 voxel files (one voxel too high). They were read as v1.1; if they come from \
                 the release before August 2020, pass --release v1.0.",
                self.frames
            )
        })
    }
}

fn grid_desc(dims: GridDims) -> String {
    format!("a {dims} grid")
}

/// Reads a bit-packed grid as one 0/1 byte per voxel, exactly as stored (no release conversion).
pub fn read_packed(path: &Path, dims: GridDims) -> Result<Vec<u8>> {
    parse_packed(
        &read_exact_size(path, packed_bytes(dims), grid_desc(dims))?,
        dims,
        path,
    )
}

/// [`read_packed`] on the file's bytes in memory; `name` labels them in errors.
pub fn parse_packed(bytes: &[u8], dims: GridDims, name: &Path) -> Result<Vec<u8>> {
    check_size(
        name,
        bytes.len() as u64,
        packed_bytes(dims),
        grid_desc(dims),
    )?;
    Ok(unpack_bits(bytes, dims.len()))
}

fn packed_bytes(dims: GridDims) -> usize {
    dims.len().div_ceil(8)
}

/// Bytes of a uint16 label grid, or an error when that does not fit in memory.
fn label_bytes(dims: GridDims, name: &Path) -> Result<usize> {
    dims.len().checked_mul(2).ok_or_else(|| {
        invalid!(
            "{}: a {dims} label grid does not fit in memory",
            name.display()
        )
    })
}

/// Writes one value per voxel (non-zero = set) bit-packed.
pub fn write_packed(path: &Path, grid: &[u8], dims: GridDims) -> Result<()> {
    check_len(path, grid.len(), dims)?;
    write_atomic(path, &pack_bits(grid))
}

/// Reads an input occupancy (`.bin`) or mask file of the given release, returned in v1.1 convention.
pub fn read_occupancy(path: &Path, dims: GridDims, release: Release) -> Result<Vec<u8>> {
    let mut grid = read_packed(path, dims)?;
    release.to_v11(&mut grid);
    Ok(grid)
}

/// [`read_occupancy`] on the file's bytes in memory; `name` labels them in errors.
pub fn parse_occupancy(
    bytes: &[u8],
    dims: GridDims,
    release: Release,
    name: &Path,
) -> Result<Vec<u8>> {
    let mut grid = parse_packed(bytes, dims, name)?;
    release.to_v11(&mut grid);
    Ok(grid)
}

/// Reads a raw uint16 little-endian label grid (`.label`: raw SemanticKITTI ids), exactly as stored.
pub fn read_labels_raw(path: &Path, dims: GridDims) -> Result<Vec<u16>> {
    let bytes = read_exact_size(path, label_bytes(dims, path)?, grid_desc(dims))?;
    parse_labels_raw(&bytes, dims, path)
}

/// [`read_labels_raw`] on the file's bytes in memory; `name` labels them in errors.
pub fn parse_labels_raw(bytes: &[u8], dims: GridDims, name: &Path) -> Result<Vec<u16>> {
    check_size(
        name,
        bytes.len() as u64,
        label_bytes(dims, name)?,
        grid_desc(dims),
    )?;
    Ok(bytes
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect())
}

/// Writes a uint16 little-endian label grid.
pub fn write_labels_raw(path: &Path, labels: &[u16], dims: GridDims) -> Result<()> {
    check_len(path, labels.len(), dims)?;
    write_atomic_with(path, |w| {
        let mut buf = Vec::with_capacity(64 * 1024);
        for chunk in labels.chunks(32 * 1024) {
            buf.clear();
            for &l in chunk {
                buf.extend_from_slice(&l.to_le_bytes());
            }
            w.write_all(&buf)?;
        }
        Ok(())
    })
}

/// Reads an LMSCNet downscaled label grid (`.label_1_X`): uint16 already holding classes 0..19 or 255.
pub fn read_labels_remapped(path: &Path, dims: GridDims) -> Result<Vec<u8>> {
    let bytes = read_exact_size(path, label_bytes(dims, path)?, grid_desc(dims))?;
    parse_labels_remapped(&bytes, dims, path)
}

/// [`read_labels_remapped`] on the file's bytes in memory; `name` labels them in errors.
pub fn parse_labels_remapped(bytes: &[u8], dims: GridDims, name: &Path) -> Result<Vec<u8>> {
    let raw = parse_labels_raw(bytes, dims, name)?;
    let mut out = Vec::with_capacity(raw.len());
    for (i, &v) in raw.iter().enumerate() {
        if (v as usize) < NUM_CLASSES || v == IGNORE_LABEL as u16 {
            out.push(v as u8);
        } else {
            bail!(invalid!("{}: voxel {i} holds {v}, but a remapped label file holds only 0..{} or {IGNORE_LABEL} \
                 (is this a raw .label file?)",
                name.display(),
                NUM_CLASSES - 1));
        }
    }
    Ok(out)
}

/// Writes training classes (0..19, 255) as a uint16 `.label_1_X` file.
pub fn write_labels_remapped(path: &Path, labels: &[u8], dims: GridDims) -> Result<()> {
    let wide: Vec<u16> = labels.iter().map(|&l| l as u16).collect();
    write_labels_raw(path, &wide, dims)
}

fn check_len(path: &Path, found: usize, dims: GridDims) -> Result<()> {
    if found != dims.len() {
        bail!(invalid!(
            "cannot write {}: a {dims} grid needs {} voxels, got {found}",
            path.display(),
            dims.len()
        ));
    }
    Ok(())
}

/// File name of a per-scale companion file: `<stem>.<ext>` at 1:1, `<stem>.<ext>_1_X` below (LMSCNet's names).
pub fn scaled_name(stem: &str, ext: &str, scale: Scale) -> String {
    match scale {
        Scale::S1_1 => format!("{stem}.{ext}"),
        s => format!("{stem}.{ext}_{}", s.name()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn release_signature_needs_every_frame() {
        let dims = GridDims::new(4, 4, 8);
        let mut sig = ReleaseSignature::default();
        let mut g = vec![0u8; dims.len()];
        g[dims.index(1, 2, 3)] = 1;
        sig.observe(&[&g, &g], dims);
        assert!(sig.notice(Release::V1_1, "files").is_some());
        assert_eq!(sig.notice(Release::V1_0, "files"), None);
        // One file of a frame with something in layer 0 (a simulated .bin is empty there, its .invalid not).
        let mut low = vec![0u8; dims.len()];
        low[dims.index(0, 0, 0)] = 1;
        let mut one = ReleaseSignature::default();
        one.observe(&[&g, &low], dims);
        assert_eq!(one.notice(Release::V1_1, "files"), None);
        // One frame in many without the signature is enough to stay quiet.
        sig.observe(&[&low], dims);
        assert_eq!(sig.notice(Release::V1_1, "files"), None, "{sig:?}");
    }

    #[test]
    fn pack_is_msb_first() {
        let v = [1, 0, 0, 0, 0, 0, 0, 1, 0, 1];
        assert_eq!(pack_bits(&v), vec![0b1000_0001, 0b0100_0000]);
        // Any non-zero byte counts as set.
        assert_eq!(pack_bits(&[0, 255, 0, 0, 0, 0, 0, 128]), vec![0b0100_0001]);
        assert_eq!(unpack_bits(&[0b1010_0000], 3), vec![1, 0, 1]);
        assert_eq!(unpack_bits(&[0xff], 10), vec![1, 1, 1, 1, 1, 1, 1, 1, 0, 0]);
    }

    #[test]
    fn pack_round_trip() {
        let mut state = 12345u32;
        let v: Vec<u8> = (0..1003)
            .map(|_| {
                state = state.wrapping_mul(1_103_515_245).wrapping_add(12345);
                ((state >> 16) & 1) as u8
            })
            .collect();
        let p = pack_bits(&v);
        assert_eq!(p.len(), 126);
        assert_eq!(unpack_bits(&p, v.len()), v);
        for (i, &x) in v.iter().enumerate() {
            assert_eq!((p[i / 8] >> (7 - i % 8)) & 1, x);
        }
    }

    #[test]
    fn release_shift() {
        let dims = GridDims::new(1, 2, 4);
        // v1.1 truth: column 0 = [1,2,3,4], column 1 = [5,6,7,8].
        let truth: Vec<u16> = (1..=8).collect();
        let mut v10 = truth.clone();
        Release::V1_0.from_v11(&mut v10);
        assert_eq!(v10, vec![0, 1, 2, 3, 4, 5, 6, 7]);
        let mut back = v10.clone();
        Release::V1_0.to_v11(&mut back);
        assert_eq!(back, vec![1, 2, 3, 4, 5, 6, 7, 0]);
        let mut same = truth.clone();
        Release::V1_1.to_v11(&mut same);
        assert_eq!(same, truth);
        assert_eq!(dims.len(), truth.len());
        assert_eq!("v1.0".parse::<Release>().unwrap(), Release::V1_0);
        assert_eq!("v1.1".parse::<Release>().unwrap(), Release::V1_1);
        assert!("v2".parse::<Release>().is_err());
    }

    #[test]
    fn readers_check_size() {
        let dir = tempfile::tempdir().unwrap();
        let dims = GridDims::new(8, 8, 8);
        let p = dir.path().join("x.bin");
        std::fs::write(&p, vec![0u8; 63]).unwrap();
        let e = format!("{:#}", read_packed(&p, dims).unwrap_err());
        assert!(
            e.contains("x.bin") && e.contains("expected 64 bytes for a 8x8x8 grid, found 63"),
            "{e}"
        );
        let e = format!("{:#}", read_labels_raw(&p, dims).unwrap_err());
        assert!(e.contains("expected 1024 bytes"), "{e}");
        let e = format!(
            "{:#}",
            read_packed(&dir.path().join("missing.bin"), dims).unwrap_err()
        );
        assert!(e.contains("missing.bin"), "{e}");
    }

    #[test]
    fn grid_files_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let dims = GridDims::new(8, 8, 8);
        let occ: Vec<u8> = (0..dims.len()).map(|i| (i % 3 == 0) as u8).collect();
        let p = dir.path().join("g.bin");
        write_packed(&p, &occ, dims).unwrap();
        assert_eq!(read_packed(&p, dims).unwrap(), occ);
        let lab: Vec<u16> = (0..dims.len()).map(|i| (i * 7 % 300) as u16).collect();
        let q = dir.path().join("g.label");
        write_labels_raw(&q, &lab, dims).unwrap();
        assert_eq!(read_labels_raw(&q, dims).unwrap(), lab);
        // Raw ids above 19 are not a remapped file.
        let e = format!("{:#}", read_labels_remapped(&q, dims).unwrap_err());
        assert!(e.contains("g.label") && e.contains("raw"), "{e}");
        let cls: Vec<u8> = (0..dims.len())
            .map(|i| if i % 5 == 0 { 255 } else { (i % 20) as u8 })
            .collect();
        write_labels_remapped(&q, &cls, dims).unwrap();
        assert_eq!(read_labels_remapped(&q, dims).unwrap(), cls);
        assert!(write_packed(&p, &occ[1..], dims).is_err());
    }
}
