//! Embeddable inference over the exported LMSC graphs through ONNX Runtime (no libtorch).
//!
//! The exporter writes one graph per output scale (`lmsc_1_8.onnx` holds only the encoder and the 1:8 head,
//! so asking for 1:8 is an early exit) plus `manifest.json`. Every graph carries its geometry and class
//! tables in `lmsc.*` metadata, so the engine never has to be told what a file is: it reads and checks it.
//!
//! Threading: [`Engine`] is `Send + Sync`. ONNX Runtime's `Session::run` needs exclusive access, so each
//! graph keeps a small pool of sessions behind mutexes ([`EngineOptions::sessions_per_graph`]); concurrent
//! calls beyond the pool size wait for a free session instead of failing.
//!
//! This file is the story: [`Engine::open_with`] -> pick a graph ([`Engine::info`]) -> run
//! ([`Engine::complete`]). The rooms beside it: `options` (what the caller picks), `ort_library` (finding
//! and loading `libonnxruntime.so`), `load` (files -> graphs with sessions or native kernels), `session`
//! (ORT session settings and the optimized-model cache), `metadata` (the `lmsc.*` contract, [`GraphInfo`]).

mod graph_bytes;
mod load;
mod metadata;
mod options;
mod ort_library;
mod session;
mod trust;
mod tta;
pub mod tuning;
mod warm;

pub use crate::native::runner::StageTimes;
pub use metadata::GraphInfo;
pub use options::{
    EngineOptions, Gate, KernelOverrides, Kernels, Optimization, StageKernels, Verify, Want,
};
pub use ort_library::{
    environment, find_ort_library, loaded_ort_library, locate_ort_library, OrtSource,
};
pub use trust::ALLOW_UNSAFE_ENV;

use crate::error::{
    bail, ensure, invalid, not_found, ort_failed, rejected, unsupported, Context, Result,
};
use crate::grid::{GridDims, Scale};
use graph_bytes::GraphBytes;
use load::{list_directory, load_graph, verify_checksum, Graph};
use ndarray::{Array4, Array5, ArrayView3, ArrayView4, Axis, Ix4, Ix5, Zip};
use ort::session::{OutputSelector, RunOptions};
use ort::value::TensorRef;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Input and output names fixed by the graph contract.
pub use crate::contract::{GRAPH_FORMAT, INPUT_NAME, LABELS_NAME, LOGITS_NAME};
pub use crate::manifest::{Manifest, ManifestGraph, MANIFEST_NAME};

/// The result of [`Engine::complete`] for a batch of N grids.
#[derive(Clone, Debug)]
pub struct Completion {
    pub scale: Scale,
    /// The output grid of each sample.
    pub dims: GridDims,
    /// Predicted class per voxel, [N, X/s, Y/s, Z/s] in file layout.
    pub labels: Array4<u8>,
    /// [N, C, X/s, Y/s, Z/s], when [`Want::LOGITS`] was asked for.
    pub logits: Option<Array5<f32>>,
    /// Softmax over classes, [N, C, X/s, Y/s, Z/s], when [`Want::PROBABILITIES`] was asked for.
    pub probabilities: Option<Array5<f32>>,
}

impl Completion {
    pub fn len(&self) -> usize {
        self.labels.len_of(Axis(0))
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The label grid of sample `i`.
    pub fn labels_of(&self, i: usize) -> Result<ArrayView3<'_, u8>> {
        ensure!(
            i < self.len(),
            invalid!("sample {i} out of range: the batch holds {}", self.len())
        );
        Ok(self.labels.index_axis(Axis(0), i))
    }
}

/// A set of LMSC graphs with live sessions.
pub struct Engine {
    source: PathBuf,
    manifest: Option<Manifest>,
    graphs: Vec<Graph>,
    /// Every scale the source offers, loaded or not.
    offered: Vec<Scale>,
    grid: GridDims,
    /// [`EngineOptions::observed`].
    observed: bool,
}

