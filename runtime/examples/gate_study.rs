//! Gated vs ungated 1:1 head on real frames (issue 41): label agreement, the IoU of the gated labels
//! against the ungated ones, the active fraction, and the 1:1 time of both, alternated frame by frame.
//!
//! ```text
//! cargo run --release -p lmsc-runtime --example gate_study -- models ROUNDS VOXELS.bin...
//! ```
//! `LMSC_GATE_MARGIN` / `LMSC_GATE_THRESHOLD` / `LMSC_GATE_LEAN` (the lean reach, or `exact`) try another rule; `LMSC_GATE_COARSE=0` gates the
//! 1:1 head only (not the fused 1:2 head under the 1:4 one); `LMSC_BASELINE=gated` compares against
//! that 1:1-only gate instead of the ungated head, `LMSC_BASELINE=exact` against the exact rule; `THREADS` (default 2).

use lmsc_runtime::engine::{Engine, EngineOptions, Gate, Want};
use lmsc_runtime::formats::voxel::{read_occupancy, Release};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::native::head::gate::GateRule;
use ndarray::ArrayView3;
use std::time::Instant;

fn main() -> lmsc_runtime::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (models, rounds, files) = match args.as_slice() {
        [m, r, f @ ..] if !f.is_empty() => (m, r.parse::<usize>().unwrap_or(3), f),
        _ => {
            eprintln!("usage: gate_study MODELS ROUNDS VOXELS.bin...");
            std::process::exit(2);
        }
    };
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    let mut rule = GateRule::default();
    if let Some(m) = env("LMSC_GATE_MARGIN") {
        rule.margin = m as usize;
    }
    if let Some(t) = env("LMSC_GATE_THRESHOLD") {
        rule.threshold = t as f32;
    }
    match std::env::var("LMSC_GATE_LEAN").as_deref() {
        Ok("exact") => rule.lean = None,
        Ok(r) => match r.parse() {
            Ok(n) => rule.lean = Some(n),
            Err(_) => {
                eprintln!("LMSC_GATE_LEAN={r:?}: give `exact` or a number of voxels");
                std::process::exit(2);
            }
        },
        Err(_) => {}
    }
    let threads = env("THREADS").map_or(2, |t| t as usize);
    println!(
        "cpu: {} ({} cores visible), {}",
        lmsc_runtime::host::cpu_model(),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        lmsc_runtime::native::simd::coverage_line()
    );
    println!(
        "rule: margin {} threshold {} lean {:?}, {threads} threads",
        rule.margin, rule.threshold, rule.lean
    );
    let coarse = env("LMSC_GATE_COARSE").is_none_or(|v| v != 0.0);
    let base = std::env::var("LMSC_BASELINE").unwrap_or_default();
    let gated_base = base == "gated";
    let exact_base = base == "exact";
    println!(
        "candidate: gated{}; baseline: {}",
        if coarse {
            ", fused 1:2 head too"
        } else {
            " 1:1 head only"
        },
        if gated_base {
            "gated 1:1 head only"
        } else if exact_base {
            "the exact rule, fused 1:2 head too"
        } else {
            "ungated"
        }
    );
    let open = |gate, gate_coarse, rule| {
        Engine::open_with(
            models,
            &EngineOptions {
                threads: Some(threads),
                scales: Some(vec![Scale::S1_1]),
                gate,
                gate_rule: Some(rule),
                gate_coarse,
                ..EngineOptions::default()
            },
        )
    };
    let off = match (gated_base, exact_base) {
        (true, _) => open(Gate::On, false, rule)?,
        (_, true) => open(Gate::On, true, GateRule::exact())?,
        _ => open(Gate::Off, false, rule)?,
    };
    let on = open(Gate::On, coarse, rule)?;
    let (mut coarse_off, mut coarse_on) = (Vec::new(), Vec::new());
    let dims = GridDims::new(256, 256, 32);
    let frames: Vec<Vec<u8>> = files
        .iter()
        .map(|f| read_occupancy(f.as_ref(), dims, Release::V1_0))
        .collect::<lmsc_runtime::Result<_>>()?;
    let (mut t_off, mut t_on) = (Vec::new(), Vec::new());
    let (mut same, mut total, mut inter, mut union) = (0u64, 0u64, 0u64, 0u64);
    let mut worst = 1.0f64;
    for round in 0..rounds {
        for (i, occ) in frames.iter().enumerate() {
            let view = ArrayView3::from_shape((256, 256, 32), occ.as_slice())
                .map_err(|e| lmsc_runtime::Error::InvalidInput(e.to_string()))?;
            // Alternated, and the order swapped every other frame.
            let run = |e: &Engine| -> lmsc_runtime::Result<(Vec<u8>, f64)> {
                let t = Instant::now();
                let c = e.complete_one(view, Scale::S1_1, Want::LABELS)?;
                Ok((
                    c.labels.iter().copied().collect(),
                    t.elapsed().as_secs_f64() * 1e3,
                ))
            };
            let ((a, ta), (b, tb)) = if (round + i) % 2 == 0 {
                let a = run(&off)?;
                (a, run(&on)?)
            } else {
                let b = run(&on)?;
                (run(&off)?, b)
            };
            // Each engine keeps its own last call's stages.
            let coarse_ms = |e: &Engine| {
                e.last_stages(Scale::S1_1)
                    .map_or(f64::NAN, |s| s.coarse.as_secs_f64() * 1e3)
            };
            if round > 0 || rounds == 1 {
                t_off.push(ta);
                t_on.push(tb);
                coarse_off.push(coarse_ms(&off));
                coarse_on.push(coarse_ms(&on));
            }
            if round == 0 {
                let agree = a.iter().zip(&b).filter(|(x, y)| x == y).count() as u64;
                let n = a.len() as u64;
                let i_ = a
                    .iter()
                    .zip(&b)
                    .filter(|(x, y)| **x != 0 && **y != 0)
                    .count() as u64;
                let u_ = a
                    .iter()
                    .zip(&b)
                    .filter(|(x, y)| **x != 0 || **y != 0)
                    .count() as u64;
                let [act, x0] = on.last_gate(Scale::S1_1).unwrap_or([f64::NAN; 2]);
                println!(
                    "{}: agreement {:.4}%  occupied IoU gated vs ungated {:.4}  active {:.1}% (conv0 {:.1}%)  {ta:.0} vs {tb:.0} ms",
                    files[i],
                    100.0 * agree as f64 / n as f64,
                    i_ as f64 / u_.max(1) as f64,
                    100.0 * act,
                    100.0 * x0
                );
                worst = worst.min(agree as f64 / n as f64);
                (same, total, inter, union) = (same + agree, total + n, inter + i_, union + u_);
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mo, mg) = (median(&mut t_off), median(&mut t_on));
    let (co, cg) = (median(&mut coarse_off), median(&mut coarse_on));
    println!("fused coarse heads, median: baseline {co:.0} ms, candidate {cg:.0} ms");
    println!(
        "all {} frames: agreement {:.4}% (worst frame {:.4}%), occupied IoU {:.4}; 1:1 median baseline {mo:.0} ms, candidate {mg:.0} ms: {:.2}x",
        frames.len(),
        100.0 * same as f64 / total as f64,
        100.0 * worst,
        inter as f64 / union.max(1) as f64,
        mg / mo
    );
    Ok(())
}
