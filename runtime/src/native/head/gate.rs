//! Coarse-to-fine gating of the fused 1:1 head: which voxels each of its convolutions must compute.
//!
//! Why: at 1:1 about 6% of the grid comes out occupied, and the fused coarse heads ([`super::Prior`])
//! already say where. A block of [`BLOCK`] voxels along y in one (z, x) row is *seeded* when a voxel
//! of it was hit by the scan (so the observed-voxel rule never loses one) or lies in a coarse voxel
//! whose best non-empty class scores within [`GateRule::threshold`] of empty. The seeds grown by
//! [`GateRule::margin`] voxels are the class convolution's set; each earlier convolution's set is the
//! set of every later one that reads it, grown by the reading convolution's radius (for the Winograd
//! kernels, by the whole F(4,3) tile a read reaches, `4d` along y). Every value a computed voxel
//! reads is then one this call wrote, never a previous frame's scratch, so on the final set the
//! labels equal the ungated head's bit for bit ([`GateRule::exact`]). Voxels outside it are labelled
//! empty. An opt-in lean rule ([`GateRule::lean`]) grows the earlier convolutions' sets by at most
//! a voxel and writes zeros where their readers would read past that, so a call still reads only
//! what it wrote; its labels differ from the ungated head's on ~0.04% of voxels.
//!
//! Sets are bit rows: one `u64` per (x, z) row, bit `b` for y in `[b * BLOCK, (b + 1) * BLOCK)`, so a
//! row holds at most 64 blocks ([`MAX_Y`] voxels); a wider grid runs ungated.

use super::HeadAlgo;
use crate::native::par::*;

/// Voxels along y per block: one Winograd F(4,3) tile at dilation 1. Measured against 8 (one AVX2
/// vector) on 8 real frames (docs/performance.md, "Gated 1:1 head"): the class set shrinks by a
/// quarter and conv0's by a tenth, the gated 1:1 time by ~10%; the cost is the widest gated row, 256
/// voxels, which SemanticKITTI's grid fills exactly.
pub const BLOCK: usize = 4;
/// The widest y row a gate covers.
pub const MAX_Y: usize = 64 * BLOCK;

/// What the gate keeps, from measurement on real frames (docs/performance.md, "Gated 1:1 head").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GateRule {
    /// Voxels the seeds grow by in z, x and y before the class convolution's set.
    pub margin: usize,
    /// A coarse voxel seeds when `max(non-empty) - empty > -threshold` in its prior (log-probabilities).
    pub threshold: f32,
    /// `None`: exact, every earlier convolution's set grown by its reader's whole reach, so the set's
    /// labels are the ungated head's bit for bit. `Some(r)`: lean, the branches' first convolutions
    /// and conv0 grown by at most `r` voxels (z and x; along y what that reach needs), and the
    /// voxels their readers would read past that written as zeros, as if the features were zero
    /// there (Winograd head only; the direct head stays exact).
    pub lean: Option<usize>,
}

impl GateRule {
    /// The default: exact sets, on which the labels are the ungated head's bit for bit.
    pub const fn exact() -> GateRule {
        // Measured on sequence 00's ten frames: margin 1, threshold 0 kept 99.998% of the labels
        // with 16% of the grid labelled (margin 2, threshold 4: 100%, but 51% and no speed-up).
        // Margin 0 was faster again but cost 0.24 IoU points on the eval frames (performance.md).
        GateRule {
            margin: 1,
            threshold: 0.0,
            lean: None,
        }
    }
}

impl Default for GateRule {
    /// [`GateRule::exact`]. Lean by 1 was measured too (docs/performance.md, "Lean gate"): on 20 real
    /// frames 0.95-0.98x the exact rule's 1:1 time, labels 99.964% as the ungated head's, so not
    /// worth giving up bit-identical labels by default.
    fn default() -> Self {
        GateRule::exact()
    }
}

/// Logit written for every class but empty (which gets 0) at a voxel the gate skipped: empty wins
/// an arg-max or a softmax there.
pub const SKIPPED_LOGIT: f32 = -1.0e4;

