//! Times the SSC label builder on a sequence: `cargo run --release -p lmsc-datagen --example ssc_bench --
//! SEQ_DIR [THREADS] [MAX_FRAMES]`. Writes into a temporary directory, never into SEQ_DIR, or into
//! `$SSC_BENCH_OUT` when set (to compare outputs across builder versions).
//!
//! Besides wall time it prints the process's CPU time: on a VM whose cores are shared (steal time), wall
//! time per frame can be far above CPU time, and CPU time is the figure that compares builds.

use lmsc_datagen::ssc_labels::{build_sequence, SscOptions};
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(seq) = args.get(1) else {
        anyhow::bail!("usage: ssc_bench SEQ_DIR [THREADS] [MAX_FRAMES]");
    };
    let threads: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(2);
    let max_frames: Option<usize> = args.get(3).map(|s| s.parse()).transpose()?;
    let out = tempfile::tempdir()?;
    let out_dir =
        std::env::var_os("SSC_BENCH_OUT").map_or_else(|| out.path().to_path_buf(), PathBuf::from);
    let opts = SscOptions {
        threads,
        out_dir: Some(out_dir),
        max_frames,
        ..Default::default()
    };
    let cpu0 = process_cpu_s();
    let s = build_sequence(&PathBuf::from(seq), &opts, true)?;
    let cpu = process_cpu_s().zip(cpu0).map(|(b, a)| b - a);
    println!(
        "{} frames ({} skipped) of {} scans in {:.2} s on {} threads: {:.3} s per frame per thread, {:.2} frames/s",
        s.frames.len(),
        s.skipped.len(),
        s.scans,
        s.seconds,
        s.threads,
        s.seconds_per_frame,
        s.frames.len() as f64 / s.seconds
    );
    let m = &s.mean_frame;
    println!(
        "per frame: aggregate {:.3} s, visibility {:.3} s ({} traces, {} steps, {:.1} ns/step)",
        m.aggregate_s,
        m.visibility_s,
        m.traces,
        m.steps,
        m.visibility_s * 1e9 / m.steps.max(1) as f64
    );
    if let Some(cpu) = cpu {
        let n = s.frames.len().max(1) as f64;
        println!(
            "CPU {:.2} s ({:.3} s per frame): {:.2} frames/s on {} fully available cores",
            cpu,
            cpu / n,
            n * s.threads as f64 / cpu,
            s.threads
        );
    }
    Ok(())
}

/// User + system CPU time of this process (all threads) in seconds, from `getrusage`.
fn process_cpu_s() -> Option<f64> {
    lmsc_runtime::host::process_cpu_s()
}
