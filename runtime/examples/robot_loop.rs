//! A robot's perception loop: LiDAR scans arrive at 10 Hz; each is voxelized and completed at the finest
//! scale whose expected latency fits what is left of the scan's deadline (anytime inference).
//!
//! Latency model: one calibration run per scale at start-up, then a single "load factor" (observed time /
//! calibrated time, as an exponential moving average) learned from whichever scale runs. Only one scale
//! runs per scan, so per-scale averages would go stale for the scales not chosen; a shared factor lets a
//! busy or idle CPU move every estimate at once. When a scan is late the loop skips to the newest one, as a
//! real consumer of a sensor topic would, and counts the scans it dropped.
//!
//! ```text
//! cargo run --release -p lmsc-runtime --example robot_loop -- --models DIR [--scans DIR | --synthetic]
//!     [--hz 10] [--deadline-ms 100] [--frames 30] [--threads N] [--chooser calibrated|anytime]
//! ```
//! `--chooser anytime` picks with the ROS nodes' deadline rule instead ([`lmsc_runtime::anytime`]:
//! start coarsest, one finer per scan while the measured latency fits, one coarser after a miss),
//! after the nodes' warm-up ([`Engine::warm_up`]), timing voxelization and inference as they do.
//! Without `--scans` it replays the real scans in `$LMSC_SHARED/data/semantickitti-mini/sequences/00/velodyne`.

use anyhow::{bail, Context, Result};
use clap::Parser;
use lmsc_runtime::anytime::AnytimeScale;
use lmsc_runtime::engine::{Engine, EngineOptions, Kernels, Want};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::latency::percentile_ms;
use lmsc_runtime::voxelize::voxelize;
use ndarray::ArrayView3;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
struct Args {
    /// Models directory (manifest.json + lmsc_*.onnx) or one graph.
    #[arg(long)]
    models: PathBuf,
    /// Folder of KITTI velodyne .bin scans to replay (cycled).
    #[arg(long, conflicts_with = "synthetic")]
    scans: Option<PathBuf>,
    /// Generate scans (ground plane and a few boxes) instead of reading files.
    #[arg(long)]
    synthetic: bool,
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// Time from a scan's arrival to its completed grid [default: one scan period].
    #[arg(long)]
    deadline_ms: Option<f64>,
    #[arg(long, default_value_t = 30)]
    frames: usize,
    #[arg(long)]
    threads: Option<usize>,
    /// Fraction of the remaining budget kept free for latency jitter.
    #[arg(long, default_value_t = 0.1)]
    margin: f64,
    /// Weight of the newest scan in the load-factor moving average.
    #[arg(long, default_value_t = 0.3)]
    ema: f64,
    /// native, native-int8 (faster coarse scales; graphs exported with --calibrate) or onnx.
    #[arg(long, default_value = "native")]
    kernels: Kernels,
    /// How the scale is picked: this loop's calibrated latency model, or the ROS nodes' rule.
    #[arg(long, value_enum, default_value_t = Chooser::Calibrated)]
    chooser: Chooser,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Chooser {
    Calibrated,
    Anytime,
}

/// Expected latency per scale: calibrated time x a shared load factor learned online.
struct LatencyModel {
    calibrated: BTreeMap<Scale, f64>,
    load: f64,
    alpha: f64,
}

impl LatencyModel {
    fn estimate(&self, scale: Scale) -> Option<f64> {
        self.calibrated.get(&scale).map(|c| c * self.load)
    }

    fn update(&mut self, scale: Scale, ms: f64) {
        if let Some(c) = self.calibrated.get(&scale) {
            self.load = self.alpha * (ms / c) + (1.0 - self.alpha) * self.load;
        }
    }

    /// The finest scale expected to finish within `budget_ms`, else the coarsest (something beats nothing).
    fn pick(&self, budget_ms: f64) -> Option<Scale> {
        let scales: Vec<Scale> = self.calibrated.keys().copied().collect();
        scales
            .iter()
            .copied()
            .find(|&s| self.estimate(s).is_some_and(|e| e <= budget_ms))
            .or(scales.last().copied())
    }
}

fn shared_dir() -> PathBuf {
    std::env::var_os("LMSC_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
}

fn load_scans(args: &Args) -> Result<Vec<(String, Vec<[f32; 4]>)>> {
    if args.synthetic {
        return Ok((0..5)
            .map(|i| (format!("synthetic-{i}"), synthetic_scan(i)))
            .collect());
    }
    let dir = args
        .scans
        .clone()
        .unwrap_or_else(|| shared_dir().join("data/semantickitti-mini/sequences/00/velodyne"));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| {
            format!(
                "cannot list scans in {} (or pass --synthetic)",
                dir.display()
            )
        })?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "bin"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no .bin scans in {}", dir.display());
    }
    files
        .iter()
        .map(|p| {
            Ok((
                p.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned(),
                read_scan(p)?,
            ))
        })
        .collect()
}

/// A flat ground at z = -1.7 m out to 50 m plus a few box-shaped obstacles, ~60k points.
fn synthetic_scan(seed: u64) -> Vec<[f32; 4]> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f32 / (1u64 << 53) as f32
    };
    let mut pts = Vec::with_capacity(60_000);
    for _ in 0..50_000 {
        let (r, a) = (3.0 + 47.0 * rnd(), (rnd() - 0.5) * std::f32::consts::PI);
        pts.push([r * a.cos(), r * a.sin(), -1.7 + 0.02 * rnd(), 0.3]);
    }
    for b in 0..5 {
        let (cx, cy) = (8.0 + 7.0 * b as f32 + seed as f32, -10.0 + 5.0 * b as f32);
        for _ in 0..2_000 {
            pts.push([cx + 2.0 * rnd(), cy + 2.0 * rnd(), -1.7 + 1.5 * rnd(), 0.6]);
        }
    }
    pts
}

