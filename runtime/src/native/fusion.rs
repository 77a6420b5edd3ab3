//! Coarse heads fused into the 1:1 output ([`super::NativeSpec::fused`]): each coarse head runs
//! with its logits kept, they become weighted log-probabilities, summed coarsest first at each head's
//! resolution (`w_2 lp_2 + up(w_4 lp_4)`), and the sum, classes last, is the [`Prior`] the fine
//! head's arg-max adds.
//! The float operations follow the exported graph's (`Mul`, `LogSoftmax`, `Add` of the upsampled
//! coarser sum), so the native path and ONNX Runtime agree to rounding.

use super::head::{gate, Head, Prior, Scratch};
use crate::error::{ensure, rejected, Result};
use crate::native::par::*;

/// One fused coarse head.
pub struct FusedHead {
    pub head: Head,
    /// Its voxel side in the fine head's voxels.
    pub factor: usize,
    pub weight: f32,
}

/// The buffers the prior is computed in, kept between calls.
#[derive(Default)]
pub struct Buffers {
    scratch: Vec<Scratch>,
    /// Per fused head: its logits, then its share of the prior, `[C][X'][Y'][Z']`.
    scores: Vec<Vec<f32>>,
    labels: Vec<u8>,
    /// The prior classes last, `[X'][Y'][Z'][C]`, as [`Prior`] wants it.
    prior: Vec<f32>,
}

/// Runs the fused heads (coarsest first) on their inputs `maps` (`[Z'][X'][Y']` each) and returns
/// the prior for the fine head, or `None` when there are none. A head after the first that was
/// given a gate ([`Head::set_gate`]) computes only near what the sum so far (the coarser heads'
/// weighted log-probabilities) calls non-empty or its `hits` entry (the scan's hits at its scale,
/// [`crate::observed::hit_mask_into`]) marks; elsewhere its share says empty.
pub fn prior<'b>(
    heads: &[FusedHead],
    maps: &[&[f32]],
    hits: &[Option<&[u8]>],
    bufs: &'b mut Buffers,
) -> Result<Option<Prior<'b>>> {
    ensure!(
        heads.len() == maps.len() && heads.len() == hits.len(),
        rejected!(
            "{} fused heads but {} inputs and {} hit masks",
            heads.len(),
            maps.len(),
            hits.len()
        )
    );
    if heads.is_empty() {
        return Ok(None);
    }
    let classes = crate::grid::NUM_CLASSES;
    if bufs.scratch.len() != heads.len() {
        bufs.scratch = heads
            .iter()
            .map(|h| h.head.scratch())
            .collect::<Result<_>>()?;
        bufs.scores = heads.iter().map(|_| Vec::new()).collect();
    }
    for (j, (h, map)) in heads.iter().zip(maps).enumerate() {
        ensure!(
            j == 0
                || (heads[j - 1].factor.is_multiple_of(h.factor) && heads[j - 1].factor > h.factor),
            rejected!("fused heads must come coarsest first, each a multiple of the next")
        );
        let [z, x, y] = h.head.dims();
        let n = x * y * z;
        bufs.labels.resize(n, 0);
        let (done, rest) = bufs.scores.split_at_mut(j);
        let scores = &mut rest[0];
        scores.resize(classes * n, 0.0);
        match (h.head.gate(), done.last()) {
            (Some(rule), Some(coarser)) => {
                let occupied = gate::occupied_class_major(coarser, classes, rule.threshold);
                h.head.run_seeded(
                    map,
                    &mut bufs.scratch[j],
                    &mut bufs.labels[..n],
                    Some(&mut scores[..]),
                    hits[j],
                    gate::Coarse {
                        occupied: &occupied,
                        factor: heads[j - 1].factor / h.factor,
                    },
                )?
            }
            _ => h.head.run(
                map,
                &mut bufs.scratch[j],
                &mut bufs.labels[..n],
                Some(&mut scores[..]),
                None,
                None,
            )?,
        }
        weighted_log_softmax(scores, classes, h.weight, bufs.scratch[j].last_gate());
        if j > 0 {
            let (done, rest) = bufs.scores.split_at_mut(j);
            let ratio = heads[j - 1].factor / h.factor;
            add_upsampled(&mut rest[0], [x, y, z], &done[j - 1], ratio, classes);
        }
    }
    let last = heads.len() - 1;
    let scores = &bufs.scores[last];
    let n = scores.len() / classes;
    bufs.prior.resize(scores.len(), 0.0);
    bufs.prior
        .par_chunks_mut(classes * 4096)
        .enumerate()
        .for_each(|(chunk, out)| {
            // Class by class: each read is one contiguous run, the strided writes stay within the
            // chunk (~330 KB).
            let at = chunk * 4096;
            let len = out.len() / classes;
            for c in 0..classes {
                let src = &scores[c * n + at..][..len];
                for (i, &v) in src.iter().enumerate() {
                    out[i * classes + c] = v;
                }
            }
        });
    Ok(Some(Prior {
        values: &bufs.prior,
        factor: heads[last].factor,
    }))
}

