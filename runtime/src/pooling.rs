//! Coarse ground truth for the 1:2, 1:4 and 1:8 heads, exactly as LMSCNet's `labels_downscale.py`
//! (`lmscnet.md` §1.6): each coarse voxel is the most frequent *semantic* class (1..19) of its s×s×s block
//! of the 1:1 grid, ignoring empty and ignore counts; else empty if any voxel is empty; else ignore. Ties go
//! to the smaller id. The 1:1 grid is pooled directly for every scale (not hierarchically).

use crate::error::{bail, invalid, Result};
use crate::grid::{GridDims, Scale, IGNORE_LABEL, NUM_CLASSES};

/// Histogram bucket of each label value: 0..19 as is, 255 -> 20, anything else -> 21 (invalid input).
static BUCKET: [u8; 256] = build_buckets();
const IGNORE_BUCKET: usize = NUM_CLASSES;
const BAD_BUCKET: usize = NUM_CLASSES + 1;

const fn build_buckets() -> [u8; 256] {
    let mut b = [BAD_BUCKET as u8; 256];
    let mut i = 0;
    while i < NUM_CLASSES {
        b[i] = i as u8;
        i += 1;
    }
    b[IGNORE_LABEL as usize] = IGNORE_BUCKET as u8;
    b
}

/// The pooled label of one block histogram (indexed by [`BUCKET`]).
#[inline]
fn block_label(counts: &[u32; NUM_CLASSES + 2]) -> u8 {
    let (mut best, mut best_n) = (0usize, 0u32);
    for (c, &n) in counts.iter().enumerate().take(NUM_CLASSES).skip(1) {
        // Ascending ids and a strict `>` give ties to the smaller id.
        if n > best_n {
            best = c;
            best_n = n;
        }
    }
    if best_n > 0 {
        best as u8
    } else if counts[0] > 0 {
        0
    } else {
        IGNORE_LABEL
    }
}

/// Pools a remapped 1:1 label grid (classes 0..19 and 255, file layout, invalid already set to 255) to
/// `scale`. Returns the coarse grid in file layout.
pub fn pool_labels(labels: &[u8], dims: GridDims, scale: Scale) -> Result<Vec<u8>> {
    if labels.len() != dims.len() {
        bail!(invalid!(
            "cannot pool: a {dims} grid has {} voxels, the label grid has {}",
            dims.len(),
            labels.len()
        ));
    }
    let coarse = dims.at(scale)?;
    let s = scale.factor();
    if s == 1 {
        check_values(labels)?;
        return Ok(labels.to_vec());
    }
    let mut out = vec![IGNORE_LABEL; coarse.len()];
    let bad = match s {
        2 => pool_fixed::<2>(labels, dims, coarse, &mut out),
        4 => pool_fixed::<4>(labels, dims, coarse, &mut out),
        _ => pool_fixed::<8>(labels, dims, coarse, &mut out),
    };
    if bad {
        check_values(labels)?;
    }
    Ok(out)
}

/// Pools with a compile-time block edge `S` (so the per-run loops unroll); returns whether any value was
/// outside 0..19/255. Uniform blocks, most of a real grid, skip the histogram.
fn pool_fixed<const S: usize>(
    labels: &[u8],
    dims: GridDims,
    coarse: GridDims,
    out: &mut [u8],
) -> bool {
    let mut bad = false;
    let mut counts = [0u32; NUM_CLASSES + 2];
    let x_stride = dims.y * dims.z;
    for cx in 0..coarse.x {
        for cy in 0..coarse.y {
            for cz in 0..coarse.z {
                let base = dims.index(cx * S, cy * S, cz * S);
                let first = labels[base];
                let mut uniform = true;
                for dx in 0..S {
                    for dy in 0..S {
                        let start = base + dx * x_stride + dy * dims.z;
                        for &v in &labels[start..start + S] {
                            uniform &= v == first;
                        }
                    }
                }
                out[coarse.index(cx, cy, cz)] = if uniform {
                    bad |= BUCKET[first as usize] as usize == BAD_BUCKET;
                    first
                } else {
                    for dx in 0..S {
                        for dy in 0..S {
                            let start = base + dx * x_stride + dy * dims.z;
                            for &v in &labels[start..start + S] {
                                counts[BUCKET[v as usize] as usize] += 1;
                            }
                        }
                    }
                    bad |= counts[BAD_BUCKET] != 0;
                    let l = block_label(&counts);
                    counts = [0; NUM_CLASSES + 2];
                    l
                };
            }
        }
    }
    bad
}

fn check_values(labels: &[u8]) -> Result<()> {
    if let Some((i, &v)) = labels
        .iter()
        .enumerate()
        .find(|(_, &v)| BUCKET[v as usize] as usize == BAD_BUCKET)
    {
        bail!(invalid!(
            "label grid voxel {i} holds {v}; expected training classes 0..{} or {IGNORE_LABEL} \
             (remap raw ids with labels::remap first)",
            NUM_CLASSES - 1
        ));
    }
    Ok(())
}