fn main() -> Result<()> {
    let args = Args::parse();
    let period = Duration::from_secs_f64(1.0 / args.hz);
    let deadline_ms = args.deadline_ms.unwrap_or(period.as_secs_f64() * 1e3);
    let engine = Engine::open_with(
        &args.models,
        &EngineOptions {
            threads: args.threads,
            kernels: args.kernels,
            ..Default::default()
        },
    )?;
    let grid = engine.grid();
    let scans = load_scans(&args)?;
    println!(
        "{} scans from {}, grid {grid}, {:.0} Hz, deadline {deadline_ms:.0} ms, scales {:?}",
        scans.len(),
        if args.synthetic {
            "the generator"
        } else {
            "disk"
        },
        args.hz,
        engine.scales().iter().map(|s| s.name()).collect::<Vec<_>>()
    );

    // Calibrate: one untimed and one timed run per scale on a real scan.
    let calib = voxelize(&scans[0].1, None, grid)?;
    let calib_view = ArrayView3::from_shape(grid.shape(), &calib.grid)?;
    let mut model = LatencyModel {
        calibrated: BTreeMap::new(),
        load: 1.0,
        alpha: args.ema,
    };
    // The nodes' rule starts with no latency known, as a node does, after the nodes' warm-up (a full
    // grid through every scale, so no scale's first scan is its cold run).
    if args.chooser == Chooser::Anytime {
        for (s, t) in engine.warm_up()? {
            println!("warm-up {s}: {:.1} ms", t.as_secs_f64() * 1e3);
        }
    }
    let calibrate = match args.chooser {
        Chooser::Calibrated => engine.scales(),
        Chooser::Anytime => Vec::new(),
    };
    for s in calibrate {
        engine.complete_one(calib_view, s, Want::LABELS)?;
        let t = Instant::now();
        engine.complete_one(calib_view, s, Want::LABELS)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        model.calibrated.insert(s, ms);
        println!("calibration {s}: {ms:.1} ms");
    }

    let mut anytime = match args.chooser {
        Chooser::Anytime => Some(AnytimeScale::new(&engine.scales(), deadline_ms)?),
        Chooser::Calibrated => None,
    };
    let start = Instant::now();
    let mut next = 0usize;
    let (mut dropped, mut missed) = (0usize, 0usize);
    let mut per_scale: BTreeMap<Scale, Vec<Duration>> = BTreeMap::new();
    for _ in 0..args.frames {
        // Wait for the next scan; if we are late, take the newest one that has arrived.
        let now = start.elapsed();
        let arrived = (now.as_secs_f64() / period.as_secs_f64()) as usize;
        if arrived > next {
            dropped += arrived - next;
            next = arrived;
        }
        let arrival = period * next as u32;
        if let Some(wait) = arrival.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
        let (name, points) = &scans[next % scans.len()];

        let t0 = Instant::now();
        let v = voxelize(points, None, grid)?;
        let voxelize_ms = t0.elapsed().as_secs_f64() * 1e3;
        let spent_ms = (start.elapsed().saturating_sub(arrival)).as_secs_f64() * 1e3;
        let budget = (deadline_ms - spent_ms) * (1.0 - args.margin);
        let scale = match &anytime {
            Some(a) => a.next(),
            None => model.pick(budget).context("the engine has no scales")?,
        };
        let view = ArrayView3::from_shape(grid.shape(), &v.grid)?;
        let estimate = model.estimate(scale).unwrap_or(f64::NAN);
        let t1 = Instant::now();
        let c = engine.complete_one(view, scale, Want::LABELS)?;
        let infer = t1.elapsed();
        model.update(scale, infer.as_secs_f64() * 1e3);
        if let Some(a) = anytime.as_mut() {
            // What the nodes time: the cloud's voxelization and the completion.
            a.record(scale, voxelize_ms + infer.as_secs_f64() * 1e3);
        }
        per_scale.entry(scale).or_default().push(infer);
        let total_ms = (start.elapsed().saturating_sub(arrival)).as_secs_f64() * 1e3;
        let ok = total_ms <= deadline_ms;
        missed += usize::from(!ok);
        let occupied = c.labels.iter().filter(|&&l| l != 0).count();
        println!(
            "scan {next:>4} {name}: voxelize {voxelize_ms:5.1} ms, budget {budget:6.1} ms -> {scale} \
             (est {estimate:6.1}) in {:6.1} ms, {occupied} voxels filled, total {total_ms:6.1} ms {}",
            infer.as_secs_f64() * 1e3,
            if ok { "ok" } else { "MISSED" }
        );
        next += 1;
    }
    println!(
        "{} scans completed, {dropped} dropped while busy, {missed} past the {deadline_ms:.0} ms deadline; \
         final load factor {:.2}",
        args.frames, model.load
    );
    for (s, d) in &per_scale {
        println!(
            "  {s}: {} scans, p50 {:.1} ms, p95 {:.1} ms",
            d.len(),
            percentile_ms(d, 50.0).unwrap_or(f64::NAN),
            percentile_ms(d, 95.0).unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