/// `weight * log_softmax` over the classes of `[C][N]` logits, in place (per voxel: `x - max - ln
/// sum exp(x - max)`, as ONNX LogSoftmax), on the rayon pool.
///
/// `gated`: the sets of the gated head that wrote the logits (`[C][X][Y][Z]`). Outside its class set
/// every voxel holds the same skipped logits, so their result is computed once, by the same
/// arithmetic, and copied: bit-identical, and the `exp` calls (most of the time) only on the set.
pub fn weighted_log_softmax(
    logits: &mut [f32],
    classes: usize,
    weight: f32,
    gated: Option<&gate::Sets>,
) {
    let n = logits.len() / classes.max(1);
    const CHUNK: usize = 4096;
    let mut columns: Vec<&mut [f32]> = logits.chunks_mut(n.max(1)).collect();
    // Per chunk of voxels, its first voxel and one sub-slice per class.
    let mut jobs: Vec<(usize, Vec<&mut [f32]>)> = Vec::new();
    let mut at = 0;
    while at < n {
        let len = CHUNK.min(n - at);
        let mut job = Vec::with_capacity(classes);
        for col in columns.iter_mut() {
            let (head, tail) = std::mem::take(col).split_at_mut(len);
            job.push(head);
            *col = tail;
        }
        jobs.push((at, job));
        at += len;
    }
    // Sets of another shape than the logits' (never made so) are ignored: every voxel is computed.
    let gated = gated.filter(|g| {
        let plane = g.nz * g.nx;
        plane > 0 && n.is_multiple_of(plane) && (n / plane).div_ceil(gate::BLOCK) == g.nyb
    });
    let skipped: Vec<f32> = {
        let mut v: Vec<f32> = (0..classes)
            .map(|c| if c == 0 { 0.0 } else { gate::SKIPPED_LOGIT })
            .collect();
        let m = v.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
        let s = v.iter().fold(0.0f32, |s, &x| s + (x - m).exp());
        let shift = m + s.ln();
        for x in v.iter_mut() {
            *x = (*x - shift) * weight;
        }
        v
    };
    jobs.into_par_iter().for_each(|(at, mut job)| {
        let len = job.first().map_or(0, |c| c.len());
        let Some(g) = gated else {
            log_softmax_all(&mut job, len, weight);
            return;
        };
        // Voxel `at + i` is `(x * ny + y) * nz + z`: decoded once, then counted up.
        let (nz, ny) = (g.nz, n / (g.nx * g.nz));
        let (mut z, mut y, mut x) = (at % nz, (at / nz) % ny, at / (nz * ny));
        let mut active = Vec::with_capacity(len);
        for i in 0..len {
            if g.is_active(z, x, y) {
                active.push(i);
            }
            z += 1;
            if z == nz {
                z = 0;
                y += 1;
                if y == ny {
                    y = 0;
                    x += 1;
                }
            }
        }
        if active.is_empty() {
            for (col, &k) in job.iter_mut().zip(&skipped) {
                col.fill(k);
            }
            return;
        }
        // The set's voxels packed class-major, computed as the ungated path does, and put back.
        let m = active.len();
        let mut packed = vec![0.0f32; classes * m];
        for (dst, col) in packed.chunks_mut(m).zip(job.iter()) {
            for (d, &i) in dst.iter_mut().zip(&active) {
                *d = col[i];
            }
        }
        let mut cols: Vec<&mut [f32]> = packed.chunks_mut(m).collect();
        log_softmax_all(&mut cols, m, weight);
        for ((src, col), &k) in packed.chunks(m).zip(job.iter_mut()).zip(&skipped) {
            col.fill(k);
            for (&v, &i) in src.iter().zip(&active) {
                col[i] = v;
            }
        }
    });
}

