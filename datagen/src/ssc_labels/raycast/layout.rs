//! The tracer's working layout: grids stored x-fastest then z then y with a one-voxel border, one byte
//! of flags per voxel (bit 7 = occupied, bit 6 = not yet observed, the rest marks where a walk stops)
//! and one byte of per-pass ray cache, apart so a walk's cache writes are plain stores; and the
//! reference's shell visiting order over it.

use lmsc_runtime::grid::GridDims;

pub(super) const OCC: u8 = 0x80;
pub(super) const BLOCKED: u8 = 0x40;
/// The border around the grid, and the sensor voxel during its pass: a walk that steps in ends seen.
pub(super) const EXIT: u8 = 0x20;
/// Index 0 on x, y, z: a walk that steps in going down ends seen (the reference's low-side quirk).
pub(super) const LOW: [u8; 3] = [0x10, 0x08, 0x04];
pub(super) const UNSET: u8 = 0;
pub(super) const SEEN: u8 = 1;
pub(super) const HIDDEN: u8 = 2;

/// Index of voxel (i, j, k) in the tracer's working layout (x fastest, then z, then y, with a one-voxel
/// border on every side).
#[inline]
pub(super) fn work_index(d: GridDims, i: usize, j: usize, k: usize) -> usize {
    ((j + 1) * (d.z + 2) + k + 1) * (d.x + 2) + i + 1
}

/// `[i, j, k]` of a working index (-1 and the axis length are the border).
#[cfg(test)]
pub(super) fn work_coords(d: GridDims, w: usize) -> [i32; 3] {
    // u32 division is the cheaper instruction; check_dims keeps indices below 2^31.
    let (w, wx, wz) = (w as u32, (d.x + 2) as u32, (d.z + 2) as u32);
    let row = w / wx;
    [
        (w - row * wx) as i32 - 1,
        (row / wz) as i32 - 1,
        (row % wz) as i32 - 1,
    ]
}

/// Cells in the working layout, border included.
pub(super) fn work_len(d: GridDims) -> usize {
    (d.x + 2) * (d.y + 2) * (d.z + 2)
}

/// The reference's visiting order (voxelizer.md §9.2) as columns `(i, j)`: shells from the far x-plane
/// and the two side rows inwards; within each column the reference goes up in k. Some columns come twice;
/// the second visit re-reads the shared cache.
///
/// Needs `x >= ceil(y / 2)` to cover every voxel; [`check_dims`] enforces that.
pub(super) fn for_each_shell_column(dims: GridDims, mut f: impl FnMut(usize, usize)) {
    let (nx, ny) = (dims.x, dims.y);
    for o in 0..nx.min(ny.div_ceil(2)) {
        for j in 0..ny {
            f(nx - 1 - o, j);
        }
        for j in [o, ny - 1 - o] {
            for i in 0..nx - o - 1 {
                f(i, j);
            }
        }
    }
}

/// The visiting order voxel by voxel, as working-layout indices (for tests and tools; the passes walk
/// the columns directly).
pub fn shell_order(dims: GridDims) -> Vec<u32> {
    let mut order = Vec::with_capacity(dims.len() + dims.len() / 2);
    for_each_shell_column(dims, |i, j| {
        for k in 0..dims.z {
            order.push(work_index(dims, i, j, k) as u32);
        }
    });
    order
}

/// Grids the shell order can handle (every voxel visited, indices fit in u32).
pub fn check_dims(dims: GridDims) -> anyhow::Result<()> {
    if dims.is_empty() || dims.x < dims.y.div_ceil(2) || work_len(dims) >= u32::MAX as usize / 2 {
        anyhow::bail!(
            "grid {dims} is not supported by the visibility pass: it needs x >= y/2 (the reference's \
             shell order) and fewer than 2^31 voxels, a one-voxel border included"
        );
    }
    Ok(())
}

/// Applies `f` to every (file index, working index) pair.
pub(super) fn for_each_voxel(d: GridDims, mut f: impl FnMut(usize, usize)) {
    for i in 0..d.x {
        for j in 0..d.y {
            for k in 0..d.z {
                f(d.index(i, j, k), work_index(d, i, j, k));
            }
        }
    }
}

/// One frame's working grids, both in the working layout.
pub(super) struct Grids {
    /// OCC, BLOCKED, EXIT and LOW flags.
    pub cells: Vec<u8>,
    /// The per-pass ray cache: UNSET, SEEN or HIDDEN.
    pub cache: Vec<u8>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shell_order_covers_every_voxel() {
        for dims in [
            GridDims::new(16, 16, 4),
            GridDims::new(12, 20, 3),
            GridDims::new(10, 7, 2),
        ] {
            let order = shell_order(dims);
            let mut seen = vec![0u32; work_len(dims)];
            for &v in &order {
                seen[v as usize] += 1;
            }
            for_each_voxel(dims, |_, w| assert!((1..=2).contains(&seen[w]), "{dims}"));
            assert_eq!(
                seen.iter().sum::<u32>() as usize,
                order.len(),
                "border visited"
            );
            for (w, _) in seen.iter().enumerate().filter(|c| *c.1 > 0) {
                let [i, j, k] = work_coords(dims, w);
                assert_eq!(work_index(dims, i as usize, j as usize, k as usize), w);
            }
            // The first voxel visited is the far plane's corner.
            assert_eq!(order[0] as usize, work_index(dims, dims.x - 1, 0, 0));
        }
        assert!(check_dims(GridDims::new(4, 16, 4)).is_err());
    }
}
