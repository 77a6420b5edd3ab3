//! The observed-voxel rule: no voxel the scan hit comes out empty.
//!
//! A LiDAR return is a surface, and SemanticKITTI's ground truth aggregates the scan itself, so every
//! voxel that holds a return is labelled (coarse labels pool with "any semantic wins", so the same
//! holds for a coarse voxel with any return in its block). The fine-tuned networks still call 69% of
//! the car voxels the scan hit, and 29% of the vegetation ones, empty. The rule gives such a voxel its
//! best non-empty class from the logits (the first maximum, as ONNX ArgMax and torch.argmax pick); the
//! trainer's `train::evaluate::observed_labels` is the same rule on tch tensors (README, "Observed
//! voxels").

use crate::error::{ensure, invalid, Result};
use ndarray::{ArrayView3, ArrayView4, ArrayViewMut3, Axis};

/// Relabels, in `labels` `[X/s, Y/s, Z/s]`, each empty voxel whose `s x s x s` block of `occupancy`
/// `[X, Y, Z]` holds a return, with its best non-empty class in `logits` `[C, X/s, Y/s, Z/s]`.
/// Returns how many voxels changed.
pub fn relabel_observed(
    mut labels: ArrayViewMut3<'_, u8>,
    logits: ArrayView4<'_, f32>,
    occupancy: ArrayView3<'_, u8>,
) -> Result<usize> {
    let (lx, ly, lz) = labels.dim();
    let (c, gx, gy, gz) = logits.dim();
    ensure!(
        (gx, gy, gz) == (lx, ly, lz),
        invalid!(
            "logits {:?} do not match labels {:?}",
            logits.shape(),
            labels.shape()
        )
    );
    ensure!(
        c >= 2,
        invalid!("logits hold {c} classes: the rule needs empty and at least one more")
    );
    // `hit_mask_into` refuses an occupancy grid that is not a whole multiple of the labels.
    let mut hit = Vec::new();
    hit_mask_into(occupancy, [lx, ly, lz], &mut hit)?;
    let mut changed = 0;
    for ((x, y, z), label) in labels.indexed_iter_mut() {
        if *label != 0 || hit[(x * ly + y) * lz + z] == 0 {
            continue;
        }
        let scores = logits.slice(ndarray::s![1.., x, y, z]);
        let mut best = 0;
        for (k, &v) in scores.iter().enumerate() {
            // Strictly greater: the first maximum wins.
            if v > scores[best] {
                best = k;
            }
        }
        *label = (best + 1) as u8;
        changed += 1;
    }
    Ok(changed)
}

/// Marks in `hit` (resized to `X/s * Y/s * Z/s`, C order) each voxel of the `dims` = `[X/s, Y/s, Z/s]`
/// grid whose `s x s x s` block of `occupancy` `[X, Y, Z]` holds a return (1), the others 0. The
/// native head reads it in this layout, its labels' own.
pub fn hit_mask_into(
    occupancy: ArrayView3<'_, u8>,
    dims: [usize; 3],
    hit: &mut Vec<u8>,
) -> Result<()> {
    let [lx, ly, lz] = dims;
    let (ox, oy, oz) = occupancy.dim();
    ensure!(
        lx > 0 && ly > 0 && lz > 0 && ox % lx == 0 && ox / lx * ly == oy && ox / lx * lz == oz,
        invalid!(
            "occupancy {:?} is not a whole multiple of the {dims:?} grid",
            occupancy.shape()
        )
    );
    let s = ox / lx;
    hit.clear();
    hit.resize(lx * ly * lz, 0);
    // One pass over the fine grid, a z column at a time (2 M reads at 1:1; a real scan leaves ~99% of
    // the columns empty).
    let standard = occupancy.as_standard_layout();
    let cells = standard
        .as_slice()
        .ok_or_else(|| invalid!("occupancy in standard layout is contiguous"))?;
    for (col, column) in cells.chunks_exact(oz).enumerate() {
        // A branch-free OR (vectorized), not `all`, whose early exit measured 1-3 ms a frame at 1:8.
        if column.iter().fold(0u8, |a, &v| a | v) == 0 {
            continue;
        }
        let (x, y) = (col / oy, col % oy);
        let row = ((x / s) * ly + y / s) * lz;
        for (z, _) in column.iter().enumerate().filter(|(_, &v)| v != 0) {
            hit[row + z / s] = 1;
        }
    }
    Ok(())
}

