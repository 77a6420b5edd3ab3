//! Times the SSC label builder on a sequence: `cargo run --release -p lmsc-datagen --example ssc_bench --
//! SEQ_DIR [THREADS] [MAX_FRAMES]`. Writes into a temporary directory, never into SEQ_DIR, or into
//! `$SSC_BENCH_OUT` when set (to compare outputs across builder versions).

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
    let s = build_sequence(&PathBuf::from(seq), &opts, true)?;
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
    Ok(())
}
