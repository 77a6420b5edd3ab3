//! `lmsc-runtime bench`: per-scale latency, throughput, session start and peak memory of the ONNX graphs on
//! seeded random sparse occupancy, an ONNX Runtime options study, and the libtorch eager forward of the same
//! weights for comparison. It prints figures; nothing here asserts a speed.
//!
//! Each scale is measured in a fresh child process of this executable, so its peak RSS (VmHWM) is that
//! scale's alone rather than the high-water mark of everything measured before it.

use crate::args::kernel_overrides_from_env;
use crate::choice::choice;
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::engine::{
    loaded_ort_library, Engine, EngineOptions, Kernels, Optimization, Want,
};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::latency::percentile_ms;
use ndarray::Array4;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

mod child;
mod libtorch;
mod measure;
mod peer;
mod record;
mod report;
mod tune;

use child::{measure_in_child, ORT_ENCODER};
pub use measure::random_occupancy;
use measure::{bench_input, measure_scale, resolved_threads, GATE_OFF, NO_RULE};
pub use record::{cpu_model, host, peak_rss_mib, process_cpu_s, Record};

/// Options of `lmsc-runtime bench`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchArgs {
    /// A models directory (manifest.json + lmsc_*.onnx) or one .onnx graph.
    #[arg(long, value_name = "DIR")]
    pub models: PathBuf,
    /// Scales to measure, comma-separated [default: all the models offer].
    #[arg(long, value_delimiter = ',', value_parser = choice::<Scale>())]
    pub scales: Vec<Scale>,
    /// Intra-op threads for ONNX Runtime and libtorch; 0 = all available cores [default: 0].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Timed runs per measurement (after one untimed warm-up run).
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// One JSON object per line instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Input grid; must match the graphs [default: the graphs' grid].
    #[arg(long)]
    pub grid: Option<GridDims>,
    /// Fraction of occupied voxels in the random input (real single scans: ~0.006).
    #[arg(long, default_value_t = 0.006)]
    pub density: f64,
    /// Seed of the random input grid.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A real frame to time instead of the random grid: a voxel `.bin`, a velodyne `.bin` or a `.npy`
    /// grid, as `lmsc-runtime --input` takes. The native kernels skip work far from occupied columns,
    /// and a scan's clustered voxels leave far more to skip than uniform noise of the same density.
    #[arg(long, value_name = "FILE")]
    pub input: Option<PathBuf>,
    /// Which execution paths to measure, comma-separated: `native` (the runtime's stem and head kernels
    /// around ORT, the default path), `onnx` (ORT end to end, the baseline) and `native-int8` (int8 ORT
    /// part; graphs exported with `--calibrate`), each in its own process.
    #[arg(long, value_delimiter = ',', value_parser = choice::<Kernels>(),
          default_values_t = [Kernels::Native, Kernels::Onnx])]
    pub kernels: Vec<Kernels>,
    /// Also compare ORT options: optimization levels, 1 vs 2 threads, saved optimized model.
    #[arg(long)]
    pub study: bool,
    /// Timed runs per setting in the options study.
    #[arg(long, default_value_t = 3)]
    pub study_iters: usize,
    /// Also time the peer a PyTorch user runs: these models' checkpoint in a plain PyTorch LMSCNet,
    /// exported with torch.onnx and run by onnxruntime-python (needs LMSC_PYTHON with torch and
    /// onnxruntime, as scripts/setup.sh makes), in every round beside the project's paths.
    #[arg(long)]
    pub peer: bool,
    /// Measure every path this many times, alternating, so drift on a shared machine moves them
    /// all and the ratios stay honest.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Record in MODELS/tuning.json, per scale, whether the int8 trunk beat float in every round on this
    /// CPU; `--kernels auto` runs what it says (needs --kernels with native and native-int8).
    #[arg(long)]
    pub tune: bool,
    /// Time the graphs' own arg-max, without the observed-voxel rule (the default applies it).
    #[arg(long)]
    pub no_observed: bool,
    /// Also measure every path without the observed-voxel rule in each round, to price the rule.
    #[arg(long, conflicts_with = "no_observed")]
    pub observed_cost: bool,
    /// Coarse-to-fine gating of the fused 1:1 head (the other scales have no prior to gate on).
    #[arg(long, default_value = "auto", value_parser = crate::choice::choice::<lmsc_runtime::engine::Gate>())]
    pub gate: lmsc_runtime::engine::Gate,
    /// Also measure every path with `--gate off` in each round, right after the gated one: the gate's
    /// speed-up on the same frame, alternated (and a note of the active fraction).
    #[arg(long)]
    pub gate_cost: bool,
    /// Measure in this process instead of one child per scale (peak RSS is then cumulative).
    #[arg(long)]
    pub in_process: bool,
    /// Path to libonnxruntime.so [default: ORT_DYLIB_PATH, then .lmsc/ and the LMSC venv].
    #[arg(long, value_name = "FILE")]
    pub ort_library: Option<PathBuf>,
    /// Internal: this process is the per-scale child; print JSON records only.
    #[arg(long, hide = true)]
    pub child: bool,
}