/// [`relabel_observed`] over a batch: `labels` `[N, ...]`, `logits` `[N, C, ...]`, `occupancy` `[N, ...]`.
pub fn relabel_observed_batch(
    mut labels: ndarray::ArrayViewMut4<'_, u8>,
    logits: ndarray::ArrayView5<'_, f32>,
    occupancy: ArrayView4<'_, u8>,
) -> Result<usize> {
    let n = labels.len_of(Axis(0));
    ensure!(
        logits.len_of(Axis(0)) == n && occupancy.len_of(Axis(0)) == n,
        invalid!(
            "batch sizes differ: labels {n}, logits {}, occupancy {}",
            logits.len_of(Axis(0)),
            occupancy.len_of(Axis(0))
        )
    );
    let mut changed = 0;
    for i in 0..n {
        changed += relabel_observed(
            labels.index_axis_mut(Axis(0), i),
            logits.index_axis(Axis(0), i),
            occupancy.index_axis(Axis(0), i),
        )?;
    }
    Ok(changed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array3, Array4};

    /// Logits `[3, 2, 2, 2]`: empty wins everywhere, class 2 is second at voxel 0, class 1 elsewhere.
    fn logits() -> Array4<f32> {
        Array4::from_shape_fn((3, 2, 2, 2), |(c, x, y, z)| match c {
            0 => 2.0,
            1 => 1.0,
            _ if (x, y, z) == (0, 0, 0) => 1.5,
            _ => 0.5,
        })
    }

    #[test]
    fn a_hit_voxel_takes_its_best_non_empty_class_and_the_rest_stay() {
        let mut occ = Array3::<u8>::zeros((2, 2, 2));
        occ[[0, 0, 0]] = 1;
        occ[[1, 1, 1]] = 1;
        let mut labels = Array3::<u8>::zeros((2, 2, 2));
        labels[[1, 0, 0]] = 7; // a non-empty label is never touched
        let n = relabel_observed(labels.view_mut(), logits().view(), occ.view()).unwrap();
        assert_eq!(n, 2);
        assert_eq!(labels[[0, 0, 0]], 2);
        assert_eq!(labels[[1, 1, 1]], 1);
        assert_eq!(labels[[1, 0, 0]], 7);
        assert_eq!(labels[[0, 1, 0]], 0);
    }

    #[test]
    fn a_coarse_voxel_is_hit_when_any_fine_voxel_of_its_block_is() {
        let mut occ = Array3::<u8>::zeros((4, 4, 4));
        occ[[3, 3, 3]] = 1;
        let mut labels = Array3::<u8>::zeros((2, 2, 2));
        relabel_observed(labels.view_mut(), logits().view(), occ.view()).unwrap();
        assert_eq!(
            labels.iter().copied().collect::<Vec<_>>(),
            vec![0, 0, 0, 0, 0, 0, 0, 1]
        );
    }

    #[test]
    fn mismatched_shapes_are_refused() {
        let occ = Array3::<u8>::zeros((3, 4, 4));
        let mut labels = Array3::<u8>::zeros((2, 2, 2));
        assert!(relabel_observed(labels.view_mut(), logits().view(), occ.view()).is_err());
        let occ = Array3::<u8>::zeros((4, 4, 4));
        let mut wrong = Array3::<u8>::zeros((2, 2, 1));
        assert!(relabel_observed(wrong.view_mut(), logits().view(), occ.view()).is_err());
    }
}