/// [`weighted_log_softmax`] on every voxel of one chunk (`len` voxels, one slice per class).
fn log_softmax_all(job: &mut [&mut [f32]], len: usize, weight: f32) {
    let mut max = vec![f32::NEG_INFINITY; len];
    for col in job.iter() {
        for (m, &v) in max.iter_mut().zip(col.iter()) {
            *m = m.max(v);
        }
    }
    let mut sum = vec![0.0f32; len];
    for col in job.iter() {
        for ((s, &v), &m) in sum.iter_mut().zip(col.iter()).zip(&max) {
            *s += (v - m).exp();
        }
    }
    let shift: Vec<f32> = max.iter().zip(&sum).map(|(m, s)| m + s.ln()).collect();
    for col in job.iter_mut() {
        for (v, &s) in col.iter_mut().zip(&shift) {
            *v = (*v - s) * weight;
        }
    }
}

/// `fine += up(coarse)`: each `[C][X/r][Y/r][Z/r]` value added to the `r^3` voxels of the
/// `[C][X][Y][Z]` volume it covers.
pub fn add_upsampled(
    fine: &mut [f32],
    [x, y, z]: [usize; 3],
    coarse: &[f32],
    r: usize,
    classes: usize,
) {
    let (cx, cy, cz) = (x / r, y / r, z / r);
    let (n, cn) = (x * y * z, cx * cy * cz);
    fine.par_chunks_mut(y * z)
        .enumerate()
        .for_each(|(row, out)| {
            let (c, xi) = (row / x, row % x);
            if c >= classes {
                return;
            }
            let src = &coarse[c * cn + (xi / r) * cy * cz..][..cy * cz];
            for (yi, o) in out.chunks_mut(z).enumerate() {
                let s = &src[(yi / r) * cz..][..cz];
                // Each coarse value covers `r` consecutive z voxels (dims are multiples of `r`).
                for (run, &c) in o.chunks_mut(r).zip(s) {
                    for v in run {
                        *v += c;
                    }
                }
            }
        });
    debug_assert_eq!(fine.len(), classes * n);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_softmax_normalizes_each_voxel_and_scales() {
        let (classes, n) = (3, 5000);
        let mut v: Vec<f32> = (0..classes * n)
            .map(|i| ((i * 37 % 11) as f32) - 5.0)
            .collect();
        let orig = v.clone();
        weighted_log_softmax(&mut v, classes, 0.5, None);
        for at in [0, 1, 4095, 4096, 4999] {
            let p: f64 = (0..classes)
                .map(|c| (2.0 * v[c * n + at] as f64).exp())
                .sum();
            assert!(
                (p - 1.0).abs() < 1e-5,
                "voxel {at}: probabilities sum to {p}"
            );
            // Differences between classes are the logits' differences, halved.
            let d = v[n + at] - v[at];
            let want = 0.5 * (orig[n + at] - orig[at]);
            assert!((d - want).abs() < 1e-5, "voxel {at}: {d} vs {want}");
        }
    }

    /// Outside a gated head's class set the logits are the skipped constants; the gated softmax
    /// copies their result instead of computing it, and must give the same bits everywhere. Dims
    /// whose rows do not fill the 4096-voxel chunks, a set that starts and ends mid-chunk.
    #[test]
    fn gated_log_softmax_is_bit_identical_to_the_whole_grid() {
        use crate::native::head::gate::{GateRule, Sets, BLOCK, SKIPPED_LOGIT};
        use crate::native::head::HeadAlgo;
        let (classes, [nz, nx, ny]): (usize, [usize; 3]) = (5, [6, 9, 75]);
        let n = nz * nx * ny;
        let nyb = ny.div_ceil(BLOCK);
        let mut seed = vec![0u64; nz * nx];
        seed[3 * nz + 2] = 1 << 4;
        seed[8 * nz + 5] = 1 << (nyb - 1);
        let mut sets = Sets::default();
        sets.build(
            &seed,
            [nz, nx, ny],
            GateRule::exact(),
            &[1],
            HeadAlgo::Direct,
        );
        let (on, off) = (sets.active_fraction(), 1.0 - sets.active_fraction());
        assert!(
            on > 0.0 && off > 0.0,
            "the set must be neither empty nor the grid"
        );
        let mut v = vec![0.0f32; classes * n];
        for x in 0..nx {
            for y in 0..ny {
                for z in 0..nz {
                    let at = (x * ny + y) * nz + z;
                    for c in 0..classes {
                        v[c * n + at] = if sets.is_active(z, x, y) {
                            ((at * 31 + c * 7) % 13) as f32 * 0.37 - 2.0
                        } else if c == 0 {
                            0.0
                        } else {
                            SKIPPED_LOGIT
                        };
                    }
                }
            }
        }
        let mut whole = v.clone();
        weighted_log_softmax(&mut whole, classes, 0.75, None);
        weighted_log_softmax(&mut v, classes, 0.75, Some(&sets));
        let differ = whole
            .iter()
            .zip(&v)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(differ, 0, "{differ} of {} values differ", v.len());
    }

    #[test]
    fn upsampling_adds_each_coarse_value_to_the_voxels_it_covers() {
        let (classes, [x, y, z], r) = (2, [4, 6, 2], 2);
        let (cx, cy, cz) = (x / r, y / r, z / r);
        let coarse: Vec<f32> = (0..classes * cx * cy * cz).map(|i| i as f32).collect();
        let mut fine = vec![1.0f32; classes * x * y * z];
        add_upsampled(&mut fine, [x, y, z], &coarse, r, classes);
        for c in 0..classes {
            for xi in 0..x {
                for yi in 0..y {
                    for zi in 0..z {
                        let want =
                            1.0 + coarse[c * cx * cy * cz + ((xi / r) * cy + yi / r) * cz + zi / r];
                        assert_eq!(fine[c * x * y * z + (xi * y + yi) * z + zi], want);
                    }
                }
            }
        }
    }

    /// Two fused heads, the finer gated by the coarser: on the finer head's active set the prior is
    /// bit-identical to the ungated heads'; elsewhere it calls the voxel empty. A coarse head that
    /// sees nothing leaves only the hit voxel's neighbourhood computed; one that sees everything,
    /// all of it.
    ///
    /// Under Miri, where a head call takes minutes, only the smallest grids (the finer head four
    /// rows of two voxels) at margin 0, so that the hit voxel's row alone is computed, and only the
    /// coarse head that sees nothing.
    #[test]
    fn a_gated_finer_head_keeps_the_prior_on_its_set_and_empty_elsewhere() {
        use gate::GateRule;
        let both = [100.0, -100.0];
        if !cfg!(miri) {
            let (coarse, fine) = ([2, 3, 12], [4, 6, 24]);
            gated_finer_head(coarse, fine, (4, 19, 3), GateRule::exact(), &both);
        }
        let margin0 = GateRule {
            margin: 0,
            ..GateRule::exact()
        };
        let biases = if cfg!(miri) { &both[..1] } else { &both[..] };
        gated_finer_head([1, 1, 1], [2, 2, 2], (1, 1, 1), margin0, biases);
    }

    /// The test above for a coarser head on grid `coarse` and a finer one on `fine` (`[Z][X][Y]`,
    /// twice `coarse`), the scan's hit at `(hx, hy, hz)` of the finer grid, the finer head gated by
    /// `rule`, and the coarse head's empty class biased by each of `biases`.
    fn gated_finer_head(
        coarse: [usize; 3],
        fine: [usize; 3],
        (hx, hy, hz): (usize, usize, usize),
        rule: gate::GateRule,
        biases: &[f32],
    ) {
        use crate::native::head::{tests::weights, HeadAlgo};
        use crate::native::simd::Isa;
        let classes = crate::grid::NUM_CLASSES;
        // [Z][X][Y]: the finer head at 1:2 of a virtual 1:1 grid, the coarser at 1:4.
        let (cn, fnn): (usize, usize) = (coarse.iter().product(), fine.iter().product());
        let cmap: Vec<f32> = (0..cn).map(|i| f32::from(i % 5 == 0)).collect();
        let fmap: Vec<f32> = (0..fnn).map(|i| f32::from(i % 7 == 0)).collect();
        // One voxel the scan hit, `[X][Y][Z]` of the finer grid.
        let mut hit = vec![0u8; fnn];
        hit[(hx * fine[2] + hy) * fine[0] + hz] = 1;
        let build = |algo, empty_bias: f32, gated: bool| {
            let mut seed = 5u64;
            let mut head = |dims, bias: Option<f32>| {
                let c0 = weights(8, 1, &mut seed);
                let c1: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
                let c2: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
                let mut cc = weights(classes, 8, &mut seed);
                if let Some(b) = bias {
                    cc.bias[0] = b;
                }
                Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], Isa::detect())
                    .unwrap()
                    .with_algo(algo)
            };
            let c = head(coarse, Some(empty_bias));
            let mut f = head(fine, None);
            if gated {
                f.set_gate(Some(rule));
            }
            vec![
                FusedHead {
                    head: c,
                    factor: 4,
                    weight: 0.5,
                },
                FusedHead {
                    head: f,
                    factor: 2,
                    weight: 1.0,
                },
            ]
        };
        for algo in HeadAlgo::ALL {
            for &empty_bias in biases {
                let maps: [&[f32]; 2] = [&cmap, &fmap];
                let mut bu = Buffers::default();
                let ungated = build(algo, empty_bias, false);
                let want = prior(&ungated, &maps, &[None, None], &mut bu)
                    .unwrap()
                    .unwrap()
                    .values
                    .to_vec();
                let mut bg = Buffers::default();
                let gated = build(algo, empty_bias, true);
                let got = prior(&gated, &maps, &[None, Some(&hit)], &mut bg)
                    .unwrap()
                    .unwrap()
                    .values
                    .to_vec();
                let sets = bg.scratch[1].last_gate().expect("the finer head was gated");
                assert!(
                    bg.scratch[0].last_gate().is_none(),
                    "the coarsest head was gated"
                );
                let [nz, nx, ny] = fine;
                for x in 0..nx {
                    for y in 0..ny {
                        for z in 0..nz {
                            let at = ((x * ny + y) * nz + z) * classes;
                            let (g, w) = (&got[at..at + classes], &want[at..at + classes]);
                            if sets.is_active(z, x, y) {
                                for c in 0..classes {
                                    assert_eq!(
                                        g[c].to_bits(),
                                        w[c].to_bits(),
                                        "{algo:?} ({x},{y},{z}) class {c}"
                                    );
                                }
                            } else {
                                let best = g[1..].iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
                                assert!(
                                    g[0] > best,
                                    "{algo:?} skipped ({x},{y},{z}) is not empty: {g:?}"
                                );
                            }
                        }
                    }
                }
                assert!(
                    sets.is_active(hz, hx, hy),
                    "{algo:?}: the hit voxel was skipped"
                );
                // A coarse mask of the wrong size or factor is an error, not a gate.
                let fine_head = &gated[1].head;
                let mut scratch = fine_head.scratch().unwrap();
                let mut labels = vec![0u8; fnn];
                for (occupied, factor) in
                    [(vec![true; 3], 2), (vec![true; cn], 5), (vec![true; cn], 0)]
                {
                    let c = gate::Coarse {
                        occupied: &occupied,
                        factor,
                    };
                    let r = fine_head.run_seeded(&fmap, &mut scratch, &mut labels, None, None, c);
                    assert!(
                        r.is_err(),
                        "{algo:?}: a mask of {} at 1:{factor} was taken",
                        occupied.len()
                    );
                }
                let frac = sets.active_fraction();
                match empty_bias > 0.0 {
                    true => assert!(
                        frac > 0.0 && frac < 0.5,
                        "{algo:?}: active {frac} with an empty coarse head"
                    ),
                    false => assert_eq!(frac, 1.0, "{algo:?}: a coarse head that sees everything"),
                }
            }
        }
    }
}
