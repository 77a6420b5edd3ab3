//! OctoMap `.bt` files of a completion's occupied voxels, byte for byte as liboctomap's
//! `OcTree::writeBinary` writes the same occupied cells (checked against the real library in
//! `runtime/tests/nav_octomap.rs`). Readers: `octovis`, `octomap_server`, `OcTree::readBinary`.
//!
//! # Layout
//!
//! ```text
//! # Octomap OcTree binary file
//! # (feel free to add / change comments, but leave the first line as it is!)
//! #
//! id OcTree
//! size N          (nodes in the tree: root, inner nodes, leaves)
//! res R           (leaf edge in metres, printed like C++'s `ostream << double`: 6 significant digits)
//! data
//! <tree>          (the binary encoding of `octree.rs`; nothing when no voxel is occupied)
//! ```
//!
//! # Geometry
//!
//! OctoMap has no origin of its own: leaf cell k on an axis spans `[(k - 32768) R, (k - 32767) R)`, so
//! cells sit on multiples of R from 0 m. A voxel maps onto whole cells only where the grid's origin is a
//! multiple of R; the leaf edge is therefore the voxel size where that holds (1:1 and 1:2 of KITTI's
//! grid, origin z -2.0 m), else the largest `voxel_size / 2^n` (n <= 3) where it does (0.4 m at 1:4 and
//! 1:8), each voxel then filling `(2^n)^3` cells. The tree is in the grid frame.

use super::octree::{self, morton};
use super::LabelView;
use crate::embed::SceneCompletion;
use crate::error::{ensure, invalid, unsupported};
use crate::fsutil::write_atomic;
use crate::Result;
use std::path::Path;

/// First line of every `.bt` file; liboctomap refuses files without it.
pub const HEADER: &str = "# Octomap OcTree binary file";

/// Key of the cell just above 0 m on every axis (OctoMap's `tree_max_val`).
const KEY_ZERO: i64 = 1 << 15;
/// Cells a file may hold before pruning: a bound on memory for a hostile geometry (about 130 MB).
const MAX_CELLS: usize = 1 << 24;
/// Largest split of a voxel into cells per axis, as a power of two.
const MAX_SPLIT_LOG2: u32 = 3;

/// Which voxels go into the tree.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OctomapOptions {
    /// Classes written as occupied; `None`: every non-empty voxel (what blocks a 3D planner).
    pub classes: Option<Vec<u8>>,
}

/// What a written tree holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OctomapStats {
    /// Leaf edge in metres, as the file states it.
    pub resolution: f64,
    /// Leaf cells per voxel edge (1, or 2^n where the origin needs finer cells).
    pub split: usize,
    /// Voxels written.
    pub voxels: usize,
    /// Occupied leaf cells before pruning (`voxels * split^3`).
    pub cells: usize,
    /// Occupied leaves after pruning (a pruned leaf stands for 8^k cells).
    pub leaves: usize,
    /// Nodes in the tree.
    pub nodes: usize,
}

/// Writes the occupied voxels of `c` to `path` as an OctoMap `.bt` file, atomically.
pub fn write_octomap(
    c: &SceneCompletion,
    options: &OctomapOptions,
    path: &Path,
) -> Result<OctomapStats> {
    let (bytes, stats) = encode(LabelView::from(c), options)?;
    write_atomic(path, &bytes)?;
    Ok(stats)
}

/// The `.bt` file's bytes.
pub fn encode(v: LabelView<'_>, options: &OctomapOptions) -> Result<(Vec<u8>, OctomapStats)> {
    v.check()?;
    let mut wanted = [false; 256];
    match &options.classes {
        Some(list) => list.iter().for_each(|&c| wanted[c as usize] = true),
        None => wanted[1..].fill(true),
    }
    let (resolution, text, split, offset) = cells_of(&v)?;
    let d = v.dims;
    let voxels = v.labels.iter().filter(|&&c| wanted[c as usize]).count();
    let cells = voxels.saturating_mul(split.pow(3));
    ensure!(
        cells <= MAX_CELLS,
        invalid!(
            "the OctoMap would hold {cells} cells ({voxels} voxels of {split}^3 cells of {text} m); at \
             most {MAX_CELLS} are written"
        )
    );
    let mut codes = Vec::with_capacity(cells);
    for (n, &c) in v.labels.iter().enumerate() {
        if !wanted[c as usize] {
            continue;
        }
        let idx = [n / (d.y * d.z), (n / d.z) % d.y, n % d.z];
        let base: [i64; 3] =
            std::array::from_fn(|a| KEY_ZERO + offset[a] + (idx[a] * split) as i64);
        for sx in 0..split {
            for sy in 0..split {
                for sz in 0..split {
                    let k = [
                        base[0] + sx as i64,
                        base[1] + sy as i64,
                        base[2] + sz as i64,
                    ];
                    // In range: cells_of checked the whole grid's extent.
                    codes.push(morton(k.map(|k| k as u16)));
                }
            }
        }
    }
    let tree = octree::encode(codes);
    let mut bytes = format!(
        "{HEADER}\n# (feel free to add / change comments, but leave the first line as it is!)\n#\n\
         id OcTree\nsize {}\nres {text}\ndata\n",
        tree.nodes
    )
    .into_bytes();
    bytes.extend_from_slice(&tree.bytes);
    let stats = OctomapStats {
        resolution,
        split,
        voxels,
        cells,
        leaves: tree.leaves,
        nodes: tree.nodes,
    };
    Ok((bytes, stats))
}

