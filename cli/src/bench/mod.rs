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

mod libtorch;
mod peer;
mod report;
mod tune;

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

/// One line of bench output.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record {
    /// The default configuration at one scale.
    Scale {
        scale: String,
        graph: String,
        /// `native (ISA)` or `onnx`.
        #[serde(default)]
        kernels: String,
        params: Option<u64>,
        threads: usize,
        iters: usize,
        occupied: usize,
        session_start_ms: f64,
        p50_ms: f64,
        min_ms: f64,
        fps: f64,
        /// Labels plus the float logits tensor copied out.
        p50_with_logits_ms: f64,
        peak_rss_mib: Option<f64>,
        /// Which alternation round (1-based) measured it; 0 outside rounds.
        #[serde(default)]
        round: usize,
    },
    /// One ORT setting from the options study.
    Setting {
        scale: String,
        setting: String,
        session_start_ms: f64,
        p50_ms: f64,
        min_ms: f64,
    },
    /// The libtorch eager forward of the same checkpoint (`trainer bench-forward`).
    Libtorch {
        scale: String,
        median_ms: f64,
        min_ms: f64,
        ort_p50_ms: f64,
        /// libtorch median / ORT p50: above 1 means ORT is faster.
        speedup: f64,
    },
    /// The machine every figure came from: speed on these shared VMs differs between CPUs (AVX-512 on
    /// some, AVX2 on others), so no figure travels without it.
    Host {
        cpu: String,
        /// The instruction set the native kernels dispatch to.
        isa: String,
        /// The head algorithm the native kernels use here (`LMSC_HEAD` or the per-ISA default).
        #[serde(default)]
        head: String,
        logical_cores: usize,
    },
    /// Something not measured, and why.
    Note { text: String },
}

pub use lmsc_runtime::host::{cpu_model, peak_rss_mib, process_cpu_s};

/// This machine, as [`Record::Host`].
pub fn host() -> Record {
    let isa = lmsc_runtime::native::simd::Isa::detect();
    Record::Host {
        cpu: cpu_model(),
        isa: isa.name().to_string(),
        head: match kernel_overrides_from_env() {
            Ok(o) => o
                .head
                .unwrap_or(lmsc_runtime::native::head::HeadAlgo::default_for(isa))
                .name()
                .to_string(),
            Err(e) => e.to_string(),
        },
        logical_cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
    }
}

/// The grid the bench times: `--input`, else the random one.
fn bench_input(args: &BenchArgs, grid: GridDims) -> Result<Array4<u8>> {
    match &args.input {
        Some(path) => {
            let flat = lmsc_runtime::input::load_input_grid(path, grid)?;
            Array4::from_shape_vec((1, grid.x, grid.y, grid.z), flat)
                .context("the input grid does not match the graphs")
        }
        None => Ok(random_occupancy(grid, args.density, args.seed)),
    }
}

/// Seeded random occupancy with about `density` of the voxels set (splitmix64; no rand dependency).
pub fn random_occupancy(grid: GridDims, density: f64, seed: u64) -> Array4<u8> {
    let mut state = seed ^ 0x5851_F42D_4C95_7F2D;
    let threshold = (density.clamp(0.0, 1.0) * u64::MAX as f64) as u64;
    Array4::from_shape_fn((1, grid.x, grid.y, grid.z), |_| {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        u8::from(z < threshold)
    })
}

struct Timing {
    p50_ms: f64,
    min_ms: f64,
}

fn time_runs(
    engine: &Engine,
    occ: &Array4<u8>,
    scale: Scale,
    want: Want,
    iters: usize,
) -> Result<Timing> {
    engine.complete(occ.view(), scale, want)?; // warm-up: first-run allocations and thread start
    let mut d: Vec<Duration> = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        engine.complete(occ.view(), scale, want)?;
        d.push(t.elapsed());
    }
    let p50_ms = percentile_ms(&d, 50.0).context("no timings")?;
    let min_ms = d
        .iter()
        .min()
        .map(|m| m.as_secs_f64() * 1e3)
        .context("no timings")?;
    Ok(Timing { p50_ms, min_ms })
}