/// The invalid mask that goes with a pooled grid: 1 where the pooled label is ignore (`.invalid_1_X`).
pub fn pool_invalid(pooled: &[u8]) -> Vec<u8> {
    pooled.iter().map(|&l| (l == IGNORE_LABEL) as u8).collect()
}

/// One coarse scale of the ground truth, as LMSCNet's `.label_1_X` / `.invalid_1_X` pair.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pooled {
    pub scale: Scale,
    pub labels: Vec<u8>,
    pub invalid: Vec<u8>,
}

/// Coarse labels and invalid masks for 1:2, 1:4 and 1:8, in that order.
pub fn pool_all(labels: &[u8], dims: GridDims) -> Result<Vec<Pooled>> {
    Scale::ALL[1..]
        .iter()
        .map(|&scale| {
            let l = pool_labels(labels, dims, scale)?;
            Ok(Pooled {
                scale,
                invalid: pool_invalid(&l),
                labels: l,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2x2x2 grid (one 1:2 block) holding `vals` in file order.
    fn block(vals: [u8; 8]) -> u8 {
        pool_labels(&vals, GridDims::new(2, 2, 2), Scale::S1_2).unwrap()[0]
    }

    #[test]
    fn majority_rules() {
        // A single semantic voxel beats any number of empty / ignore voxels.
        assert_eq!(block([0, 0, 0, 0, 255, 255, 0, 7]), 7);
        // Most frequent semantic class wins.
        assert_eq!(block([3, 9, 9, 3, 9, 0, 0, 0]), 9);
        // Ties go to the smaller id, whatever the order.
        assert_eq!(block([12, 12, 4, 4, 0, 0, 0, 0]), 4);
        assert_eq!(block([4, 12, 12, 4, 255, 255, 255, 255]), 4);
        // No semantic class: empty if any empty.
        assert_eq!(block([255, 255, 255, 255, 255, 255, 255, 0]), 0);
        // All ignore -> ignore.
        assert_eq!(block([255; 8]), 255);
        assert_eq!(block([0; 8]), 0);
    }

    #[test]
    fn pools_each_block_and_scale_directly() {
        // 8x8x8 grid of 0 with a few voxels set; check block placement in file layout.
        let d = GridDims::new(8, 8, 8);
        let mut g = vec![0u8; d.len()];
        g[d.index(7, 0, 1)] = 5; // coarse 1:2 block (3, 0, 0)
        g[d.index(2, 5, 6)] = 19; // block (1, 2, 3)
        for x in 4..8 {
            for y in 4..8 {
                for z in 0..4 {
                    g[d.index(x, y, z)] = 255;
                }
            }
        }
        let c2 = d.at(Scale::S1_2).unwrap();
        let p2 = pool_labels(&g, d, Scale::S1_2).unwrap();
        assert_eq!(p2[c2.index(3, 0, 0)], 5);
        assert_eq!(p2[c2.index(1, 2, 3)], 19);
        assert_eq!(p2[c2.index(2, 2, 0)], 255);
        assert_eq!(p2[c2.index(3, 3, 1)], 255);
        assert_eq!(p2[c2.index(3, 3, 2)], 0);
        assert_eq!(p2.iter().filter(|&&v| v == 255).count(), 8);
        let inv = pool_invalid(&p2);
        assert_eq!(inv.iter().map(|&v| v as usize).sum::<usize>(), 8);
        // 1:8 pools the 1:1 grid directly: both classes occur once, tie -> 5.
        assert_eq!(pool_labels(&g, d, Scale::S1_8).unwrap(), vec![5]);
        let p4 = pool_labels(&g, d, Scale::S1_4).unwrap();
        let c4 = d.at(Scale::S1_4).unwrap();
        assert_eq!(p4[c4.index(1, 1, 0)], 255);
        assert_eq!(p4[c4.index(1, 0, 0)], 5);
        let all = pool_all(&g, d).unwrap();
        assert_eq!(all.len(), 3);
        assert_eq!(
            (all[0].scale, &all[0].labels, &all[0].invalid),
            (Scale::S1_2, &p2, &inv)
        );
    }

    #[test]
    fn rejects_raw_ids_and_bad_sizes() {
        let d = GridDims::new(2, 2, 2);
        let e = format!(
            "{:#}",
            pool_labels(&[0, 0, 40, 0, 0, 0, 0, 0], d, Scale::S1_2).unwrap_err()
        );
        assert!(e.contains("voxel 2 holds 40"), "{e}");
        assert!(pool_labels(&[0; 7], d, Scale::S1_2).is_err());
        assert!(pool_labels(&[0; 8], d, Scale::S1_4).is_err());
    }
}
