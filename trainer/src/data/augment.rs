//! Flips and crops applied identically to the input and to every label scale, so they stay aligned.

use super::dataset::Sample;
use anyhow::{ensure, Result};
use lmsc_runtime::grid::{GridDims, Scale};
use rand::Rng;

/// The reference's `data_augmentation_3Dflips`: none, x (forward), y (lateral) or both, each 1/4.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Flip {
    pub x: bool,
    pub y: bool,
}

impl Flip {
    pub fn random(rng: &mut impl Rng) -> Flip {
        let c: u8 = rng.random_range(0..4);
        Flip {
            x: c & 1 == 1,
            y: c & 2 == 2,
        }
    }
}

/// Mirrors a file-layout grid along x and/or y (z, the height, is never flipped).
pub fn flip_grid<T: Copy>(grid: &mut [T], dims: GridDims, flip: Flip) {
    let (nx, ny, nz) = (dims.x, dims.y, dims.z);
    if flip.y {
        for x in 0..nx {
            for y in 0..ny / 2 {
                let (a, b) = (dims.index(x, y, 0), dims.index(x, ny - 1 - y, 0));
                for z in 0..nz {
                    grid.swap(a + z, b + z);
                }
            }
        }
    }
    if flip.x {
        let row = ny * nz;
        for x in 0..nx / 2 {
            let (a, b) = (x * row, (nx - 1 - x) * row);
            let (lo, hi) = grid.split_at_mut(b);
            lo[a..a + row].swap_with_slice(&mut hi[..row]);
        }
    }
}

/// Cuts the x-y window `[x0, x0+sx) x [y0, y0+sy)` (full height) out of a file-layout grid.
pub fn crop_grid<T: Copy>(
    grid: &[T],
    dims: GridDims,
    x0: usize,
    y0: usize,
    sx: usize,
    sy: usize,
) -> Vec<T> {
    let mut out = Vec::with_capacity(sx * sy * dims.z);
    for x in x0..x0 + sx {
        let start = dims.index(x, y0, 0);
        out.extend_from_slice(&grid[start..start + sy * dims.z]);
    }
    out
}

/// A random x-y crop of `side` voxels: the offset is a multiple of 8 so the 1:8 labels crop exactly.
pub fn random_crop(sample: &Sample, side: usize, rng: &mut impl Rng) -> Result<Sample> {
    informed_crop(sample, side, 1, None, rng)
}

/// What makes one candidate crop better than another.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum CropFocus {
    /// The most labelled (non-empty, valid) voxels: mostly road, terrain and vegetation, which fill
    /// whole crops, so a small object class lands in few of them.
    #[default]
    Labelled,
    /// Each labelled voxel counts by ENet's `1 / ln(1.02 + q_c)` of its class's share `q_c` of the
    /// training frames' labelled voxels: crops holding cars, poles and trunks win more often, while
    /// the loss stays as it is (loss weights cost occupancy IoU; README, "Real data").
    Rare,
}

/// [`CropFocus::Rare`]'s per-class scores from the training frames' class counts (empty scores 0).
pub fn rare_scores(counts: &[u64; 20]) -> [f32; 20] {
    let labelled = counts[1..].iter().sum::<u64>().max(1) as f64;
    let mut s = [0f32; 20];
    for (c, n) in counts.iter().enumerate().skip(1) {
        s[c] = (1.0 / (1.02 + *n as f64 / labelled).ln()) as f32;
    }
    s
}

