//! Timing one scale in this process: the input grid, the engine options of each path, the timed
//! runs, and the ONNX Runtime options study.

use super::*;

/// The grid the bench times: `--input`, else the random one.
pub(super) fn bench_input(args: &BenchArgs, grid: GridDims) -> Result<Array4<u8>> {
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
    /// Per stage, its median over the timed runs (native paths only): trunk, coarse heads, gate, head.
    stages_ms: Option<[f64; 4]>,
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
    let mut stages: [Vec<Duration>; 4] = Default::default();
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        engine.complete(occ.view(), scale, want)?;
        d.push(t.elapsed());
        if let Some(s) = engine.last_stages(scale) {
            for (all, one) in stages.iter_mut().zip([s.trunk, s.coarse, s.gate, s.head]) {
                all.push(one);
            }
        }
    }
    let stages_ms = match stages.iter().all(|s| s.len() == d.len()) {
        true => Some(stages.map(|s| percentile_ms(&s, 50.0).unwrap_or(0.0))),
        false => None,
    };
    let p50_ms = percentile_ms(&d, 50.0).context("no timings")?;
    let min_ms = d
        .iter()
        .min()
        .map(|m| m.as_secs_f64() * 1e3)
        .context("no timings")?;
    Ok(Timing {
        p50_ms,
        min_ms,
        stages_ms,
    })
}

pub(super) fn resolved_threads(args: &BenchArgs) -> usize {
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
        gate: args.gate,
        overrides: kernel_overrides_from_env()?,
        ..Default::default()
    })
}

/// How records name a path timed without the observed-voxel rule (a prefix, so no other path's
/// name starts with it).
pub(crate) const NO_RULE: &str = "no rule: ";
/// How records name the ungated 1:1 path `--gate-cost` times beside the gated one.
pub(crate) const GATE_OFF: &str = "gate off: ";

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
pub(super) fn measure_scale(
    args: &BenchArgs,
    scale: Scale,
    kernels: Kernels,
) -> Result<Vec<Record>> {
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
            + match args.gate {
                // Named apart so `--gate-cost`'s ungated rows differ from the gated ones.
                lmsc_runtime::engine::Gate::Off
                    if scale == Scale::S1_1 && info.native_isa.is_some() =>
                {
                    GATE_OFF
                }
                _ => "",
            }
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
    if let (Some([trunk, coarse, gate, head]), Record::Scale { kernels, .. }) =
        (labels.stages_ms, &records[0])
    {
        let coarse = match scale {
            Scale::S1_1 => format!(", coarse heads {coarse:.1}, gate {gate:.1}"),
            _ => String::new(),
        };
        records.push(Record::Note {
            text: format!(
                "stages at {scale}, {kernels} (p50 ms, labels only): trunk {trunk:.1}{coarse}, 3D head {head:.1}"
            ),
        });
    }
    if let Some([active, conv0]) = engine.last_gate(scale) {
        records.push(Record::Note {
            text: format!(
                "{scale}: gated head labels {:.1}% of the grid, its first convolution computes {:.1}%",
                100.0 * active,
                100.0 * conv0
            ),
        });
    }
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
pub(super) fn study(args: &BenchArgs, scale: Scale, occ: &Array4<u8>) -> Result<Vec<Record>> {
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
