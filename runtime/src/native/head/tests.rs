//! The reference both algorithms are checked against: a direct Conv3d and the head in closed form
//! (spec §2.3), with the tests that compare the two algorithms to them.

use super::*;
use crate::native::ConvWeights;

/// A direct, obviously-correct Conv3d (zero padding = dilation) on dense [C][Z][X][Y].
pub(crate) fn conv3d_ref(
    input: &[f32],
    ic: usize,
    dims: [usize; 3],
    w: &ConvWeights,
    d: usize,
) -> Vec<f32> {
    let [nz, nx, ny] = dims;
    let oc = w.shape[0];
    let n = nz * nx * ny;
    let mut out = vec![0.0f32; oc * n];
    for o in 0..oc {
        for z in 0..nz {
            for x in 0..nx {
                for y in 0..ny {
                    let mut s = w.bias[o] as f64;
                    for i in 0..ic {
                        for kz in 0..3 {
                            for kx in 0..3 {
                                for ky in 0..3 {
                                    let zz = z as isize + (kz as isize - 1) * d as isize;
                                    let xx = x as isize + (kx as isize - 1) * d as isize;
                                    let yy = y as isize + (ky as isize - 1) * d as isize;
                                    if zz < 0
                                        || xx < 0
                                        || yy < 0
                                        || zz >= nz as isize
                                        || xx >= nx as isize
                                        || yy >= ny as isize
                                    {
                                        continue;
                                    }
                                    let v = input[i * n
                                        + (zz as usize * nx + xx as usize) * ny
                                        + yy as usize];
                                    s += (v * w.weight[(((o * ic + i) * 3 + kz) * 3 + kx) * 3 + ky])
                                        as f64;
                                }
                            }
                        }
                    }
                    out[o * n + (z * nx + x) * ny + y] = s as f32;
                }
            }
        }
    }
    out
}

pub(crate) fn weights(oc: usize, ic: usize, seed: &mut u64) -> ConvWeights {
    let mut next = || {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.6
    };
    ConvWeights {
        shape: vec![oc, ic, 3, 3, 3],
        weight: (0..oc * ic * 27).map(|_| next()).collect(),
        bias: (0..oc).map(|_| next()).collect(),
    }
}

/// The head from the closed form in spec §2.3, on the reference convolution.
fn head_ref(
    map: &[f32],
    dims: [usize; 3],
    c0: &ConvWeights,
    c1: &[ConvWeights],
    c2: &[ConvWeights],
    cc: &ConvWeights,
) -> Vec<f32> {
    let relu = |v: Vec<f32>| v.into_iter().map(|x| x.max(0.0)).collect::<Vec<_>>();
    let x0 = relu(conv3d_ref(map, 1, dims, c0, 1));
    let mut sum = x0.clone();
    for (d, (a, b)) in c1.iter().zip(c2).enumerate() {
        let t = relu(conv3d_ref(&x0, 8, dims, a, d + 1));
        let u = conv3d_ref(&t, 8, dims, b, d + 1);
        for (s, v) in sum.iter_mut().zip(u) {
            *s += v;
        }
    }
    conv3d_ref(&relu(sum), 8, dims, cc, 1)
}