fn resolved_threads(args: &BenchArgs) -> usize {
    args.threads
        .filter(|&t| t > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

fn options(args: &BenchArgs, scale: Scale, kernels: Kernels) -> Result<EngineOptions> {
    Ok(EngineOptions {
        ort_library: args.ort_library.clone(),
        threads: Some(resolved_threads(args)),
        scales: Some(vec![scale]),
        kernels,
        observed: !args.no_observed,
        overrides: kernel_overrides_from_env()?,
        ..Default::default()
    })
}

/// How records name a path timed without the observed-voxel rule (a prefix, so no other path's
/// name starts with it).
pub(crate) const NO_RULE: &str = "no rule: ";

fn open_timed(args: &BenchArgs, opts: &EngineOptions, scale: Scale) -> Result<(Engine, f64)> {
    let engine = Engine::open_with(&args.models, opts)?;
    let start = engine.session_start_time(scale)?.as_secs_f64() * 1e3;
    if let Some(g) = args.grid {
        ensure!(
            g == engine.grid(),
            "--grid {g} but {} expects input grid {}; the graphs' X/Y/Z are fixed at export",
            args.models.display(),
            engine.grid()
        );
    }
    Ok((engine, start))
}

/// Measures one scale in this process: the default configuration, then (with `--study`) the ORT options.
fn measure_scale(args: &BenchArgs, scale: Scale, kernels: Kernels) -> Result<Vec<Record>> {
    let threads = resolved_threads(args);
    let (engine, start) = open_timed(args, &options(args, scale, kernels)?, scale)?;
    let info = engine.info(scale)?.clone();
    let occ = bench_input(args, engine.grid())?;
    let occupied = occ.iter().filter(|&&v| v != 0).count();
    let labels = time_runs(&engine, &occ, scale, Want::LABELS, args.iters)?;
    let with_logits = time_runs(&engine, &occ, scale, Want::LOGITS, args.iters.min(3))?;
    let mut records = vec![Record::Scale {
        scale: scale.name().to_string(),
        graph: info
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        kernels: (if args.no_observed { NO_RULE } else { "" }).to_string()
            + &match info.native_isa {
                Some(isa) if info.native_kernels.contains(&"int8-trunk") => {
                    format!("native-int8 ({isa})")
                }
                // Named apart only when asked for (`--tune`'s comparison); else it is the default path.
                Some(isa)
                    if std::env::var("LMSC_ENCODER").as_deref() == Ok("ort")
                        && !info.native_kernels.contains(&"winograd-encoder") =>
                {
                    format!("{ORT_ENCODER} ({isa})")
                }
                Some(isa) => format!("native ({isa})"),
                None => Kernels::Onnx.name().to_string(),
            },
        params: info.params,
        threads,
        iters: args.iters,
        occupied,
        session_start_ms: start,
        p50_ms: labels.p50_ms,
        min_ms: labels.min_ms,
        fps: 1e3 / labels.p50_ms,
        p50_with_logits_ms: with_logits.p50_ms,
        peak_rss_mib: peak_rss_mib(),
        round: 0,
    }];
    drop(engine);
    if args.study && kernels == Kernels::Onnx {
        records.extend(study(args, scale, &occ)?);
    }
    Ok(records)
}

fn setting(
    args: &BenchArgs,
    scale: Scale,
    name: String,
    opts: &EngineOptions,
    occ: &Array4<u8>,
) -> Result<Record> {
    let (engine, start) = open_timed(args, opts, scale)?;
    let t = time_runs(&engine, occ, scale, Want::LABELS, args.study_iters)?;
    Ok(Record::Setting {
        scale: scale.name().to_string(),
        setting: name,
        session_start_ms: start,
        p50_ms: t.p50_ms,
        min_ms: t.min_ms,
    })
}

/// The ORT options study at one scale.
fn study(args: &BenchArgs, scale: Scale, occ: &Array4<u8>) -> Result<Vec<Record>> {
    let base = options(args, scale, Kernels::Onnx)?;
    let mut out = Vec::new();
    for level in Optimization::ALL_LEVELS {
        let opts = EngineOptions {
            optimization: level,
            ..base.clone()
        };
        out.push(setting(
            args,
            scale,
            format!("optimization={level}"),
            &opts,
            occ,
        )?);
    }
    for threads in [1, 2] {
        let opts = EngineOptions {
            threads: Some(threads),
            ..base.clone()
        };
        out.push(setting(
            args,
            scale,
            format!("threads={threads}"),
            &opts,
            occ,
        )?);
    }
    for spin in [false, true] {
        let opts = EngineOptions {
            spinning: Some(spin),
            ..base.clone()
        };
        out.push(setting(
            args,
            scale,
            format!("spinning={spin}"),
            &opts,
            occ,
        )?);
    }
    let cache = std::env::temp_dir().join(format!("lmsc-bench-cache-{}", std::process::id()));
    for level in [Optimization::Extended, Optimization::All] {
        let opts = EngineOptions {
            optimization: level,
            optimized_cache_dir: Some(cache.clone()),
            ..base.clone()
        };
        out.push(setting(
            args,
            scale,
            format!("optimized model {level}: first start (optimize + save)"),
            &opts,
            occ,
        )?);
        out.push(setting(
            args,
            scale,
            format!("optimized model {level}: cached start"),
            &opts,
            occ,
        )?);
    }
    // Best effort: the cache was only for this measurement.
    let _ = std::fs::remove_dir_all(&cache);
    Ok(out)
}

/// How the records name the float path when ORT runs the encoder blocks (`LMSC_ENCODER=ort`, or a
/// host where `--tune` measured ORT faster).
pub(crate) const ORT_ENCODER: &str = "native, ORT encoder";

/// Runs one scale in a fresh child process (with `env` set) and parses its records.
fn measure_in_child(
    args: &BenchArgs,
    scale: Scale,
    kernels: Kernels,
    env: &[(&str, &str)],
) -> Result<Vec<Record>> {
    let exe = std::env::current_exe()
        .context("cannot find this executable to measure in a child process")?;
    let mut cmd = Command::new(&exe);
    cmd.envs(env.iter().copied());
    cmd.arg("bench")
        .arg("--child")
        .arg("--json")
        .arg("--models")
        .arg(&args.models)
        .arg("--scales")
        .arg(scale.name())
        .arg("--kernels")
        .arg(kernels.name())
        .arg("--threads")
        .arg(resolved_threads(args).to_string())
        .arg("--iters")
        .arg(args.iters.to_string())
        .arg("--study-iters")
        .arg(args.study_iters.to_string())
        .arg("--density")
        .arg(args.density.to_string())
        .arg("--seed")
        .arg(args.seed.to_string());
    if let Some(input) = &args.input {
        cmd.arg("--input").arg(input);
    }
    if let Some(g) = args.grid {
        cmd.arg("--grid").arg(g.to_string());
    }
    if args.study {
        cmd.arg("--study");
    }
    if let Some(l) = &args.ort_library {
        cmd.arg("--ort-library").arg(l);
    }
    if args.no_observed {
        cmd.arg("--no-observed");
    }
    let out = cmd
        .output()
        .with_context(|| format!("cannot start {} for scale {scale}", exe.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!(
            "measuring scale {scale} failed: {}",
            err.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("no error output")
        );
    }
    parse_records(&String::from_utf8_lossy(&out.stdout))
}

fn parse_records(text: &str) -> Result<Vec<Record>> {
    text.lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).with_context(|| format!("unreadable bench record {l:?}")))
        .collect()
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
