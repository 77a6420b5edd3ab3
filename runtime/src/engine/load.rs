//! From files to ready graphs: the list a models directory offers (manifest or `*.onnx`), the checksum
//! check, and one [`Graph`] per file with its sessions, or its native kernels around an ORT trunk.

use super::graph_bytes::GraphBytes;
use super::metadata::read_info;
use super::session::{configure, create_session};
use super::tuning::{cpu_model, Entry, Tuning};
use super::{
    display_name, options::StageKernels, EngineOptions, GraphInfo, Kernels, Manifest, Optimization,
    MANIFEST_NAME,
};
use crate::error::{ensure, not_found, ort_failed, rejected, Context, Result};
use crate::grid::Scale;
use crate::native::runner::NativeRunner;
use crate::native::{quantize, simd::Isa, NativePlan, NativeSpec, PlanChoice};
use crate::pool::Pool;
use ort::session::Session;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One loaded graph: its description and a pool of sessions (of the whole graph, or of the ORT trunk
/// when native kernels run the rest).
pub(super) struct Graph {
    pub(super) info: GraphInfo,
    pub(super) sessions: Pool<Session>,
    pub(super) native: Option<NativeRunner>,
    pub(super) start_time: Duration,
}

/// A graph to load: its scale and parameter count per the manifest, its file, the sha256 it records.
pub(super) type Listed = (Option<Scale>, PathBuf, Option<u64>, Option<String>);

/// Refuses a graph whose bytes are not the ones the exporter recorded (`want` is 64 hex digits,
/// as `Manifest::read` checked).
pub(super) fn verify_checksum(file: &Path, graph: &GraphBytes, want: &str) -> Result<()> {
    let got = &graph.sha256;
    ensure!(
        got.eq_ignore_ascii_case(want),
        rejected!("{} does not match the sha256 in {MANIFEST_NAME} (recorded {}..., file {}...): the file changed \
         after export (a partial copy, or an edit); restore or re-export it, or pass --no-verify to open \
         a graph you edited on purpose",
        file.display(),
        want.get(..12).unwrap_or(want),
        got.get(..12).unwrap_or(got)));
    Ok(())
}

/// The graphs of a models directory: the manifest's list, else every `*.onnx` file.
pub(super) fn list_directory(dir: &Path) -> Result<(Option<Manifest>, Vec<Listed>)> {
    if dir.join(MANIFEST_NAME).is_file() {
        let m = Manifest::read(dir)?;
        let mut listed = Vec::new();
        for g in &m.graphs {
            let scale: Scale = g.scale.parse().with_context(|| {
                format!(
                    "{}/{MANIFEST_NAME}: graph {}",
                    dir.display(),
                    g.file.display()
                )
            })?;
            let file = dir.join(&g.file);
            ensure!(
                file.is_file(),
                not_found!(
                    "{}/{MANIFEST_NAME} lists {} but that file is missing; re-export the models",
                    dir.display(),
                    g.file.display()
                )
            );
            listed.push((Some(scale), file, g.params, g.sha256.clone()));
        }
        return Ok((Some(m), listed));
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list models directory {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "onnx"))
        .collect();
    files.sort();
    ensure!(
        !files.is_empty(),
        not_found!("{} holds neither {MANIFEST_NAME} nor any .onnx graph; pass the directory the exporter wrote",
        dir.display()));
    Ok((
        None,
        files.into_iter().map(|f| (None, f, None, None)).collect(),
    ))
}

/// Whether `tuning.json` beside `path` says the int8 trunk is faster for this graph on this host.
/// What `bench --tune` measured for this graph on this host, if it did.
fn tuned(path: &Path, sha256: &str, options: &EngineOptions) -> Result<Option<Entry>> {
    let Some(dir) = path.parent() else {
        return Ok(None);
    };
    let tuning = Tuning::read(dir)?;
    if tuning.entries.is_empty() {
        return Ok(None);
    }
    let threads = options
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    Ok(tuning
        .entry_for(&cpu_model(), Isa::detect().name(), threads, sha256)
        .cloned())
}

pub(super) fn load_graph(
    path: &Path,
    graph: &GraphBytes,
    params: Option<u64>,
    options: &EngineOptions,
    pool: &Arc<rayon::ThreadPool>,
) -> Result<Graph> {
    let file_bytes = graph.bytes.len() as u64;
    let started = Instant::now();
    // When the native kernels are wanted, the first session only reads the metadata and signature (the
    // runner builds its own trunk session), so it skips graph optimization: 30-80 ms less start-up.
    let probe_only = options.kernels != Kernels::Onnx && !Isa::detect().is_portable();
    let first = if probe_only {
        configure(path, options, Optimization::Disable)?
            .commit_from_memory(&graph.bytes)
            .map_err(|e| rejected!("ONNX Runtime cannot load {}: {e}", path.display()))?
    } else {
        create_session(path, graph, options)?
    };
    let mut info = read_info(&first, path)?;
    info.params = params;
    info.file_bytes = file_bytes;
    // Without AVX2+FMA the portable kernels are slower than ORT's own, so ORT runs everything.
    let spec = match options.kernels {
        Kernels::Native | Kernels::NativeInt8 | Kernels::Auto if Isa::detect().is_portable() => {
            None
        }
        Kernels::Native | Kernels::NativeInt8 | Kernels::Auto => first
            .metadata()
            .ok()
            .and_then(|m| m.custom(crate::native::METADATA_KEY)),
        Kernels::Onnx => None,
    };
    ensure!(
        spec.is_some() || options.kernels != Kernels::NativeInt8 || Isa::detect().is_portable(),
        rejected!("{}: the graph carries no lmsc.native description, which the int8 trunk needs; re-export it \
         with `trainer export --calibrate DATA`, or use --kernels native",
        display_name(path)));
    // A description the kernels cannot serve (another class count, say) is not an error: ORT runs
    // the whole graph, and the notice says why.
    let spec = match spec.map(|s| (NativeSpec::parse(&s).map(|p| p.unsupported()), s)) {
        Some((Ok(Some(reason)), _)) => {
            info.notice = Some(format!(
                "{}: {reason}; ONNX Runtime runs the whole graph, in float",
                display_name(path)
            ));
            None
        }
        Some((_, s)) => Some(s),
        None => None,
    };
    if let Some(spec) = spec {
        drop(first);
        let native = load_native(path, graph, &info, &spec, options, pool)?;
        info.native_isa = Some(native.plan().isa.name());
        info.native_kernels = native.plan().kernel_names();
        info.int8_float = native.plan().int8.then(|| native.plan().int8_float.clone());
        return Ok(Graph {
            info,
            sessions: Pool::new([]),
            native: Some(native),
            start_time: started.elapsed(),
        });
    }
    // No lmsc.native: ORT runs the whole graph, in properly optimized sessions.
    let mut sessions = vec![if probe_only {
        drop(first);
        create_session(path, graph, options)?
    } else {
        first
    }];
    let start_time = started.elapsed();
    while sessions.len() < options.sessions_per_graph {
        sessions.push(create_session(path, graph, options)?);
    }
    Ok(Graph {
        info,
        sessions: Pool::new(sessions),
        native: None,
        start_time,
    })
}

/// The native plan and trunk sessions of a graph that carries `lmsc.native`.
fn load_native(
    path: &Path,
    graph: &GraphBytes,
    info: &GraphInfo,
    spec: &str,
    options: &EngineOptions,
    pool: &Arc<rayon::ThreadPool>,
) -> Result<NativeRunner> {
    let name = display_name(path);
    let bytes = &graph.bytes;
    let spec = NativeSpec::parse(spec).with_context(|| {
        format!("{name}: bad native kernel description (open it with Kernels::Onnx to bypass)")
    })?;
    let g = info.grid;
    let o = info.output;
    let tuned = tuned(path, &graph.sha256, options)?;
    let int8 = match options.kernels {
        Kernels::NativeInt8 => true,
        // Where `bench --tune` measured int8 faster on this CPU, and only with the ranges it needs.
        Kernels::Auto => !spec.ranges.is_empty() && tuned.as_ref().is_some_and(|t| t.int8),
        Kernels::Native | Kernels::Onnx => false,
    };
    // The int8 trunk's float layers were measured over the whole trunk, so int8 keeps the encoder
    // blocks in ORT. Float runs them as Winograd convolutions unless `bench --tune` measured ORT
    // faster on this host; `EngineOptions::overrides` decides otherwise (to compare).
    let use_chain = !int8
        && match options.overrides.encoder {
            StageKernels::Ort => false,
            StageKernels::Native => true,
            StageKernels::Auto => !tuned.as_ref().is_some_and(|t| t.encoder_ort),
        };
    let mut plan = NativePlan::new(
        bytes,
        &spec,
        [g.x, g.y, g.z],
        [o.x, o.y, o.z],
        Isa::detect(),
        PlanChoice {
            use_chain,
            use_decoder: use_chain && options.overrides.decoder != StageKernels::Ort,
            head: options.overrides.head,
        },
    )
    .with_context(|| format!("{name}: cannot set up the native kernels"))?;
    if !plan.fused.is_empty() && options.gate.enabled(plan.isa) {
        let rule = options.gate_rule.unwrap_or_default();
        plan.head.set_gate(Some(rule));
        // Each fused head but the coarsest is gated by the ones before it.
        if options.gate_coarse {
            for f in plan.fused.iter_mut().skip(1) {
                f.head.set_gate(Some(rule));
            }
        }
    }
    if int8 {
        ensure!(
            !spec.ranges.is_empty(),
            rejected!("{name} was exported without calibration ranges, which the int8 trunk needs: re-export it \
             with `trainer export --calibrate DATA`, or use --kernels native"));
        let float: Vec<String> = match (&options.int8_float, &spec.int8_float) {
            (Some(f), _) | (None, Some(f)) => f.clone(),
            (None, None) => quantize::DEFAULT_FLOAT.map(String::from).to_vec(),
        };
        let whole = plan
            .trunk
            .as_deref()
            .ok_or_else(|| rejected!("{name}: the int8 path needs an ONNX Runtime trunk"))?;
        let (trunk, _) = quantize::int8_trunk(whole, &spec.ranges, &float)
            .with_context(|| format!("{name}: cannot build the int8 trunk"))?;
        plan.trunk = Some(trunk);
        plan.int8 = true;
        plan.int8_float = float;
    }
    // ORT's workers spin inside a run (fast hand-offs between its ops) but stop when it returns: the
    // native kernels run next on the same cores, and at 1:8 a spinning pool slowed them ~1.5x.
    let sessions = (0..options.sessions_per_graph)
        .map(|_| {
            let Some(trunk) = &plan.trunk else {
                return Ok(None);
            };
            configure(path, options, options.optimization)?
                .with_config_entry("session.force_spinning_stop", "1")
                .map_err(|e| ort_failed!("{name}: cannot set ONNX Runtime spinning: {e}"))?
                .commit_from_memory(trunk)
                .map(Some)
                .map_err(|e| rejected!("ONNX Runtime cannot load the trunk of {name}: {e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(NativeRunner::new(plan, sessions, Arc::clone(pool)))
}