impl fmt::Debug for Engine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Engine")
            .field("source", &self.source)
            .field("grid", &self.grid)
            .field("scales", &self.scales())
            .finish()
    }
}

impl Engine {
    /// Opens a single `.onnx` graph or a models directory, with default options.
    pub fn open(path: impl AsRef<Path>) -> Result<Engine> {
        Engine::open_with(path, &EngineOptions::default())
    }

    /// Opens a single `.onnx` graph or a models directory (`manifest.json`, else every `*.onnx` in it).
    pub fn open_with(path: impl AsRef<Path>, options: &EngineOptions) -> Result<Engine> {
        let path = path.as_ref();
        let caps = crate::limits::limits()?;
        ensure!(
            (1..=caps.max_sessions).contains(&options.sessions_per_graph),
            invalid!(
                "sessions_per_graph is {}: it must be 1 to {} (LMSC_MAX_SESSIONS raises the cap)",
                options.sessions_per_graph,
                caps.max_sessions
            )
        );
        if let Some(t) = options.threads.filter(|&t| t > caps.max_threads) {
            bail!(invalid!(
                "threads is {t}, more than the cap of {} (LMSC_MAX_THREADS raises it)",
                caps.max_threads
            ));
        }
        ensure!(
            options.verify_checksums || options.verify != Verify::Strict,
            invalid!("verify=strict refuses every graph when checksum checks are off (--no-verify): drop one of the two")
        );
        if let Some(0) = options.threads {
            bail!(invalid!(
                "threads must be at least 1 (or unset to let ONNX Runtime choose)"
            ));
        }
        let meta = std::fs::metadata(path).map_err(|e| {
            let why = match e.kind() {
                std::io::ErrorKind::NotFound => "no such file or directory".to_string(),
                _ => e.to_string(),
            };
            not_found!(
                "cannot open model {}: {why} (expected an lmsc_*.onnx file or a models directory \
                 with {MANIFEST_NAME})",
                path.display()
            )
        })?;
        let (manifest, listed) = if meta.is_dir() {
            list_directory(path)?
        } else {
            (None, vec![(None, path.to_path_buf(), None, None)])
        };
        // Load ONNX Runtime first: a missing library is the likeliest failure and has its own fix.
        environment(options.ort_library.as_deref())?;
        let threads = options
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        let pool = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("lmsc-kernel-{i}"))
                .start_handler(|_| crate::native::simd::flush_denormals())
                .build()
                .map_err(|e| {
                    unsupported!("cannot start the native kernels' worker threads: {e}")
                })?,
        );

        let mut graphs = Vec::new();
        let mut offered = Vec::new();
        for (claimed, file, params, sha256) in listed {
            if let (Some(filter), Some(s)) = (&options.scales, claimed) {
                if !filter.contains(&s) {
                    offered.push(s);
                    continue;
                }
            }
            let bytes = GraphBytes::read(&file)?;
            let unverified = match (&sha256, options.verify_checksums) {
                (Some(want), true) => {
                    verify_checksum(&file, &bytes, want)?;
                    None
                }
                (_, false) => Some("checks were turned off (--no-verify)"),
                (None, true) if manifest.is_some() => {
                    Some("manifest.json records no sha256 for it")
                }
                (None, true) => Some("no manifest.json records its sha256"),
            };
            if let (Some(why), Verify::Strict) = (unverified, options.verify) {
                bail!(rejected!(
                    "{}: refusing an unverified graph under verify=strict ({why}): open a models \
                     directory whose manifest.json records each graph's sha256 (as `trainer export` \
                     writes it), or use verify=warn",
                    file.display()
                ));
            }
            let mut graph = load_graph(&file, &bytes, params, options, &pool)?;
            graph.info.sha256 = bytes.sha256;
            graph.info.verified = unverified.is_none();
            if let Some(why) = unverified {
                let warn = format!(
                    "notice: {} is not verified ({why}); it runs as it is (verify=strict refuses it)",
                    graph.info.file_name()
                );
                graph.info.notice = Some(match graph.info.notice.take() {
                    Some(n) => format!("{n}\n{warn}"),
                    None => warn,
                });
            }
            if let Some(s) = claimed {
                ensure!(
                    s == graph.info.scale,
                    rejected!("{}: the manifest lists {} as scale {s} but its metadata says lmsc.scale={}; re-export \
                     the models",
                    path.display(),
                    graph.info.file_name(),
                    graph.info.scale));
            }
            if let Some(filter) = &options.scales {
                if !filter.contains(&graph.info.scale) {
                    offered.push(graph.info.scale);
                    continue;
                }
            }
            offered.push(graph.info.scale);
            graphs.push(graph);
        }
        let first = graphs.first().ok_or_else(|| {
            not_found!(
                "{}: none of the requested scales {} is offered (available: {})",
                path.display(),
                scale_list(options.scales.as_deref().unwrap_or_default()),
                scale_list(&offered)
            )
        })?;
        let grid = first.info.grid;
        for g in &graphs {
            ensure!(
                g.info.grid == grid,
                rejected!(
                    "{} expects input grid {} but {} expects {}: mixed exports in one directory",
                    g.info.file_name(),
                    g.info.grid,
                    first.info.file_name(),
                    grid
                )
            );
        }
        if let Some(m) = &manifest {
            let mg = GridDims::new(m.grid_dims[0], m.grid_dims[1], m.grid_dims[2]);
            ensure!(
                mg == grid,
                rejected!("{}: manifest grid_dims {mg} but the graphs expect {grid}; re-export the models",
                path.display()));
            for g in &graphs {
                ensure!(
                    g.info.num_classes == m.num_classes,
                    rejected!(
                        "{}: manifest num_classes {} but {} has {}; re-export the models",
                        path.display(),
                        m.num_classes,
                        g.info.file_name(),
                        g.info.num_classes
                    )
                );
            }
        }
        offered.sort();
        offered.dedup();
        Ok(Engine {
            source: path.to_path_buf(),
            manifest,
            graphs,
            offered,
            grid,
            observed: options.observed,
        })
    }

    /// Whether the labels follow the observed-voxel rule ([`EngineOptions::observed`]).
    pub fn observed(&self) -> bool {
        self.observed
    }

    /// The file or directory this engine was opened from.
    pub fn source(&self) -> &Path {
        &self.source
    }

    pub fn manifest(&self) -> Option<&Manifest> {
        self.manifest.as_ref()
    }

    /// The input grid every graph expects.
    pub fn grid(&self) -> GridDims {
        self.grid
    }

    /// Scales that can be completed now (loaded graphs), finest first.
    pub fn scales(&self) -> Vec<Scale> {
        let mut s: Vec<Scale> = self.graphs.iter().map(|g| g.info.scale).collect();
        s.sort();
        s.dedup();
        s
    }

    /// The graph a request for `scale` runs: the smallest one that produces it.
    pub fn info(&self, scale: Scale) -> Result<&GraphInfo> {
        self.graph(scale).map(|g| &g.info)
    }

    /// All loaded graphs.
    pub fn graphs(&self) -> impl Iterator<Item = &GraphInfo> {
        self.graphs.iter().map(|g| &g.info)
    }

    /// How long creating the first session of `scale`'s graph took (load + optimize).
    pub fn session_start_time(&self, scale: Scale) -> Result<Duration> {
        self.graph(scale).map(|g| g.start_time)
    }

    fn graph(&self, scale: Scale) -> Result<&Graph> {
        let best = self
            .graphs
            .iter()
            .filter(|g| g.info.scale == scale)
            .min_by_key(|g| (g.info.params.unwrap_or(u64::MAX), g.info.file_bytes));
        match best {
            Some(g) => Ok(g),
            None if self.offered.contains(&scale) => bail!(not_found!("scale {scale} is in {} but was not loaded (loaded: {}); include it in EngineOptions::scales",
                self.source.display(),
                scale_list(&self.scales()))),
            None => bail!(not_found!("{} has no graph for scale {scale}; available scales: {}",
                self.source.display(),
                scale_list(&self.offered))),
        }
    }

    /// Fractions of the grid the last gated call at `scale` labelled and ran its first head
    /// convolution on ([`Gate`]); `None` when that scale is not gated or ran no call yet.
    pub fn last_gate(&self, scale: Scale) -> Option<[f64; 2]> {
        self.graph(scale).ok()?.native.as_ref()?.last_gate()
    }

    /// Where the last call at `scale` spent its time, stage by stage; `None` for a graph ONNX Runtime
    /// runs whole (no stages to tell apart) or before its first call.
    pub fn last_stages(&self, scale: Scale) -> Option<StageTimes> {
        self.graph(scale).ok()?.native.as_ref()?.last_stages()
    }

    /// Completes one grid [X, Y, Z]; see [`Engine::complete`].
    pub fn complete_one(
        &self,
        occupancy: ArrayView3<'_, u8>,
        scale: Scale,
        want: Want,
    ) -> Result<Completion> {
        self.complete(occupancy.insert_axis(Axis(0)), scale, want)
    }

    /// Completes a batch of occupancy grids [N, X, Y, Z] (values 0/1, file layout) at `scale`.
    ///
    /// The u8 grid goes to ONNX Runtime as is (no float copy; contiguous input is not copied at all). Only
    /// the outputs `want` needs are requested, so a labels-only call never materialises the float logits
    /// (except on the ONNX Runtime path with [`EngineOptions::observed`], whose rule reads them).
    pub fn complete(
        &self,
        occupancy: ArrayView4<'_, u8>,
        scale: Scale,
        want: Want,
    ) -> Result<Completion> {
        let graph = self.graph(scale)?;
        let info = &graph.info;
        let shape = occupancy.shape();
        let n = shape[0];
        let got = GridDims::new(shape[1], shape[2], shape[3]);
        ensure!(
            got == info.grid,
            invalid!(
                "input grid {got} but {} expects {}",
                info.file_name(),
                info.grid
            )
        );
        ensure!(
            n >= 1,
            invalid!("empty batch: the occupancy tensor holds no grid")
        );
        match occupancy.as_slice() {
            Some(s) => crate::grid::ensure_binary(s)?,
            None => crate::grid::ensure_binary(&occupancy.iter().copied().collect::<Vec<u8>>())?,
        }
        if let Some(native) = &graph.native {
            let (labels, logits) = native.run(
                &info.file_name(),
                occupancy,
                info.num_classes,
                want.needs_logits(),
                self.observed,
            )?;
            let probabilities = match (&logits, want.contains(Want::PROBABILITIES)) {
                (Some(l), true) => Some(softmax_classes(&l.view())),
                _ => None,
            };
            let logits = logits.filter(|_| want.contains(Want::LOGITS));
            return Ok(Completion {
                scale,
                dims: info.output,
                labels,
                logits,
                probabilities,
            });
        }
        let input = occupancy.as_standard_layout();
        let tensor = TensorRef::from_array_view(&input)
            .map_err(|e| ort_failed!("cannot pass the occupancy grid to ONNX Runtime: {e}"))?;

        // The observed-voxel rule needs the logits here; the native head fuses it into its arg-max.
        let logits_needed = want.needs_logits() || self.observed;
        let mut selector = OutputSelector::no_default().with(LABELS_NAME);
        if logits_needed {
            selector = selector.with(LOGITS_NAME);
        }
        let run_options = RunOptions::new()
            .map_err(|e| ort_failed!("cannot create ONNX Runtime run options: {e}"))?
            .with_outputs(selector);

        let mut session = graph.sessions.acquire(&info.file_name())?;
        let outputs = session
            .run_with_options(ort::inputs![INPUT_NAME => tensor], &run_options)
            .map_err(|e| ort_failed!("{} failed on a {n}x{got} batch: {e}", info.file_name()))?;

        let out = info.output;
        let labels_value = outputs
            .get(LABELS_NAME)
            .ok_or_else(|| rejected!("{} returned no `{LABELS_NAME}` output", info.file_name()))?;
        let labels = labels_value
            .try_extract_array::<u8>()
            .map_err(|e| {
                rejected!(
                    "{}: `{LABELS_NAME}` is not a uint8 tensor: {e}",
                    info.file_name()
                )
            })?
            .into_dimensionality::<Ix4>()
            .map_err(|_| rejected!("{}: `{LABELS_NAME}` is not 4-dimensional", info.file_name()))?;
        let expected = [n, out.x, out.y, out.z];
        ensure!(
            labels.shape() == expected,
            rejected!(
                "{}: `{LABELS_NAME}` has shape {:?}, expected {expected:?}",
                info.file_name(),
                labels.shape()
            )
        );
        if let Some(bad) = labels.iter().find(|&&c| c as usize >= info.num_classes) {
            bail!(rejected!(
                "{} predicted class {bad}, outside its {} classes: the graph is broken",
                info.file_name(),
                info.num_classes
            ));
        }
        let mut labels = labels.to_owned();

        let (logits, probabilities) = if logits_needed {
            let value = outputs.get(LOGITS_NAME).ok_or_else(|| {
                rejected!("{} returned no `{LOGITS_NAME}` output", info.file_name())
            })?;
            let view = value
                .try_extract_array::<f32>()
                .map_err(|e| {
                    rejected!(
                        "{}: `{LOGITS_NAME}` is not a float32 tensor: {e}",
                        info.file_name()
                    )
                })?
                .into_dimensionality::<Ix5>()
                .map_err(|_| {
                    rejected!("{}: `{LOGITS_NAME}` is not 5-dimensional", info.file_name())
                })?;
            let expected = [n, info.num_classes, out.x, out.y, out.z];
            ensure!(
                view.shape() == expected,
                rejected!(
                    "{}: `{LOGITS_NAME}` has shape {:?}, expected {expected:?}",
                    info.file_name(),
                    view.shape()
                )
            );
            if self.observed {
                crate::observed::relabel_observed_batch(labels.view_mut(), view.view(), occupancy)
                    .with_context(|| format!("{}: the observed-voxel rule", info.file_name()))?;
            }
            let probs = want
                .contains(Want::PROBABILITIES)
                .then(|| softmax_classes(&view));
            let logits = want.contains(Want::LOGITS).then(|| view.to_owned());
            (logits, probs)
        } else {
            (None, None)
        };
        Ok(Completion {
            scale,
            dims: out,
            labels,
            logits,
            probabilities,
        })
    }
}

/// Softmax over the class axis, computed stably per voxel.
fn softmax_classes(logits: &ndarray::ArrayView5<'_, f32>) -> Array5<f32> {
    let mut probs = Array5::<f32>::zeros(logits.raw_dim());
    Zip::from(probs.lanes_mut(Axis(1)))
        .and(logits.lanes(Axis(1)))
        .for_each(|mut p, l| {
            let max = l.fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            let mut sum = 0.0;
            for (pi, &li) in p.iter_mut().zip(l.iter()) {
                *pi = (li - max).exp();
                sum += *pi;
            }
            p.mapv_inplace(|v| v / sum);
        });
    probs
}

pub(super) fn display_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

fn scale_list(scales: &[Scale]) -> String {
    if scales.is_empty() {
        return "none".to_string();
    }
    scales
        .iter()
        .map(|s| s.name())
        .collect::<Vec<_>>()
        .join(", ")
}
