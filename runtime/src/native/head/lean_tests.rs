//! The lean gate ([`GateRule::lean`]): its rings cover every read past what it computes, and its
//! output depends on the frame alone, never on what the scratch held before.

use super::gate::{GateRule, Sets, BLOCK};
use super::tests::weights;
use super::{Head, HeadAlgo, Prior};
use crate::native::simd::Isa;

/// Voxel (z, x, y) is in `set`.
fn has(s: &Sets, set: &[u64], z: usize, x: usize, y: usize) -> bool {
    set[x * s.nz + z] >> (y / BLOCK) & 1 == 1
}

/// Every voxel a convolution of dilation `d` on `outputs` reads (z and x within `d`, y within the
/// Winograd tile's `4d`) is in `a` or `b`.
fn covered(s: &Sets, outputs: &[u64], d: usize, a: &[u64], b: &[u64], what: &str) {
    let ny = s.nyb * BLOCK;
    let (d, dy) = (d as isize, 4 * d as isize);
    for x in 0..s.nx {
        for z in 0..s.nz {
            for y in (0..ny).filter(|&y| has(s, outputs, z, x, y)) {
                for dz in -d..=d {
                    for dx in -d..=d {
                        for ddy in -dy..=dy {
                            let (zz, xx, yy) = (z as isize + dz, x as isize + dx, y as isize + ddy);
                            if zz < 0 || xx < 0 || yy < 0 {
                                continue;
                            }
                            let (zz, xx, yy) = (zz as usize, xx as usize, yy as usize);
                            if zz >= s.nz || xx >= s.nx || yy >= ny {
                                continue;
                            }
                            assert!(
                                has(s, a, zz, xx, yy) || has(s, b, zz, xx, yy),
                                "{what}: ({z},{x},{y}) reads ({zz},{xx},{yy}), neither computed nor zeroed"
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn lean_rings_cover_every_read_and_the_sets_shrink() {
    let dims: [usize; 3] = if cfg!(miri) {
        [12, 16, 96]
    } else {
        [16, 32, 128]
    };
    let [nz, nx, ny] = dims;
    let nyb = ny.div_ceil(BLOCK);
    // One seeded block near the middle, one at a corner.
    let mut seed = vec![0u64; nz * nx];
    seed[(nx / 2) * nz + nz / 2] = 1 << (nyb / 2);
    seed[0] = 1;
    let dilations = [1, 2, 3];
    let mut exact = Sets::default();
    exact.build(
        &seed,
        dims,
        GateRule::exact(),
        &dilations,
        HeadAlgo::Winograd,
    );
    for r in [0, 1, 2] {
        let rule = GateRule {
            lean: Some(r),
            ..GateRule::exact()
        };
        let mut s = Sets::default();
        s.build(&seed, dims, rule, &dilations, HeadAlgo::Winograd);
        assert_eq!(
            s.classes, exact.classes,
            "lean {r}: the labelled set changed"
        );
        assert_eq!(s.sum, exact.sum, "lean {r}: the residual sum's set changed");
        for (b, &d) in dilations.iter().enumerate() {
            covered(&s, &s.sum, d, &s.t[b], &s.t_zero[b], "conv2 reads t");
            covered(&s, &s.t[b], d, &s.x0, &s.x0_zero, "conv1 reads x0");
            assert!(s.t[b].iter().zip(&s.t_zero[b]).all(|(a, z)| a & z == 0));
        }
        covered(&s, &s.sum, 0, &s.x0, &s.x0_zero, "the residual reads x0");
        assert!(s.x0.iter().zip(&s.x0_zero).all(|(a, z)| a & z == 0));
        assert!(
            s.x0_fraction() < exact.x0_fraction(),
            "lean {r}: conv0 computes {} of the grid, exact {}",
            s.x0_fraction(),
            exact.x0_fraction()
        );
    }
    // A reach past every dilation is the exact rule, no ring; the direct head ignores the rule.
    for (reach, algo) in [(3, HeadAlgo::Winograd), (1, HeadAlgo::Direct)] {
        let rule = GateRule {
            lean: Some(reach),
            ..GateRule::exact()
        };
        let mut s = Sets::default();
        s.build(&seed, dims, rule, &dilations, algo);
        let mut e = Sets::default();
        e.build(&seed, dims, GateRule::exact(), &dilations, algo);
        assert_eq!((&s.x0, &s.t), (&e.x0, &e.t), "lean {reach} {algo:?}");
        assert!(s
            .x0_zero
            .iter()
            .chain(s.t_zero.iter().flatten())
            .all(|&w| w == 0));
    }
}

/// The lean Winograd head on every ISA: a call after one on other data (everything occupied, other
/// values) gives bit for bit what a fresh scratch gives, so the rings really are zeroed; and a reach
/// past every dilation gives the exact rule's output.
#[test]
fn a_lean_gate_gives_the_same_output_whatever_the_scratch_held() {
    let dims: [usize; 3] = if cfg!(miri) { [2, 2, 16] } else { [6, 10, 40] };
    let [nz, nx, ny] = dims;
    let n = nz * nx * ny;
    let mut seed = 23u64;
    let c0 = weights(8, 1, &mut seed);
    let c1: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
    let c2: Vec<_> = (0..3).map(|_| weights(8, 8, &mut seed)).collect();
    let cc = weights(20, 8, &mut seed);
    let map: Vec<f32> = (0..n).map(|i| f32::from(i % 13 == 0)).collect();
    let stale: Vec<f32> = (0..n).map(|i| ((i * 31 % 7) as f32) - 3.0).collect();
    // A 1:1 prior: empty but for one voxel; all occupied for the stale call.
    let mut values: Vec<f32> = (0..n * 20)
        .map(|i| if i % 20 == 0 { 0.0 } else { -20.0 })
        .collect();
    values[((nx / 2 * ny + ny / 2) * nz + nz / 2) * 20 + 7] = 4.0;
    let all: Vec<f32> = (0..n * 20).map(|i| f32::from(i % 20 == 1)).collect();
    let run = |head: &Head, s: &mut super::Scratch, map: &[f32], values: &[f32]| {
        let (mut l, mut g) = (vec![0u8; n], vec![0.0f32; 20 * n]);
        let prior = Prior { values, factor: 1 };
        head.run(map, s, &mut l, Some(&mut g), None, Some(prior))
            .unwrap();
        (l, g.iter().map(|v| v.to_bits()).collect::<Vec<u32>>())
    };
    for isa in Isa::available() {
        let head = |rule: GateRule| {
            let mut h = Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], isa)
                .unwrap()
                .with_algo(HeadAlgo::Winograd);
            h.set_gate(Some(rule));
            h
        };
        let lean = head(GateRule {
            margin: 0,
            lean: Some(1),
            ..GateRule::exact()
        });
        let fresh = run(&lean, &mut lean.scratch().unwrap(), &map, &values);
        let mut s = lean.scratch().unwrap();
        run(&lean, &mut s, &stale, &all);
        assert!(s.last_gate().unwrap().x0_fraction() == 1.0);
        let again = run(&lean, &mut s, &map, &values);
        assert!(
            s.last_gate().unwrap().x0_fraction() < 1.0,
            "{isa:?}: nothing was gated out"
        );
        assert!(fresh == again, "{isa:?}: the lean head read stale scratch");
        let exact = head(GateRule {
            margin: 0,
            ..GateRule::exact()
        });
        let wide = head(GateRule {
            margin: 0,
            lean: Some(3),
            ..GateRule::exact()
        });
        let e = run(&exact, &mut exact.scratch().unwrap(), &map, &values);
        let w = run(&wide, &mut wide.scratch().unwrap(), &map, &values);
        assert!(e == w, "{isa:?}: lean 3 differs from exact");
    }
}