/// Runs the bench and prints its figures (tables, or JSON lines with `--json`).
pub fn bench(args: &BenchArgs) -> Result<()> {
    ensure!(args.iters >= 1, "--iters must be at least 1");
    ensure!(
        !args.tune
            || (args.kernels.contains(&Kernels::Native)
                && args.kernels.contains(&Kernels::NativeInt8)
                && args.models.is_dir()),
        "--tune compares the int8 trunk with float in a models directory: pass --models DIR \
         --kernels native,native-int8 (and --rounds 3 or more on a shared machine)"
    );
    ensure!(
        (0.0..=1.0).contains(&args.density),
        "--density {} is not a fraction in 0..=1",
        args.density
    );
    if args.child {
        let (scale, kernels) = match (&args.scales[..], &args.kernels[..]) {
            ([s], [k]) => (*s, *k),
            _ => bail!("internal: a bench child measures exactly one scale and one kernel choice"),
        };
        for r in measure_scale(args, scale, kernels)? {
            println!("{}", serde_json::to_string(&r)?);
        }
        return Ok(());
    }
    // Read the graphs once up front (cheap for the small heads) to learn scales and the manifest.
    let probe = Engine::open_with(
        &args.models,
        &EngineOptions {
            ort_library: args.ort_library.clone(),
            threads: Some(1),
            optimization: Optimization::Disable,
            scales: (!args.scales.is_empty()).then(|| args.scales.clone()),
            ..Default::default()
        },
    )?;
    let scales = if args.scales.is_empty() {
        probe.scales()
    } else {
        args.scales.clone()
    };
    for &s in &scales {
        probe.info(s)?;
    }
    let manifest = probe.manifest().cloned();
    let grid = probe.grid();
    drop(probe);
    let host = host();
    if let (
        false,
        Record::Host {
            cpu,
            isa,
            head,
            logical_cores,
        },
    ) = (args.json, &host)
    {
        println!("CPU: {cpu} (native kernels: {isa}, {head} head; {logical_cores} logical cores)");
    }
    if !args.json {
        println!(
            "lmsc-runtime bench: {} (grid {grid}), ONNX Runtime {}, {} threads, {} iters, input {}, {}",
            args.models.display(),
            loaded_ort_library().map_or("?".into(), |p| p.display().to_string()),
            resolved_threads(args),
            args.iters,
            match &args.input {
                Some(p) => {
                    let occ = bench_input(args, grid)?;
                    let n = occ.iter().filter(|&&v| v != 0).count();
                    format!("{} ({:.2}% occupied)", p.display(), 100.0 * n as f64 / occ.len() as f64)
                }
                None => format!(
                    "random {:.2}% occupied, uniform (seed {})",
                    100.0 * args.density,
                    args.seed
                ),
            },
            if args.in_process {
                "in one process (peak RSS cumulative)"
            } else {
                "one child process per scale"
            }
        );
    }
    let mut all = vec![host];
    ensure!(
        !args.kernels.is_empty(),
        "--kernels lists nothing to measure"
    );
    ensure!(args.rounds >= 1, "--rounds must be at least 1");
    let peer = if args.peer {
        let prepared = manifest
            .as_ref()
            .and_then(|m| m.checkpoint_in(&args.models))
            .filter(|c| c.exists())
            .context("the models directory's manifest names no checkpoint to export")
            .and_then(|c| peer::Peer::prepare(&c, &scales, &bench_input(args, grid)?));
        match prepared {
            Ok(p) => Some(p),
            Err(e) => {
                all.push(Record::Note {
                    text: format!("peer not measured: {e:#}"),
                });
                None
            }
        }
    } else {
        None
    };
    for round in 1..=args.rounds {
        for &s in &scales {
            for &k in &args.kernels {
                let records = if args.in_process {
                    measure_scale(args, s, k)?
                } else {
                    // --tune weighs Winograd against ORT below, whatever an earlier tuning chose.
                    let env: &[(&str, &str)] = if args.tune {
                        &[("LMSC_ENCODER", "winograd")]
                    } else {
                        &[]
                    };
                    measure_in_child(args, s, k, env)?
                };
                all.extend(records.into_iter().map(|r| in_round(r, round)));
                // ORT end to end is never gated.
                if args.gate_cost && k != Kernels::Onnx {
                    let off = BenchArgs {
                        gate: lmsc_runtime::engine::Gate::Off,
                        ..args.clone()
                    };
                    let records = match args.in_process {
                        true => measure_scale(&off, s, k)?,
                        false => measure_in_child(&off, s, k, &[])?,
                    };
                    all.extend(records.into_iter().map(|r| in_round(r, round)));
                }
                if args.observed_cost {
                    let off = BenchArgs {
                        no_observed: true,
                        ..args.clone()
                    };
                    let records = match args.in_process {
                        true => measure_scale(&off, s, k)?,
                        false => measure_in_child(&off, s, k, &[])?,
                    };
                    all.extend(records.into_iter().map(|r| in_round(r, round)));
                }
            }
            // --tune also weighs the float path's Winograd encoder blocks against ORT running them.
            if args.tune && !args.in_process {
                let records =
                    measure_in_child(args, s, Kernels::Native, &[("LMSC_ENCODER", "ort")])?;
                all.extend(records.into_iter().map(|r| in_round(r, round)));
            }
            if let Some(p) = &peer {
                match p.measure(s, resolved_threads(args), args.iters) {
                    Ok(r) => all.push(in_round(r, round)),
                    Err(e) => all.push(Record::Note {
                        text: format!("peer at {s}, round {round}: {e:#}"),
                    }),
                }
            }
        }
    }
    // libtorch is compared with the first path measured (the default path unless --kernels says otherwise).
    let mut ort: Vec<(Scale, f64)> = Vec::new();
    for r in &all {
        if let Record::Scale { scale, p50_ms, .. } = r {
            if let Ok(s) = scale.parse::<Scale>() {
                if !ort.iter().any(|(t, _)| *t == s) {
                    ort.push((s, *p50_ms));
                }
            }
        }
    }
    all.extend(libtorch::libtorch(args, manifest.as_ref(), &ort));
    if args.json {
        for r in &all {
            println!("{}", serde_json::to_string(r)?);
        }
    } else {
        report::print_tables(&all);
    }
    if args.tune {
        tune::write_tuning(args, &all, &scales)?;
    }
    Ok(())
}

fn in_round(mut r: Record, n: usize) -> Record {
    if let Record::Scale { round, .. } = &mut r {
        *round = n;
    }
    r
}