/// Runs the head with `algo` on `isa` against the reference; returns the worst logit difference
/// `|a - b| / (1 + |a|)`, and the labels and logits (`[C][X][Y][Z]`).
pub(crate) fn check(
    dims: [usize; 3],
    isa: Isa,
    algo: HeadAlgo,
    tolerance: f32,
) -> (f32, Vec<u8>, Vec<f32>) {
    let mut seed = 7u64;
    let c0 = weights(8, 1, &mut seed);
    let c1: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
    let c2: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
    let cc = weights(20, 8, &mut seed);
    let [nz, nx, ny] = dims;
    let n = nz * nx * ny;
    let map: Vec<f32> = (0..n)
        .map(|i| ((i * 7919 % 13) as f32 - 6.0) / 4.0)
        .collect();
    let want = head_ref(&map, dims, &c0, &c1, &c2, &cc);
    let head = Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], isa)
        .unwrap()
        .with_algo(algo);
    let mut scratch = head.scratch().unwrap();
    let mut labels = vec![0u8; n];
    let mut logits = vec![0.0f32; 20 * n];
    // Twice: the second call reuses the scratch and must not see the first call's values. Once under
    // Miri, where a head call is minutes: the calls below reuse the scratch all the same.
    for _ in 0..if cfg!(miri) { 1 } else { 2 } {
        head.run(
            &map,
            &mut scratch,
            &mut labels,
            Some(&mut logits),
            None,
            None,
        )
        .unwrap();
    }
    let mut worst = 0.0f32;
    for c in 0..20 {
        for z in 0..nz {
            for x in 0..nx {
                for y in 0..ny {
                    let a = want[c * n + (z * nx + x) * ny + y];
                    let b = logits[c * n + (x * ny + y) * nz + z];
                    worst = worst.max((a - b).abs() / (1.0 + a.abs()));
                }
            }
        }
    }
    assert!(
        worst < tolerance,
        "{isa:?} {algo:?} {dims:?}: logits differ by {worst}"
    );
    for z in 0..nz {
        for x in 0..nx {
            for y in 0..ny {
                let l = labels[(x * ny + y) * nz + z] as usize;
                let got = logits[l * n + (x * ny + y) * nz + z];
                let max = (0..20)
                    .map(|c| logits[c * n + (x * ny + y) * nz + z])
                    .fold(f32::NEG_INFINITY, f32::max);
                assert_eq!(got, max, "label is not the arg-max at {z},{x},{y}");
            }
        }
    }
    // The observed-voxel rule: a hit voxel takes its first best non-empty class, the others keep
    // their labels.
    // Every third voxel, and every other one of those the head called empty (the others stay empty).
    let mut empties = 0;
    let hit: Vec<u8> = (0..n)
        .map(|i| {
            let empty = labels[i] == 0;
            empties += usize::from(empty);
            u8::from(i % 3 == 0 || (empty && empties % 2 == 1))
        })
        .collect();
    let mut observed = vec![0u8; n];
    head.run(&map, &mut scratch, &mut observed, None, Some(&hit), None)
        .unwrap();
    let mut relabelled = 0;
    for at in 0..n {
        if hit[at] == 0 {
            assert_eq!(observed[at], labels[at], "a voxel not hit changed at {at}");
            continue;
        }
        let score = |c: usize| logits[c * n + at];
        let best = (2..20).fold(1, |b, c| if score(c) > score(b) { c } else { b });
        assert_eq!(observed[at] as usize, best, "hit voxel {at}");
        relabelled += usize::from(labels[at] == 0);
    }
    assert!(
        relabelled > 0,
        "no hit voxel was empty: the rule went untested"
    );
    // A prior (fused coarse heads) is added to every voxel it covers, before the arg-max and in
    // the logits written; at 1:2 where the grid allows.
    let f = if dims.iter().all(|d| d % 2 == 0) {
        2
    } else {
        1
    };
    let (pz, px, py) = (nz / f, nx / f, ny / f);
    let pn = pz * px * py;
    let values: Vec<f32> = (0..20 * pn)
        .map(|i| ((i * 4099 % 17) as f32 - 8.0) / 3.0)
        .collect();
    let prior = Prior {
        values: &values,
        factor: f,
    };
    let (mut plabels, mut plogits) = (vec![0u8; n], vec![0.0f32; 20 * n]);
    head.run(
        &map,
        &mut scratch,
        &mut plabels,
        Some(&mut plogits),
        Some(&hit),
        Some(prior),
    )
    .unwrap();
    let mut moved = 0;
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                let at = (x * ny + y) * nz + z;
                let p_at = ((x / f) * py + y / f) * pz + z / f;
                let want: Vec<f32> = (0..20)
                    .map(|c| logits[c * n + at] + values[p_at * 20 + c])
                    .collect();
                for (c, w) in want.iter().enumerate() {
                    assert_eq!(
                        plogits[c * n + at],
                        *w,
                        "prior not added at {at}, class {c}"
                    );
                }
                let from = usize::from(hit[at] != 0);
                assert_eq!(plabels[at], arg_max_from(&want, from), "voxel {at}");
                moved += usize::from(plabels[at] != observed[at]);
            }
        }
    }
    assert!(
        moved > 0,
        "the prior changed no label: the test tests nothing"
    );
    (worst, labels, logits)
}

/// The first maximum wins (ONNX ArgMax), counting from `from`; a NaN never wins over a number.
#[test]
fn arg_max_takes_the_first_maximum_from_its_start() {
    assert_eq!(arg_max_from(&[0.5, 2.0, 1.0, 2.0], 0), 1);
    assert_eq!(arg_max_from(&[9.0, 2.0, 1.0, 2.0], 0), 0);
    assert_eq!(arg_max_from(&[9.0, 2.0, 1.0, 3.0], 1), 3);
    assert_eq!(arg_max_from(&[1.0, 1.0, 1.0], 1), 1);
    assert_eq!(arg_max_from(&[0.0, f32::NAN, 4.0, 3.0], 0), 2);
    assert_eq!(arg_max_from(&[-1.0, -2.0, f32::NAN], 0), 0);
    assert_eq!(arg_max_from(&[-1.0], 1), 1);
    // Against the definition on pseudo-random rows with ties.
    let mut s = 7u64;
    for _ in 0..2000 {
        let row: Vec<f32> = (0..20)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                ((s >> 60) as f32) - 8.0
            })
            .collect();
        for from in [0, 1] {
            let top = row[from..].iter().copied().fold(f32::MIN, f32::max);
            let want = from + row[from..].iter().position(|&v| v == top).unwrap();
            assert_eq!(
                arg_max_from(&row, from) as usize,
                want,
                "{row:?} from {from}"
            );
        }
    }
}