/// The per-convolution sets of one call, `[X][Z]` bit rows each.
#[derive(Default, Clone, Debug)]
pub struct Sets {
    pub(crate) nz: usize,
    pub(crate) nx: usize,
    pub(crate) nyb: usize,
    /// conv0's output.
    pub(crate) x0: Vec<u64>,
    /// Each branch's first convolution's output.
    pub(crate) t: Vec<Vec<u64>>,
    /// Every branch's second convolution's output (the residual sum).
    pub(crate) sum: Vec<u64>,
    /// The class convolution's (the labels computed).
    pub(crate) classes: Vec<u64>,
    /// Lean rule only: blocks of conv0's output that are read but not computed, written as zeros.
    pub(crate) x0_zero: Vec<u64>,
    /// Lean rule only: the same per branch for its first convolution's output.
    pub(crate) t_zero: Vec<Vec<u64>>,
}

/// Whether row mask `m` has a block holding a voxel of `[y0, y1)` (`y0 < y1`).
#[inline(always)]
pub(crate) fn any(m: u64, y0: usize, y1: usize) -> bool {
    let (a, b) = (y0 / BLOCK, (y1 - 1) / BLOCK);
    let width = b - a + 1;
    let bits = if width >= 64 {
        u64::MAX
    } else {
        ((1u64 << width) - 1) << a
    };
    m & bits != 0
}

/// y radius, in voxels, of the inputs a convolution of dilation `d` reads for one output.
fn reach_y(algo: HeadAlgo, d: usize) -> usize {
    match algo {
        HeadAlgo::Direct => d,
        // A tile's outputs y0 + k d (k < 4) read y0 - d ..= y0 + 4d.
        HeadAlgo::Winograd => 4 * d,
    }
}

impl Sets {
    /// Fraction of the grid's blocks in the class convolution's set.
    pub fn active_fraction(&self) -> f64 {
        fraction(&self.classes, self.nz * self.nx * self.nyb)
    }

    /// Fraction of the grid's blocks conv0 computes (the largest set).
    pub fn x0_fraction(&self) -> f64 {
        fraction(&self.x0, self.nz * self.nx * self.nyb)
    }

    /// Whether voxel (z, x, y) is in the class convolution's set.
    pub fn is_active(&self, z: usize, x: usize, y: usize) -> bool {
        self.classes[x * self.nz + z] >> (y / BLOCK) & 1 == 1
    }

    /// Builds every set from the seed rows (`[X][Z]`) of a `[Z][X][Y]` head.
    pub(crate) fn build(
        &mut self,
        seed: &[u64],
        dims: [usize; 3],
        rule: GateRule,
        dilations: &[usize],
        algo: HeadAlgo,
    ) {
        let [nz, nx, ny] = dims;
        self.nz = nz;
        self.nx = nx;
        self.nyb = ny.div_ceil(BLOCK);
        let m = rule.margin;
        // Along y the seed rows already hold the margin, voxel by voxel ([`seed`]): grown here by
        // whole blocks it would cost 4 voxels a side where 1 is asked.
        self.classes = self.dilate(seed, m, 0);
        self.sum = self.dilate(&self.classes, 1, reach_y(algo, 1).div_ceil(BLOCK));
        // What a reader of dilation `d` needs around `set`, exactly, and what a lean rule computes.
        let exact =
            |s: &Sets, set: &[u64], d: usize| s.dilate(set, d, reach_y(algo, d).div_ceil(BLOCK));
        let lean = rule.lean.filter(|_| algo == HeadAlgo::Winograd);
        let grown = |s: &Sets, set: &[u64], d: usize| match lean {
            Some(r) => exact(s, set, d.min(r)),
            None => exact(s, set, d),
        };
        self.t = dilations
            .iter()
            .map(|&d| grown(self, &self.sum, d))
            .collect();
        let mut x0 = self.sum.clone();
        let mut x0_read = self.sum.clone();
        for (t, &d) in self.t.iter().zip(dilations) {
            or_into(&mut x0, &grown(self, t, d));
            if lean.is_some() {
                or_into(&mut x0_read, &exact(self, t, d));
            }
        }
        self.x0 = x0;
        self.x0_zero.clear();
        self.t_zero.clear();
        if lean.is_some() {
            self.x0_zero = and_not(&x0_read, &self.x0);
            self.t_zero = self
                .t
                .iter()
                .zip(dilations)
                .map(|(t, &d)| and_not(&exact(self, &self.sum, d), t))
                .collect();
        }
    }