/// The crop with the highest score among `candidates` random ones: the count of labelled (non-empty,
/// valid) 1:1 voxels, or with `scores` their sum of per-class scores. A real scan's labels crowd near
/// the sensor and a random crop is often nearly all empty or invalid space, so choosing among a few
/// gives each costly training step more to learn from; 1 is a plain random crop.
pub fn informed_crop(
    sample: &Sample,
    side: usize,
    candidates: usize,
    scores: Option<&[f32; 20]>,
    rng: &mut impl Rng,
) -> Result<Sample> {
    let d = sample.dims;
    ensure!(
        side.is_multiple_of(8) && side > 0,
        "crop size {side} must be a positive multiple of 8"
    );
    if side >= d.x && side >= d.y {
        return Ok(sample.clone());
    }
    let (sx, sy) = (side.min(d.x), side.min(d.y));
    let score = |l: u8| match scores {
        _ if l == 0 || l == lmsc_runtime::grid::IGNORE_LABEL => 0.0,
        None => 1.0,
        Some(s) => s.get(l as usize).copied().unwrap_or(0.0),
    };
    let labelled = |x0: usize, y0: usize| {
        let fine = &sample.labels[0];
        (x0..x0 + sx)
            .map(|x| {
                let start = d.index(x, y0, 0);
                fine[start..start + sy * d.z]
                    .iter()
                    .map(|&l| score(l))
                    .sum::<f32>()
            })
            .sum::<f32>()
    };
    let mut best = (0, 0, 0.0);
    for k in 0..candidates.max(1) {
        let x0 = 8 * rng.random_range(0..=(d.x - sx) / 8);
        let y0 = 8 * rng.random_range(0..=(d.y - sy) / 8);
        if candidates <= 1 {
            best = (x0, y0, 0.0);
            break;
        }
        let n = labelled(x0, y0);
        if k == 0 || n > best.2 {
            best = (x0, y0, n);
        }
    }
    let (x0, y0, _) = best;
    let dims = GridDims::new(sx, sy, d.z);
    let occupancy = crop_grid(&sample.occupancy, d, x0, y0, sx, sy);
    let mut labels = Vec::new();
    for (scale, l) in Scale::ALL.iter().zip(&sample.labels) {
        let f = scale.factor();
        labels.push(crop_grid(l, d.at(*scale)?, x0 / f, y0 / f, sx / f, sy / f));
    }
    Ok(Sample {
        dims,
        occupancy,
        labels,
    })
}

