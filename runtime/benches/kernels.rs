//! Throughput of the native kernels at SemanticKITTI size, per instruction set and thread count.
//! Run: `cargo bench -p lmsc-runtime --bench kernels` (`ONLY=head`, `ONLY=2d` or `ONLY=blocks` for one part, `RUNS=N`,
//! `PORTABLE=0` to skip the slow portable build). Prints figures; asserts nothing.
//!
//! The 1:1 head is 31.3 GMAC (spec §2.4) computed directly; GMAC/s and GFLOP/s (2 per MAC) here are that
//! count over the measured time for both head algorithms, so the Winograd head's figure is what a direct
//! kernel would need to match it, and compares with the machine's FMA peak (2 cores x 2 FMA x 8 lanes x
//! 2 x 2.45 GHz = 157 GFLOP/s on a Zen 3) and with ONNX Runtime's Conv3d (~18 GMAC/s). The direct and
//! Winograd heads alternate in this process over `ROUNDS` rounds (default 3), as the machine's speed
//! drifts; each line is one round's median.
//!
//! The encoder blocks after the first (`Encoder_block2-4` + `conv_out_scale_1_8`, 0.94 GMAC counted
//! directly) run as Winograd F(2x2,3x3); their GFLOP/s are likewise the direct count over the time.

#[path = "../tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::voxel::unpack_bits;
use lmsc_runtime::native::conv2d::{self, Conv2d, Outputs as Outputs2d};
use lmsc_runtime::native::encoder::{Conv3x3, Outputs};
use lmsc_runtime::native::head::Head;
use lmsc_runtime::native::head::HeadAlgo;
use lmsc_runtime::native::plane::Plane;
use lmsc_runtime::native::simd::Isa;
use lmsc_runtime::native::stem::Stem;
use lmsc_runtime::native::ConvWeights;
use ndarray::Array3;

fn weights(shape: &[usize], seed: &mut u64) -> ConvWeights {
    let n: usize = shape.iter().product();
    let mut next = || {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.3
    };
    ConvWeights {
        shape: shape.to_vec(),
        weight: (0..n).map(|_| next()).collect(),
        bias: (0..shape[0]).map(|_| next()).collect(),
    }
}

fn median_ms(runs: usize, f: impl FnMut()) -> f64 {
    common::time_ms(runs, f).0
}