    /// `set` grown by `r` voxels in z and x and `ryb` blocks in y (a box: covers every tap offset).
    pub(crate) fn dilate(&self, set: &[u64], r: usize, ryb: usize) -> Vec<u64> {
        let (nz, nx) = (self.nz, self.nx);
        let valid = if self.nyb >= 64 {
            u64::MAX
        } else {
            (1u64 << self.nyb) - 1
        };
        let grown_y: Vec<u64> = set
            .iter()
            .map(|&w| {
                let mut o = w;
                for k in 1..=ryb.min(63) {
                    o |= (w << k) | (w >> k);
                }
                o & valid
            })
            .collect();
        let mut grown_z = vec![0u64; nz * nx];
        for x in 0..nx {
            for z in 0..nz {
                let (a, b) = (z.saturating_sub(r), (z + r).min(nz - 1));
                grown_z[x * nz + z] = grown_y[x * nz + a..=x * nz + b]
                    .iter()
                    .fold(0, |o, &w| o | w);
            }
        }
        let mut out = vec![0u64; nz * nx];
        for x in 0..nx {
            let (a, b) = (x.saturating_sub(r), (x + r).min(nx - 1));
            for z in 0..nz {
                out[x * nz + z] = (a..=b).fold(0, |o, xx| o | grown_z[xx * nz + z]);
            }
        }
        out
    }
}

fn or_into(a: &mut [u64], b: &[u64]) {
    for (a, b) in a.iter_mut().zip(b) {
        *a |= b;
    }
}

/// The blocks of `a` not in `b`.
fn and_not(a: &[u64], b: &[u64]) -> Vec<u64> {
    a.iter().zip(b).map(|(a, b)| a & !b).collect()
}

fn fraction(set: &[u64], blocks: usize) -> f64 {
    let on: u64 = set.iter().map(|w| u64::from(w.count_ones())).sum();
    on as f64 / blocks.max(1) as f64
}

/// Which voxels of a coarse prior (`values` `[X'][Y'][Z'][C]`, classes last) may be non-empty: the
/// best non-empty class within `threshold` of empty.
pub fn occupied_classes_last(values: &[f32], classes: usize, threshold: f32) -> Vec<bool> {
    values
        .chunks(classes.max(1))
        .map(|v| {
            let best = v.iter().skip(1).fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            best - v.first().copied().unwrap_or(0.0) > -threshold
        })
        .collect()
}

/// As [`occupied_classes_last`] for class-major scores `[C][N]` (a fused coarse head's own), so a
/// finer fused head is gated by the coarser one's output ([`crate::native::fusion`]).
pub fn occupied_class_major(scores: &[f32], classes: usize, threshold: f32) -> Vec<bool> {
    let n = scores.len() / classes.max(1);
    let mut best = vec![f32::NEG_INFINITY; n];
    for plane in scores
        .chunks_exact(n.max(1))
        .skip(1)
        .take(classes.saturating_sub(1))
    {
        for (b, &v) in best.iter_mut().zip(plane) {
            *b = b.max(v);
        }
    }
    best.iter()
        .zip(&scores[..n.min(scores.len())])
        .map(|(&b, &empty)| b - empty > -threshold)
        .collect()
}

/// Coarse voxels that may be non-empty, at 1:`factor` of the head's grid, `[X'][Y'][Z']`: what a
/// gated call seeds from besides the scan's hits.
#[derive(Clone, Copy)]
pub struct Coarse<'a> {
    pub occupied: &'a [bool],
    pub factor: usize,
}

/// The seed rows `[X][Z]` of a `[Z][X][Y]` head: blocks holding a hit voxel (`hit` `[X][Y][Z]`) or a
/// voxel inside a coarse voxel that may be non-empty, or within `margin_y` voxels of one along y
/// (the rule's margin there; z and x grow in [`Sets::build`]). A coarse voxel outside `occupied` (a
/// size [`super::Head::run`] did not check) seeds, so a short mask can only compute more.
pub(crate) fn seed(
    dims: [usize; 3],
    coarse: Coarse<'_>,
    hit: Option<&[u8]>,
    margin_y: usize,
) -> Vec<u64> {
    let [nz, nx, ny] = dims;
    let f = coarse.factor.max(1);
    let (cy, cz) = (ny / f, nz / f);
    let occupied = coarse.occupied;
    // The blocks voxel y and its `margin_y` neighbours each side lie in.
    let reach: Vec<u64> = (0..ny)
        .map(|y| {
            let (a, b) = (
                y.saturating_sub(margin_y) / BLOCK,
                (y + margin_y).min(ny - 1) / BLOCK,
            );
            (a..=b.min(63)).fold(0, |m, k| m | 1u64 << k)
        })
        .collect();
    // The coarse z of every z, once, not a division per voxel.
    let cz_of: Vec<usize> = (0..nz).map(|z| z / f).collect();
    let mut seed = vec![0u64; nz * nx];
    seed.par_chunks_mut(nz).enumerate().for_each(|(x, rows)| {
        for (y, &bit) in reach.iter().enumerate() {
            let c_row = ((x / f) * cy + y / f) * cz;
            let h_row = (x * ny + y) * nz;
            for ((z, r), &zc) in rows.iter_mut().enumerate().zip(&cz_of) {
                let coarse = occupied.get(c_row + zc).copied().unwrap_or(true);
                let h = hit.is_some_and(|h| h.get(h_row + z).is_some_and(|&v| v != 0));
                if coarse || h {
                    *r |= bit;
                }
            }
        }
    });
    seed
}

