//! Generates a synthetic set and prints its speed and statistics:
//! `cargo run --release -p lmsc-datagen --example synth_bench -- OUT [FRAMES] [SEQUENCES] [BEAMS] [THREADS]`.

use lmsc_datagen::stats::dataset_stats;
use lmsc_datagen::synth::{generate, SynthOptions};
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(out) = args.get(1) else {
        anyhow::bail!("usage: synth_bench OUT [FRAMES] [SEQUENCES] [BEAMS] [THREADS]");
    };
    let arg = |i: usize, d: usize| -> anyhow::Result<usize> {
        Ok(args.get(i).map(|s| s.parse()).transpose()?.unwrap_or(d))
    };
    let opts = SynthOptions {
        frames_per_sequence: arg(2, 20)?,
        sequences: arg(3, 1)?,
        beams: arg(4, 64)?,
        threads: arg(5, 2)?,
        ..Default::default()
    };
    let out = PathBuf::from(out);
    let s = generate(&out, &opts, true)?;
    for q in &s.sequences {
        println!(
            "{}: {} scans, {:.0} points/scan, scans in {:.2} s",
            q.dir.display(),
            q.frames,
            q.mean_points,
            q.scan_seconds
        );
        if let Some(l) = &q.ssc {
            println!(
                "  labels: {} frames in {:.2} s on {} threads, {:.3} s/frame/thread (aggregate {:.3} s, visibility {:.3} s, {} steps)",
                l.frames.len(),
                l.seconds,
                l.threads,
                l.seconds_per_frame,
                l.mean_frame.aggregate_s,
                l.mean_frame.visibility_s,
                l.mean_frame.steps
            );
        }
    }
    println!(
        "simulation: {:.2} scans/s; total {:.1} s",
        s.scans_per_second, s.seconds
    );
    print!("{}", dataset_stats(&out, opts.grid)?.table());
    Ok(())
}