fn main() -> anyhow::Result<()> {
    let runs: usize = std::env::var("RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let mut seed = 1;
    let c0 = weights(&[8, 1, 3, 3, 3], &mut seed);
    let c1: Vec<_> = (0..3)
        .map(|_| weights(&[8, 8, 3, 3, 3], &mut seed))
        .collect();
    let c2: Vec<_> = (0..3)
        .map(|_| weights(&[8, 8, 3, 3, 3], &mut seed))
        .collect();
    let cc = weights(&[20, 8, 3, 3, 3], &mut seed);
    // Widest first; the portable fallback is ~10x slower: skip it with PORTABLE=0.
    let mut isas: Vec<Isa> = Isa::available().into_iter().rev().collect();
    if isas.len() > 1 && std::env::var("PORTABLE").is_ok_and(|v| v == "0") {
        isas.retain(|i| !i.is_portable());
    }
    println!("{}", lmsc_runtime::native::simd::coverage_line());
    println!("CPU: {}", lmsc_runtime::host::cpu_model());
    let rounds: usize = std::env::var("ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("native kernels, median of {runs} (load: {})", load());
    // ONLY=head or ONLY=2d runs one half.
    let only = std::env::var("ONLY").unwrap_or_default();
    if only.is_empty() || only == "blocks" {
        encoder_blocks(&isas, cores, runs, rounds, &mut seed)?;
    }
    if only == "blocks" {
        return Ok(());
    }
    let heads: &[([usize; 3], &str)] = if only == "2d" {
        &[]
    } else {
        &[
            ([32, 256, 256], "1:1"),
            ([16, 128, 128], "1:2"),
            ([4, 32, 32], "1:8"),
        ]
    };
    for &(dims, label) in heads {
        let n: usize = dims.iter().product();
        let gmac = n as f64 * (8.0 * 27.0 + 6.0 * 8.0 * 8.0 * 27.0 + 20.0 * 8.0 * 27.0) / 1e9;
        let map: Vec<f32> = (0..n)
            .map(|i| ((i * 7919 % 17) as f32 - 8.0) / 8.0)
            .collect();
        for &isa in &isas {
            for threads in [1, cores] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()?;
                let mut labels = vec![0u8; n];
                let mut best = [f64::INFINITY; 2];
                for round in 0..rounds {
                    for (i, algo) in [HeadAlgo::Direct, HeadAlgo::Winograd]
                        .into_iter()
                        .enumerate()
                    {
                        let head =
                            Head::new(dims, &c0, &c1, &c2, &cc, &[1, 2, 3], isa)?.with_algo(algo);
                        let mut scratch = head.scratch()?;
                        let ms = median_ms(runs, || {
                            pool.install(|| {
                                head.run(&map, &mut scratch, &mut labels, None, None, None)
                            })
                            .expect("head run");
                        });
                        best[i] = best[i].min(ms);
                        println!(
                            "head {label:<4} {:<9} {:<8} {threads} thread(s) round {round}: {ms:9.1} ms  \
                             {:6.1} GMAC/s {:6.1} GFLOP/s (direct count)  load {}",
                            isa.name(),
                            algo.name(),
                            gmac / (ms / 1e3),
                            2.0 * gmac / (ms / 1e3),
                            load()
                        );
                    }
                }
                println!(
                    "head {label:<4} {:<9} {threads} thread(s) best of {rounds} rounds: direct {:.1} ms \
                     ({:.1} GFLOP/s), winograd {:.1} ms ({:.1} GFLOP/s), winograd/direct {:.2}",
                    isa.name(),
                    best[0],
                    2.0 * gmac / (best[0] / 1e3),
                    best[1],
                    2.0 * gmac / (best[1] / 1e3),
                    best[1] / best[0]
                );
            }
        }
    }
    if only == "head" {
        return Ok(());
    }
    // The 2D kernels' work depends on where the voxels are, so they run on a real frame.
    let packed = common::fixture_bytes("000000.voxels.bin");
    let occ = Array3::from_shape_vec((256, 256, 32), unpack_bits(&packed, 256 * 256 * 32))?;
    let stem_w = weights(&[32, 32, 3, 3], &mut seed);
    let conv = weights(&[32, 32, 3, 3], &mut seed);
    let mut plane = Plane::zeros(32, 256, 256)?;
    let mut occupied = vec![0u8; 256 * 256];
    let mut full = vec![0.0; 32 * 256 * 256];
    let mut pooled = vec![0.0; 32 * 128 * 128];
    println!(
        "2D kernels on SemanticKITTI 00/000000 ({:.2}% occupied; the dense convolutions are 0.60 GMAC each)",
        occ.iter().filter(|&&v| v != 0).count() as f64 / occ.len() as f64 * 100.0
    );
    for &isa in &isas {
        let stem = Stem::new(&stem_w, 32, isa)?;
        let next = Conv3x3::new(&conv, &stem.constant(), isa)?;
        for threads in [1, cores] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?;
            let stem_ms = median_ms(runs.max(5), || {
                pool.install(|| stem.run(occ.view(), &mut plane, &mut occupied))
                    .expect("stem run")
            });
            let pooled_ms = median_ms(runs.max(5), || {
                pool.install(|| {
                    next.run(
                        &plane,
                        &occupied,
                        Outputs {
                            full: None,
                            pooled: Some(&mut pooled),
                        },
                    )
                })
                .expect("encoder run")
            });
            let both_ms = median_ms(runs.max(5), || {
                pool.install(|| {
                    next.run(
                        &plane,
                        &occupied,
                        Outputs {
                            full: Some(&mut full),
                            pooled: Some(&mut pooled),
                        },
                    )
                })
                .expect("encoder run")
            });
            println!(
                "{:<9} {threads} thread(s): stem {stem_ms:6.2} ms | encoder conv pooled only {pooled_ms:6.2} ms, \
                 full + pooled (1:1) {both_ms:6.2} ms",
                isa.name()
            );
        }
    }
    Ok(())
}