/// Labels (`[X][Y][Z]`) and logits (`[C][X][Y][Z]`) of the voxels outside the class set: empty.
pub(crate) fn clear_skipped(
    sets: &Sets,
    dims: [usize; 3],
    labels: &mut [u8],
    logits: Option<&mut [f32]>,
) {
    let [nz, _, ny] = dims;
    let row = ny * nz;
    if row == 0 {
        return;
    }
    labels.par_chunks_mut(row).enumerate().for_each(|(x, l)| {
        for y in 0..ny {
            for z in 0..nz {
                if !sets.is_active(z, x, y) {
                    l[y * nz + z] = 0;
                }
            }
        }
    });
    if let Some(lg) = logits {
        let per_class = labels.len();
        for (c, plane) in lg.chunks_mut(per_class.max(1)).enumerate() {
            let v = if c == 0 { 0.0 } else { SKIPPED_LOGIT };
            plane.par_chunks_mut(row).enumerate().for_each(|(x, l)| {
                for y in 0..ny {
                    for z in 0..nz {
                        if !sets.is_active(z, x, y) {
                            l[y * nz + z] = v;
                        }
                    }
                }
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A set as a dense voxel predicate.
    fn has(s: &Sets, set: &[u64], z: isize, x: isize, y: isize) -> bool {
        if z < 0 || x < 0 || y < 0 {
            return false;
        }
        let (z, x, y) = (z as usize, x as usize, y as usize);
        z < s.nz && x < s.nx && y < s.nyb * BLOCK && set[x * s.nz + z] >> (y / BLOCK) & 1 == 1
    }

    /// Every voxel a set needs read, within the reading convolution's reach, is in the set below it.
    fn contains_dilation(s: &Sets, outer: &[u64], inner: &[u64], r: usize, ry: usize, what: &str) {
        let (r, ry) = (r as isize, ry as isize);
        for x in 0..s.nx as isize {
            for z in 0..s.nz as isize {
                for y in 0..(s.nyb * BLOCK) as isize {
                    if !has(s, inner, z, x, y) {
                        continue;
                    }
                    for dz in -r..=r {
                        for dx in -r..=r {
                            for dy in -ry..=ry {
                                let (zz, xx, yy) = (z + dz, x + dx, y + dy);
                                let inside = zz >= 0
                                    && xx >= 0
                                    && yy >= 0
                                    && (zz as usize) < s.nz
                                    && (xx as usize) < s.nx
                                    && (yy as usize) < s.nyb * BLOCK;
                                assert!(
                                    !inside || has(s, outer, zz, xx, yy),
                                    "{what}: ({z},{x},{y}) reads ({zz},{xx},{yy}) outside its set"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// A hit voxel seeds its own block and, with a margin, the blocks its `margin` y neighbours lie
    /// in: one block more only when it sits within `margin` of a block's edge.
    #[test]
    fn seeds_reach_the_margin_along_y_voxel_by_voxel() {
        let dims = [2, 3, 16];
        let n = 2 * 3 * 16;
        let occupied = vec![false; n];
        let coarse = Coarse {
            occupied: &occupied,
            factor: 1,
        };
        // (y, margin) -> blocks of row (z 1, x 2).
        for (y, margin, want) in [
            (5, 0, 0b0010),
            (5, 1, 0b0010),
            (4, 1, 0b0011),
            (7, 1, 0b0110),
            (0, 1, 0b0001),
            (15, 1, 0b1000),
            (5, 2, 0b0011),
            (6, 2, 0b0110),
            (5, 6, 0b0111),
        ] {
            let mut hit = vec![0u8; n];
            hit[(2 * 16 + y) * 2 + 1] = 1;
            let seed = seed(dims, coarse, Some(&hit), margin);
            assert_eq!(seed[2 * 2 + 1], want, "y {y}, margin {margin}");
            assert_eq!(
                seed.iter().filter(|&&r| r != 0).count(),
                1,
                "y {y}, margin {margin}"
            );
        }
    }

    #[test]
    fn every_set_contains_its_readers_dilated() {
        let mut state = 99u64;
        // Under Miri (safe code, but its dense checks take long interpreted) two small grids at
        // margin 1, each with some seeds: one block in 4 there.
        let grids: &[([usize; 3], HeadAlgo)] = if cfg!(miri) {
            &[
                ([2, 2, 17], HeadAlgo::Winograd),
                ([3, 3, 9], HeadAlgo::Direct),
            ]
        } else {
            &[
                ([6, 9, 40], HeadAlgo::Winograd),
                ([7, 5, 17], HeadAlgo::Direct),
                ([4, 12, 64], HeadAlgo::Direct),
            ]
        };
        let margins: &[usize] = if cfg!(miri) { &[1] } else { &[0, 1, 3] };
        for &(dims, algo) in grids {
            for &margin in margins {
                let [nz, nx, _] = dims;
                let nyb = dims[2].div_ceil(BLOCK);
                let seed: Vec<u64> = (0..nz * nx)
                    .map(|_| {
                        state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                        let w = state >> 7;
                        // Sparse: about one block in 16 (in 4 under Miri).
                        let sparse = if cfg!(miri) {
                            w & (w >> 1)
                        } else {
                            w & (w >> 1) & (w >> 2) & (w >> 3)
                        };
                        sparse & ((1u64 << nyb) - 1)
                    })
                    .collect();
                let mut s = Sets::default();
                let rule = GateRule {
                    margin,
                    ..GateRule::exact()
                };
                s.build(&seed, dims, rule, &[1, 2, 3], algo);
                // Along y the margin is in the seed rows ([`seed`]).
                contains_dilation(&s, &s.classes, &seed, margin, 0, "classes");
                contains_dilation(&s, &s.sum, &s.classes, 1, reach_y(algo, 1), "sum");
                for (t, d) in s.t.iter().zip([1, 2, 3]) {
                    contains_dilation(&s, t, &s.sum, d, reach_y(algo, d), "t");
                    contains_dilation(&s, &s.x0, t, d, reach_y(algo, d), "x0");
                }
                contains_dilation(&s, &s.x0, &s.sum, 0, 0, "x0 (residual)");
                assert!(s.active_fraction() < 1.0 || margin > 0);
            }
        }
    }

    /// The gated head against the ungated one, both algorithms, every ISA: on the active set labels
    /// and logits are bit-identical (the scratch first holds another frame's values), outside it
    /// empty; every hit voxel is active; and something is skipped. Under Miri, where a head call
    /// takes minutes, only the second grid: one x row of five blocks, under a 1:1 prior whose hot
    /// voxel seeds block 0 and a hit voxel block 4; at margin 0 the blocks between are gated out.
    #[test]
    fn gated_head_equals_ungated_on_active_voxels() {
        if !cfg!(miri) {
            let far = [(11, 40, 6), (0, 0, 0)];
            gated_equals_ungated([8, 12, 48], 2, (2, 3, 1), far, GateRule::exact());
        }
        let rule = GateRule {
            margin: 0,
            ..GateRule::exact()
        };
        gated_equals_ungated([1, 1, 20], 1, (0, 2, 0), [(0, 19, 0), (0, 0, 0)], rule);
    }

    /// The test above on a `[Z][X][Y]` grid with a prior at 1:`f` that is empty but at coarse voxel
    /// `hot` (x, y, z), the `far` (x, y, z) voxels hit, and gate `rule`.
    fn gated_equals_ungated(
        dims: [usize; 3],
        f: usize,
        hot: (usize, usize, usize),
        far: [(usize, usize, usize); 2],
        rule: GateRule,
    ) {
        use crate::native::head::tests::weights;
        use crate::native::head::{Head, Prior};
        use crate::native::simd::Isa;
        let [nz, nx, ny] = dims;
        let n = nz * nx * ny;
        let mut seed = 11u64;
        let c0 = weights(8, 1, &mut seed);
        let c1: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
        let c2: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
        let cc = weights(20, 8, &mut seed);
        let map: Vec<f32> = (0..n).map(|i| f32::from(i % 29 == 0)).collect();
        let stale: Vec<f32> = (0..n).map(|i| ((i * 31 % 7) as f32) - 3.0).collect();
        // A prior empty everywhere but one coarse voxel; everything occupied for the stale call.
        let pn = n / (f * f * f);
        let (cy, cz) = (ny / f, nz / f);
        let mut values = vec![0.0f32; pn * 20];
        for (i, v) in values.iter_mut().enumerate() {
            *v = if i % 20 == 0 { 0.0 } else { -20.0 };
        }
        let hot = ((hot.0 * cy) + hot.1) * cz + hot.2;
        values[hot * 20 + 5] = 3.0;
        let all: Vec<f32> = vec![0.0; pn * 20];
        // Two hit voxels far from the hot coarse voxel.
        let mut hit = vec![0u8; n];
        for &(x, y, z) in &far {
            hit[(x * ny + y) * nz + z] = 1;
        }
        for isa in Isa::available() {
            for algo in HeadAlgo::ALL {
                let plain = Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], isa)
                    .unwrap()
                    .with_algo(algo);
                let mut gated = Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], isa)
                    .unwrap()
                    .with_algo(algo);
                gated.set_gate(Some(rule));
                let prior = Prior {
                    values: &values,
                    factor: f,
                };
                let (mut lu, mut gu) = (vec![0u8; n], vec![0.0f32; 20 * n]);
                let mut s = plain.scratch().unwrap();
                plain
                    .run(
                        &map,
                        &mut s,
                        &mut lu,
                        Some(&mut gu),
                        Some(&hit),
                        Some(prior),
                    )
                    .unwrap();
                assert!(s.last_gate().is_none(), "an ungated head reported a gate");
                let mut s = gated.scratch().unwrap();
                let (mut lg, mut gg) = (vec![7u8; n], vec![1.0f32; 20 * n]);
                let stale_prior = Prior {
                    values: &all,
                    factor: f,
                };
                gated
                    .run(
                        &stale,
                        &mut s,
                        &mut lg,
                        Some(&mut gg),
                        None,
                        Some(stale_prior),
                    )
                    .unwrap();
                gated
                    .run(
                        &map,
                        &mut s,
                        &mut lg,
                        Some(&mut gg),
                        Some(&hit),
                        Some(prior),
                    )
                    .unwrap();
                let sets = s.last_gate().unwrap();
                let frac = sets.active_fraction();
                assert!(frac > 0.0 && frac < 0.9, "{isa:?} {algo:?}: active {frac}");
                let mut active = 0;
                for x in 0..nx {
                    for y in 0..ny {
                        for z in 0..nz {
                            let at = (x * ny + y) * nz + z;
                            let on = sets.is_active(z, x, y);
                            assert!(hit[at] == 0 || on, "hit voxel {at} gated out");
                            if on {
                                active += 1;
                                assert_eq!(lg[at], lu[at], "{isa:?} {algo:?} label at {at}");
                            } else {
                                assert_eq!(lg[at], 0, "skipped voxel {at} not empty");
                            }
                            for c in 0..20 {
                                let want = match (on, c) {
                                    (true, _) => gu[c * n + at],
                                    (false, 0) => 0.0,
                                    (false, _) => SKIPPED_LOGIT,
                                };
                                assert_eq!(
                                    gg[c * n + at].to_bits(),
                                    want.to_bits(),
                                    "{isa:?} {algo:?} logit {c} at {at}"
                                );
                            }
                        }
                    }
                }
                assert!(active > 0 && lu.iter().any(|&l| l != 0));
            }
        }
    }

    #[test]
    fn any_covers_exactly_the_blocks_of_a_range() {
        let (a, b) = (3 * BLOCK, 4 * BLOCK);
        let m = 1u64 << 3; // y in a..b
        assert!(any(m, a, a + 1) && any(m, a - 2, a + 1) && any(m, b - 1, b + 8));
        assert!(!any(m, a - BLOCK, a) && !any(m, b, b + 8));
        assert!(any(u64::MAX, 0, MAX_Y));
    }
}