/// The leaf edge (as the file states it, and its text), the cells per voxel edge, and the grid origin in
/// cells per axis; errors when no split up to 2^3 puts the origin on OctoMap's cells, or the grid reaches
/// past the tree's 65536 cells per axis.
fn cells_of(v: &LabelView<'_>) -> Result<(f64, String, usize, [i64; 3])> {
    for n in 0..=MAX_SPLIT_LOG2 {
        let split = 1usize << n;
        let text = c_double(v.voxel_size as f64 / split as f64);
        let res: f64 = text
            .parse()
            .map_err(|_| invalid!("resolution {text} does not parse back"))?;
        let cells = v.origin.map(|o| o as f64 / res);
        if cells.iter().any(|c| (c - c.round()).abs() > 1e-3) {
            continue;
        }
        let offset = cells.map(|c| c.round() as i64);
        let dims = [v.dims.x, v.dims.y, v.dims.z];
        for a in 0..3 {
            let lo = KEY_ZERO + offset[a];
            let hi = lo + (dims[a] * split) as i64 - 1;
            ensure!(
                lo >= 0 && hi < 1 << octree::TREE_DEPTH,
                invalid!(
                    "the grid spans cells {lo}..={hi} on axis {a} at {text} m, beyond the 0..65535 an \
                     OctoMap holds: its origin {:?} is too far from 0",
                    v.origin
                )
            );
        }
        return Ok((res, text, split, offset));
    }
    Err(unsupported!(
        "grid origin {:?} m is not a whole number of {} m voxels, nor of any half, quarter or eighth of \
         one: OctoMap cells start at 0 m on every axis, so these voxels cannot be written as cells",
        v.origin,
        v.voxel_size
    ))
}

/// `v` as C++ streams print a double by default (`%g`, 6 significant digits): what liboctomap writes
/// after `res`.
pub fn c_double(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let sci = format!("{v:.5e}");
    let (mantissa, exp) = sci.split_once('e').unwrap_or((&sci, "0"));
    let exp: i32 = exp.parse().unwrap_or(0);
    let trim = |s: String| {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    };
    if !(-4..6).contains(&exp) {
        let sign = if exp < 0 { '-' } else { '+' };
        format!("{}e{sign}{:02}", trim(mantissa.to_string()), exp.abs())
    } else {
        trim(format!("{v:.*}", (5 - exp) as usize))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridDims;

    fn view(labels: &[u8], dims: GridDims, voxel_size: f32, origin: [f32; 3]) -> LabelView<'_> {
        LabelView {
            dims,
            voxel_size,
            origin,
            labels,
        }
    }

    #[test]
    fn resolutions_print_as_cpp_streams_print_them() {
        for (v, s) in [
            (0.2, "0.2"),
            (0.4, "0.4"),
            (1.6, "1.6"),
            (0.05, "0.05"),
            (0.2f32 as f64, "0.2"),
            (123456.0, "123456"),
            (1234567.0, "1.23457e+06"),
            (0.0001, "0.0001"),
            (0.00001234, "1.234e-05"),
            (2.0, "2"),
        ] {
            assert_eq!(c_double(v), s, "{v}");
        }
    }

    #[test]
    fn the_header_and_the_split_follow_the_grid_origin() {
        let dims = GridDims::new(2, 2, 2);
        let mut labels = vec![0u8; 8];
        labels[dims.index(1, 0, 1)] = 9;
        labels[dims.index(0, 1, 0)] = 13;
        let (bytes, s) = encode(
            view(&labels, dims, 0.2, [0.0, -25.6, -2.0]),
            &Default::default(),
        )
        .unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(
            text.starts_with(&format!("{HEADER}\n# (feel free")),
            "{text}"
        );
        assert!(
            text.contains("\n#\nid OcTree\nsize 18\nres 0.2\ndata\n"),
            "{text}"
        );
        assert_eq!((s.split, s.voxels, s.cells, s.leaves), (1, 2, 2, 2));
        // 1:8 of KITTI's grid: -2.0 m is no multiple of 1.6 m but five of 0.4 m.
        let (_, s) = encode(
            view(&labels, dims, 1.6, [0.0, -25.6, -2.0]),
            &Default::default(),
        )
        .unwrap();
        assert_eq!((s.resolution, s.split, s.cells), (0.4, 4, 128));
        // Only road: one voxel.
        let only = OctomapOptions {
            classes: Some(vec![9]),
        };
        let (_, s) = encode(view(&labels, dims, 0.2, [0.0, 0.0, 0.0]), &only).unwrap();
        assert_eq!(s.voxels, 1);
        // Nothing occupied: size 0 and no tree.
        let (bytes, s) = encode(view(&[0; 8], dims, 0.2, [0.0; 3]), &Default::default()).unwrap();
        assert!(bytes.ends_with(b"size 0\nres 0.2\ndata\n"));
        assert_eq!(s.nodes, 0);
    }

    #[test]
    fn unplaceable_grids_are_refused() {
        let dims = GridDims::new(2, 2, 2);
        let labels = [1u8; 8];
        let e = encode(
            view(&labels, dims, 0.2, [0.03, 0.0, 0.0]),
            &Default::default(),
        )
        .unwrap_err();
        assert!(matches!(e, crate::Error::Unsupported(_)), "{e}");
        let e = encode(
            view(&labels, dims, 0.2, [7000.0, 0.0, 0.0]),
            &Default::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("beyond the 0..65535"), "{e}");
        let e = encode(view(&labels[..7], dims, 0.2, [0.0; 3]), &Default::default()).unwrap_err();
        assert!(matches!(e, crate::Error::InvalidInput(_)), "{e}");
    }
}