/// Flips the whole sample consistently.
pub fn flip_sample(sample: &mut Sample, flip: Flip) -> Result<()> {
    let d = sample.dims;
    flip_grid(&mut sample.occupancy, d, flip);
    for (scale, l) in Scale::ALL.iter().zip(sample.labels.iter_mut()) {
        flip_grid(l, d.at(*scale)?, flip);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::pooling::pool_labels;
    use rand::SeedableRng;

    /// A sample whose labels are the pooled occupancy, so alignment can be checked after any transform.
    fn sample(dims: GridDims, seed: u64) -> Sample {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let occupancy: Vec<u8> = (0..dims.len())
            .map(|_| (rng.random::<f32>() < 0.1) as u8)
            .collect();
        let fine: Vec<u8> = occupancy.iter().map(|&o| o * 3).collect();
        let mut labels = vec![fine.clone()];
        for s in &Scale::ALL[1..] {
            labels.push(pool_labels(&fine, dims, *s).unwrap());
        }
        Sample {
            dims,
            occupancy,
            labels,
        }
    }

    fn assert_aligned(s: &Sample) {
        let fine: Vec<u8> = s.occupancy.iter().map(|&o| o * 3).collect();
        assert_eq!(s.labels[0], fine);
        for (i, sc) in Scale::ALL.iter().enumerate().skip(1) {
            assert_eq!(
                s.labels[i],
                pool_labels(&fine, s.dims, *sc).unwrap(),
                "scale {sc}"
            );
        }
    }

    #[test]
    fn flips_keep_input_and_every_label_scale_aligned() {
        let dims = GridDims::new(32, 16, 8);
        for (x, y) in [(true, false), (false, true), (true, true)] {
            let mut s = sample(dims, 1);
            let before = s.occupancy.clone();
            flip_sample(&mut s, Flip { x, y }).unwrap();
            assert_ne!(s.occupancy, before);
            assert_aligned(&s);
            // Exact mirror: voxel (i, j, k) moved to its mirrored position.
            let (i, j, k) = (3, 5, 2);
            let (mi, mj) = (if x { 31 - i } else { i }, if y { 15 - j } else { j });
            assert_eq!(
                s.occupancy[dims.index(mi, mj, k)],
                before[dims.index(i, j, k)]
            );
            flip_sample(&mut s, Flip { x, y }).unwrap();
            assert_eq!(s.occupancy, before, "a flip is its own inverse");
        }
    }

    #[test]
    fn crops_keep_every_scale_aligned() {
        let s = sample(GridDims::new(64, 48, 8), 2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..5 {
            let c = random_crop(&s, 16, &mut rng).unwrap();
            let b = informed_crop(&s, 16, 4, None, &mut rng).unwrap();
            assert_aligned(&b);
            assert_eq!(c.dims, GridDims::new(16, 16, 8));
            assert_eq!(c.labels[3].len(), 2 * 2);
            assert_aligned(&c);
        }
        assert!(random_crop(&s, 12, &mut rng).is_err());
        assert!(informed_crop(&s, 12, 4, None, &mut rng).is_err());
    }

    #[test]
    fn informed_crops_find_the_labelled_corner() {
        let d = GridDims::new(64, 64, 8);
        let mut fine = vec![0u8; d.len()];
        for x in 48..64 {
            for y in 48..64 {
                fine[d.index(x, y, 0)] = 3;
            }
        }
        let s = labelled_only(d, fine);
        let hits = |c: &Sample| c.labels[0].iter().filter(|&&l| l == 3).count();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (mut plain, mut informed) = (0, 0);
        for _ in 0..20 {
            plain += (hits(&random_crop(&s, 16, &mut rng).unwrap()) > 0) as usize;
            let c = informed_crop(&s, 16, 64, None, &mut rng).unwrap();
            assert_aligned_labels(&c);
            informed += (hits(&c) > 0) as usize;
        }
        assert_eq!(
            informed, 20,
            "64 candidates always find the labelled corner"
        );
        assert!(
            plain < 10,
            "plain random crops found it {plain} times in 20"
        );
    }

    #[test]
    fn rare_focus_prefers_the_crop_with_the_rare_class() {
        // One corner holds a road (9) of 256 voxels, the opposite one a car (1) of 32.
        let d = GridDims::new(64, 64, 8);
        let mut fine = vec![0u8; d.len()];
        for x in 0..16 {
            for y in 0..16 {
                fine[d.index(x, y, 0)] = 9;
            }
        }
        for x in 48..52 {
            for y in 48..52 {
                for z in 0..2 {
                    fine[d.index(x, y, z)] = 1;
                }
            }
        }
        let s = labelled_only(d, fine);
        let mut counts = [0u64; 20];
        counts[9] = 1000;
        counts[1] = 50;
        let scores = rare_scores(&counts);
        // Shares 95% and 5%: ENet's weights 1.5 and 15.3.
        assert!(scores[1] > 10.0 * scores[9], "{scores:?}");
        assert_eq!(scores[0], 0.0);
        let has = |c: &Sample, l: u8| c.labels[0].contains(&l);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..10 {
            assert!(has(&informed_crop(&s, 16, 64, None, &mut rng).unwrap(), 9));
            let c = informed_crop(&s, 16, 64, Some(&scores), &mut rng).unwrap();
            assert!(has(&c, 1), "the car corner wins under rare focus");
            assert_aligned_labels(&c);
        }
    }

    /// A sample with these 1:1 labels, the coarse ones pooled from them, and an empty input.
    fn labelled_only(d: GridDims, fine: Vec<u8>) -> Sample {
        let mut labels = vec![fine.clone()];
        for sc in &Scale::ALL[1..] {
            labels.push(pool_labels(&fine, d, *sc).unwrap());
        }
        Sample {
            dims: d,
            occupancy: vec![0; d.len()],
            labels,
        }
    }

    /// Coarse labels are the pooled fine ones after the crop.
    fn assert_aligned_labels(s: &Sample) {
        for (i, sc) in Scale::ALL.iter().enumerate().skip(1) {
            assert_eq!(s.labels[i], pool_labels(&s.labels[0], s.dims, *sc).unwrap());
        }
    }
}
