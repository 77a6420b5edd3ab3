//! Times the visibility pass alone (min of N runs of this thread's CPU time, from Linux's
//! /proc/thread-self/schedstat, so other processes' load counts less) on frame 0 of a sequence:
//! `cargo run --release -p lmsc-datagen --example vis_bench -- SEQ_DIR [RUNS]`.

use lmsc_datagen::ssc_labels::sequence::Sequence;
use lmsc_datagen::ssc_labels::{future_window, pose, raycast, GridFrame, InputRule};
use lmsc_runtime::grid::GridDims;
use std::path::PathBuf;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(dir) = args.get(1) else {
        anyhow::bail!("usage: vis_bench SEQ_DIR [RUNS]");
    };
    let runs: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let seq = Sequence::open(&PathBuf::from(dir), None)?;
    let dims = GridDims::SEMANTIC_KITTI;
    let frame = GridFrame::for_dims(dims);
    let va_inv = pose::invert_pose(&seq.poses[0], 0)?;
    let mut occupied = vec![0u8; dims.len()];
    let mut sensors = Vec::new();
    for t in std::iter::once(0).chain(future_window(0, 70, seq.len())) {
        let scan = seq.load(t)?;
        let m = pose::relative(&va_inv, &seq.poses[t]);
        if t > 0 {
            sensors.push(pose::translation(&m));
        }
        for p in &scan.xyz {
            if let Some(v) = frame.voxel_of(pose::apply(&m, *p)) {
                occupied[v] = 1;
            }
        }
    }
    let _ = InputRule::default();
    let mut best = f64::INFINITY;
    let mut stats = None;
    for _ in 0..runs {
        let t0 = Instant::now();
        let c0 = thread_cpu_s();
        let m = raycast::visibility(&frame, &occupied, &sensors);
        let cpu = thread_cpu_s().zip(c0).map(|(b, a)| b - a);
        best = best.min(cpu.unwrap_or_else(|| t0.elapsed().as_secs_f64()));
        stats = Some(m.stats);
    }
    if let Some(s) = stats {
        println!(
            "{} future passes: best {:.3} s, {} visits, {} traces, {} steps, {:.2} ns/step",
            sensors.len(),
            best,
            s.visits,
            s.traces,
            s.steps,
            best * 1e9 / s.steps as f64
        );
    }
    Ok(())
}

/// CPU time of this thread in seconds, where Linux reports it.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}