/// `Encoder_block2-4` and `conv_out_scale_1_8` at full size (the maps they read: 128, 64, 32 pixels
/// square), Winograd, with the pools fused as the engine runs them.
fn encoder_blocks(
    isas: &[Isa],
    cores: usize,
    runs: usize,
    rounds: usize,
    seed: &mut u64,
) -> anyhow::Result<()> {
    // (C_in, C_out, map side, whether the next block pools this output)
    const LAYERS: [(usize, usize, usize, bool); 7] = [
        (32, 48, 128, false),
        (48, 48, 128, true),
        (48, 64, 64, false),
        (64, 64, 64, true),
        (64, 80, 32, false),
        (80, 80, 32, false),
        (80, 4, 32, false),
    ];
    let gmac: f64 = LAYERS
        .iter()
        .map(|&(ci, co, n, _)| (n * n * 9 * ci * co) as f64)
        .sum::<f64>()
        / 1e9;
    for &isa in isas.iter().filter(|i| !i.is_portable()) {
        let l = conv2d::lanes(isa);
        let convs = LAYERS
            .iter()
            .enumerate()
            .map(|(i, &(ci, co, _, _))| {
                Conv2d::new(&weights(&[co, ci, 3, 3], seed), i + 1 < LAYERS.len(), isa)
            })
            .collect::<lmsc_runtime::Result<Vec<_>>>()?;
        // planes[i] is layer i's input; the last is the 1:8 output.
        let mut planes: Vec<Plane> = LAYERS
            .iter()
            .map(|&(ci, _, n, _)| Plane::zeros(conv2d::padded(ci, l), n, n))
            .collect::<lmsc_runtime::Result<_>>()?;
        planes.push(Plane::zeros(conv2d::padded(4, l), 32, 32)?);
        let input = &mut planes[0];
        let (ci, _, n, _) = LAYERS[0];
        let map: Vec<f32> = (0..ci * n * n)
            .map(|i| ((i * 7919 % 13) as f32) / 13.0)
            .collect();
        input.fill_from_channel_major(ci, &map)?;
        for threads in [1, cores] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?;
            let mut best = f64::INFINITY;
            for round in 0..rounds {
                let ms = median_ms(runs.max(5), || {
                    pool.install(|| {
                        for (i, &(_, _, _, pools)) in LAYERS.iter().enumerate() {
                            let (done, rest) = planes.split_at_mut(i + 1);
                            let out = if pools {
                                Outputs2d {
                                    full: None,
                                    pooled: Some(&mut rest[0]),
                                }
                            } else {
                                Outputs2d {
                                    full: Some(&mut rest[0]),
                                    pooled: None,
                                }
                            };
                            convs[i].run(&done[i], out).expect("encoder block run");
                        }
                    })
                });
                best = best.min(ms);
                println!(
                    "encoder blocks 2-4 {:<9} {threads} thread(s) round {round}: {ms:7.2} ms  {:6.1} GFLOP/s \
                     (direct count {gmac:.2} GMAC)  load {}",
                    isa.name(),
                    2.0 * gmac / (ms / 1e3),
                    load()
                );
            }
            println!(
                "encoder blocks 2-4 {:<9} {threads} thread(s) best of {rounds} rounds: {best:.2} ms, {:.1} GFLOP/s",
                isa.name(),
                2.0 * gmac / (best / 1e3)
            );
        }
    }
    Ok(())
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}
