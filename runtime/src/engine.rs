//! Embeddable inference over the exported LMSC graphs through ONNX Runtime (no libtorch).
//!
//! The exporter writes one graph per output scale (`lmsc_1_8.onnx` holds only the encoder and the 1:8 head,
//! so asking for 1:8 is an early exit) plus `manifest.json`. Every graph carries its geometry and class
//! tables in `lmsc.*` metadata, so the engine never has to be told what a file is: it reads and checks it.
//!
//! Threading: [`Engine`] is `Send + Sync`. ONNX Runtime's `Session::run` needs exclusive access, so each
//! graph keeps a small pool of sessions behind mutexes ([`EngineOptions::sessions_per_graph`]); concurrent
//! calls beyond the pool size wait for a free session instead of failing.

use crate::grid::{GridDims, Scale};
use crate::native::runner::NativeRunner;
use crate::native::{simd::Isa, NativePlan, NativeSpec};
use crate::pool::Pool;
use anyhow::{anyhow, bail, ensure, Context, Result};
use ndarray::{Array4, Array5, ArrayView3, ArrayView4, Axis, Ix4, Ix5, Zip};
use ort::environment::Environment;
use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};
use ort::session::{OutputSelector, RunOptions, Session};
use ort::value::{TensorElementType, TensorRef, ValueType};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// Input and output names fixed by the graph contract.
pub const INPUT_NAME: &str = "occupancy";
pub const LOGITS_NAME: &str = "logits";
pub const LABELS_NAME: &str = "labels";
pub use crate::manifest::{Manifest, ManifestGraph, MANIFEST_NAME};
/// The only graph-contract version this runtime understands.
pub const GRAPH_FORMAT: &str = "1";

/// Largest input grid a graph may declare (64 times SemanticKITTI's). Callers allocate grids of the size
/// the metadata states, and a graph with symbolic axes cannot be checked against its shapes, so the
/// metadata alone must not be able to ask for gigabytes.
const MAX_GRID_VOXELS: usize = 1 << 27;

/// ONNX Runtime graph optimization level (ORT's own names in parentheses).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Optimization {
    /// No graph rewrites (`ORT_DISABLE_ALL`).
    Disable,
    /// Constant folding, redundant-node removal, simple fusions (`ORT_ENABLE_BASIC`).
    Basic,
    /// Plus complex fusions such as Conv+activation (`ORT_ENABLE_EXTENDED`).
    Extended,
    /// Plus layout rewrites (NCHWc for 2D convolutions); hardware-specific (`ORT_ENABLE_ALL`).
    #[default]
    All,
}

impl Optimization {
    pub const ALL_LEVELS: [Optimization; 4] = [
        Optimization::Disable,
        Optimization::Basic,
        Optimization::Extended,
        Optimization::All,
    ];

    pub const fn name(self) -> &'static str {
        match self {
            Optimization::Disable => "disable",
            Optimization::Basic => "basic",
            Optimization::Extended => "extended",
            Optimization::All => "all",
        }
    }

    fn to_ort(self) -> GraphOptimizationLevel {
        match self {
            Optimization::Disable => GraphOptimizationLevel::Disable,
            Optimization::Basic => GraphOptimizationLevel::Level1,
            Optimization::Extended => GraphOptimizationLevel::Level2,
            Optimization::All => GraphOptimizationLevel::Level3,
        }
    }
}

impl fmt::Display for Optimization {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Optimization {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Optimization::ALL_LEVELS
            .into_iter()
            .find(|o| o.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| {
                anyhow!("optimization level {s:?}: expected disable, basic, extended or all")
            })
    }
}

/// Which code runs a graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Kernels {
    /// The native stem and head kernels around an ORT trunk, when the graph describes them
    /// (`lmsc.native`) and the CPU has AVX2+FMA or AVX-512; ORT end to end otherwise.
    #[default]
    Native,
    /// [`Kernels::Native`] with the ORT trunk rewritten to int8 (QDQ, see [`crate::native::quantize`]),
    /// from the activation ranges the exporter measured (`trainer export --calibrate`). Faster on CPUs
    /// with VNNI / AMX; the labels can differ from the float path's where two classes are close. An
    /// uncalibrated graph is an error; on CPUs without AVX2+FMA, ORT runs the float graph end to end as
    /// for [`Kernels::Native`].
    NativeInt8,
    /// ONNX Runtime end to end, the graph as exported.
    Onnx,
}

impl Kernels {
    pub const fn name(self) -> &'static str {
        match self {
            Kernels::Native => "native",
            Kernels::NativeInt8 => "native-int8",
            Kernels::Onnx => "onnx",
        }
    }
}

impl fmt::Display for Kernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Kernels {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "native" => Ok(Kernels::Native),
            "native-int8" | "int8" => Ok(Kernels::NativeInt8),
            "onnx" | "ort" => Ok(Kernels::Onnx),
            _ => bail!("kernels {s:?}: expected native, native-int8 or onnx"),
        }
    }
}

/// How to create sessions. `Default` gives ORT's defaults (one intra-op thread per physical core, all
/// optimizations), one session per graph, every graph loaded.
#[derive(Clone, Debug)]
pub struct EngineOptions {
    /// Path to `libonnxruntime.so`; `None` searches (see [`find_ort_library`]).
    pub ort_library: Option<PathBuf>,
    /// Intra-op threads per session; `None` lets ONNX Runtime choose.
    pub threads: Option<usize>,
    /// Whether idle ORT worker threads spin; `None` keeps ORT's default (spin). Turning it off frees the
    /// CPU between frames at a small wake-up cost.
    pub spinning: Option<bool>,
    pub optimization: Optimization,
    /// Where to keep optimized copies of the graphs so later runs skip graph optimization at start-up.
    pub optimized_cache_dir: Option<PathBuf>,
    /// Sessions per graph: how many calls on the same scale can run at once.
    pub sessions_per_graph: usize,
    /// Load only the graphs for these scales (start-up time and memory); `None` loads all.
    pub scales: Option<Vec<Scale>>,
    pub kernels: Kernels,
    /// Check each graph against the sha256 its `manifest.json` records (a copy cut short or a flipped
    /// byte is refused at open). Off only for a graph edited on purpose.
    pub verify_checksums: bool,
}

impl Default for EngineOptions {
    fn default() -> Self {
        EngineOptions {
            ort_library: None,
            threads: None,
            spinning: None,
            optimization: Optimization::default(),
            optimized_cache_dir: None,
            sessions_per_graph: 1,
            scales: None,
            kernels: Kernels::default(),
            verify_checksums: true,
        }
    }
}

/// Which outputs to return besides the labels (always returned). Combine with `|`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Want(u8);

impl Want {
    pub const LABELS: Want = Want(0);
    pub const LOGITS: Want = Want(1);
    pub const PROBABILITIES: Want = Want(2);

    pub const fn contains(self, other: Want) -> bool {
        self.0 & other.0 == other.0
    }

    /// Whether ORT has to hand over the float logits tensor at all.
    const fn needs_logits(self) -> bool {
        self.0 & (Want::LOGITS.0 | Want::PROBABILITIES.0) != 0
    }
}

impl std::ops::BitOr for Want {
    type Output = Want;
    fn bitor(self, rhs: Want) -> Want {
        Want(self.0 | rhs.0)
    }
}

/// What a graph says about itself in its `lmsc.*` metadata, checked against its inputs and outputs.
#[derive(Clone, Debug)]
pub struct GraphInfo {
    pub path: PathBuf,
    /// "LMSCNet" or "LMSCNet-SS".
    pub model: String,
    pub scale: Scale,
    /// The input grid.
    pub grid: GridDims,
    /// The output grid (`grid` at `scale`).
    pub output: GridDims,
    pub voxel_size: f32,
    pub grid_origin: [f32; 3],
    pub num_classes: usize,
    pub class_names: Vec<String>,
    pub class_colors: Vec<[u8; 3]>,
    /// Training class -> raw SemanticKITTI id, for writing `.label` files.
    pub inverse_learning_map: Vec<u16>,
    pub training_run: serde_json::Value,
    /// Parameter count from the manifest, when opened from a directory.
    pub params: Option<u64>,
    /// Size of the graph file, the tie-breaker when no parameter count is known.
    pub file_bytes: u64,
    /// The instruction set of the native kernels running this graph; `None` when ORT runs all of it.
    pub native_isa: Option<&'static str>,
    /// The native kernels in use (`stem`, `encoder`, `head`), in execution order; empty with ORT alone.
    pub native_kernels: Vec<&'static str>,
    /// Something the user should hear about how this graph runs (native kernels asked for but not
    /// usable on it, say); the CLI prints it once.
    pub notice: Option<String>,
}

impl GraphInfo {
    fn file_name(&self) -> String {
        display_name(&self.path)
    }

    /// The raw SemanticKITTI id for a predicted class; errors on a class the graph cannot produce.
    pub fn raw_id(&self, class: u8) -> Result<u16> {
        self.inverse_learning_map
            .get(class as usize)
            .copied()
            .with_context(|| {
                format!(
                    "{} predicted class {class}, outside its {} classes",
                    self.file_name(),
                    self.num_classes
                )
            })
    }
}

/// One loaded graph: its description and a pool of sessions (of the whole graph, or of the ORT trunk
/// when native kernels run the rest).
struct Graph {
    info: GraphInfo,
    sessions: Pool<Session>,
    native: Option<NativeRunner>,
    start_time: Duration,
}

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
            "sample {i} out of range: the batch holds {}",
            self.len()
        );
        Ok(self.labels.index_axis(Axis(0), i))
    }
}

/// The ONNX Runtime environment is process-global (ORT allows exactly one), so it lives here for the
/// life of the process and every engine shares it.
static ENVIRONMENT: OnceLock<(Environment, PathBuf)> = OnceLock::new();
static ENVIRONMENT_INIT: Mutex<()> = Mutex::new(());

/// Loads ONNX Runtime (once per process) and returns the shared environment.
pub fn environment(explicit: Option<&Path>) -> Result<&'static Environment> {
    if let Some((env, _)) = ENVIRONMENT.get() {
        return Ok(env);
    }
    let _guard = ENVIRONMENT_INIT.lock().map_err(|_| {
        anyhow!("a previous ONNX Runtime initialisation panicked; restart the process")
    })?;
    if let Some((env, _)) = ENVIRONMENT.get() {
        return Ok(env);
    }
    let lib = find_ort_library(explicit)?;
    let builder = ort::init_from(&lib).map_err(|e| {
        anyhow!(
            "cannot load ONNX Runtime from {}: {e}. Run `bash scripts/setup.sh` in the LMSC workspace or set \
             ORT_DYLIB_PATH to a libonnxruntime.so of version 1.31",
            lib.display()
        )
    })?;
    let env = builder.with_name("lmsc").build().map_err(|e| {
        anyhow!(
            "cannot create the ONNX Runtime environment ({}): {e}",
            lib.display()
        )
    })?;
    let stored = ENVIRONMENT.get_or_init(|| (env, lib));
    Ok(&stored.0)
}

/// The ONNX Runtime library this process loaded, once an engine has been opened.
pub fn loaded_ort_library() -> Option<&'static Path> {
    ENVIRONMENT.get().map(|(_, p)| p.as_path())
}

/// Finds `libonnxruntime.so`: the explicit path, else `ORT_DYLIB_PATH`, else `.lmsc/libonnxruntime.so` in a
/// directory above the executable or the working directory (what `scripts/setup.sh` creates), else the
/// cached venv (`$LMSC_CACHE`, `$XDG_CACHE_HOME/lmsc` or `~/.cache/lmsc`).
pub fn find_ort_library(explicit: Option<&Path>) -> Result<PathBuf> {
    const FIX: &str =
        "run `bash scripts/setup.sh` in the LMSC workspace (it installs onnxruntime and links \
                       .lmsc/libonnxruntime.so) or set ORT_DYLIB_PATH=/path/to/libonnxruntime.so";
    if let Some(p) = explicit {
        ensure!(
            p.is_file(),
            "ONNX Runtime library {} does not exist; {FIX}",
            p.display()
        );
        return Ok(p.to_path_buf());
    }
    if let Some(v) = std::env::var_os("ORT_DYLIB_PATH").filter(|v| !v.is_empty()) {
        let p = PathBuf::from(v);
        ensure!(
            p.is_file(),
            "ORT_DYLIB_PATH={} does not exist (a dangling .lmsc link?); {FIX}",
            p.display()
        );
        return Ok(p);
    }
    let mut looked = Vec::new();
    let starts = [
        std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(Path::to_path_buf)),
        std::env::current_dir().ok(),
    ];
    for start in starts.into_iter().flatten() {
        for dir in start.ancestors() {
            let p = dir.join(".lmsc").join("libonnxruntime.so");
            if p.is_file() {
                return Ok(p);
            }
        }
        looked.push(format!("{}/**/.lmsc/libonnxruntime.so", start.display()));
    }
    let cache = std::env::var_os("LMSC_CACHE")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("XDG_CACHE_HOME").map(|x| PathBuf::from(x).join("lmsc")))
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache").join("lmsc")));
    if let Some(cache) = cache {
        let lib = cache.join("venv").join("lib");
        if let Some(found) = venv_ort_library(&lib) {
            return Ok(found);
        }
        looked.push(format!(
            "{}/python*/site-packages/onnxruntime/capi",
            lib.display()
        ));
    }
    bail!(
        "ONNX Runtime shared library not found (ORT_DYLIB_PATH is not set; looked in {}); {FIX}",
        looked.join(", ")
    )
}

fn venv_ort_library(lib: &Path) -> Option<PathBuf> {
    let pythons = std::fs::read_dir(lib).ok()?;
    for py in pythons.flatten() {
        let capi = py
            .path()
            .join("site-packages")
            .join("onnxruntime")
            .join("capi");
        let Ok(entries) = std::fs::read_dir(&capi) else {
            continue;
        };
        let mut libs: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("libonnxruntime.so"))
            })
            .collect();
        libs.sort();
        if let Some(p) = libs.pop() {
            return Some(p);
        }
    }
    None
}

/// A set of LMSC graphs with live sessions.
pub struct Engine {
    source: PathBuf,
    manifest: Option<Manifest>,
    graphs: Vec<Graph>,
    /// Every scale the source offers, loaded or not.
    offered: Vec<Scale>,
    grid: GridDims,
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
        ensure!(
            options.sessions_per_graph >= 1,
            "sessions_per_graph must be at least 1"
        );
        if let Some(0) = options.threads {
            bail!("threads must be at least 1 (or unset to let ONNX Runtime choose)");
        }
        let meta = std::fs::metadata(path).with_context(|| {
            format!(
                "cannot open model {}: no such file or directory (expected an lmsc_*.onnx file or a models \
                 directory with {MANIFEST_NAME})",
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
                .context("cannot start the native kernels' worker threads")?,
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
            if let (Some(want), true) = (&sha256, options.verify_checksums) {
                verify_checksum(&file, want)?;
            }
            let graph = load_graph(&file, params, options, &pool)?;
            if let Some(s) = claimed {
                ensure!(
                    s == graph.info.scale,
                    "{}: the manifest lists {} as scale {s} but its metadata says lmsc.scale={}; re-export \
                     the models",
                    path.display(),
                    graph.info.file_name(),
                    graph.info.scale
                );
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
        let first = graphs.first().with_context(|| {
            format!(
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
                "{} expects input grid {} but {} expects {}: mixed exports in one directory",
                g.info.file_name(),
                g.info.grid,
                first.info.file_name(),
                grid
            );
        }
        if let Some(m) = &manifest {
            let mg = GridDims::new(m.grid_dims[0], m.grid_dims[1], m.grid_dims[2]);
            ensure!(
                mg == grid,
                "{}: manifest grid_dims {mg} but the graphs expect {grid}; re-export the models",
                path.display()
            );
            for g in &graphs {
                ensure!(
                    g.info.num_classes == m.num_classes,
                    "{}: manifest num_classes {} but {} has {}; re-export the models",
                    path.display(),
                    m.num_classes,
                    g.info.file_name(),
                    g.info.num_classes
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
        })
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
            None if self.offered.contains(&scale) => bail!(
                "scale {scale} is in {} but was not loaded (loaded: {}); include it in EngineOptions::scales",
                self.source.display(),
                scale_list(&self.scales())
            ),
            None => bail!(
                "{} has no graph for scale {scale}; available scales: {}",
                self.source.display(),
                scale_list(&self.offered)
            ),
        }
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
    /// the outputs `want` needs are requested, so a labels-only call never materialises the float logits.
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
            "input grid {got} but {} expects {}",
            info.file_name(),
            info.grid
        );
        ensure!(n >= 1, "empty batch: the occupancy tensor holds no grid");
        // A max-fold vectorizes; a short-circuiting search over 2 M voxels costs milliseconds.
        let max = match occupancy.as_slice() {
            Some(s) => s.iter().fold(0u8, |m, &v| m.max(v)),
            None => occupancy.iter().fold(0u8, |m, &v| m.max(v)),
        };
        if max > 1 {
            bail!("occupancy values must be 0 or 1, found {max}: pass a binary grid (unpacked, not bit-packed)");
        }
        if let Some(native) = &graph.native {
            let (labels, logits) = native.run(
                &info.file_name(),
                occupancy,
                info.num_classes,
                want.needs_logits(),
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
            .map_err(|e| anyhow!("cannot pass the occupancy grid to ONNX Runtime: {e}"))?;

        let mut selector = OutputSelector::no_default().with(LABELS_NAME);
        if want.needs_logits() {
            selector = selector.with(LOGITS_NAME);
        }
        let run_options = RunOptions::new()
            .map_err(|e| anyhow!("cannot create ONNX Runtime run options: {e}"))?
            .with_outputs(selector);

        let mut session = graph.sessions.acquire(&info.file_name())?;
        let outputs = session
            .run_with_options(ort::inputs![INPUT_NAME => tensor], &run_options)
            .map_err(|e| anyhow!("{} failed on a {n}x{got} batch: {e}", info.file_name()))?;

        let out = info.output;
        let labels_value = outputs
            .get(LABELS_NAME)
            .with_context(|| format!("{} returned no `{LABELS_NAME}` output", info.file_name()))?;
        let labels = labels_value
            .try_extract_array::<u8>()
            .map_err(|e| {
                anyhow!(
                    "{}: `{LABELS_NAME}` is not a uint8 tensor: {e}",
                    info.file_name()
                )
            })?
            .into_dimensionality::<Ix4>()
            .map_err(|_| anyhow!("{}: `{LABELS_NAME}` is not 4-dimensional", info.file_name()))?;
        let expected = [n, out.x, out.y, out.z];
        ensure!(
            labels.shape() == expected,
            "{}: `{LABELS_NAME}` has shape {:?}, expected {expected:?}",
            info.file_name(),
            labels.shape()
        );
        if let Some(bad) = labels.iter().find(|&&c| c as usize >= info.num_classes) {
            bail!(
                "{} predicted class {bad}, outside its {} classes: the graph is broken",
                info.file_name(),
                info.num_classes
            );
        }
        let labels = labels.to_owned();

        let (logits, probabilities) = if want.needs_logits() {
            let value = outputs.get(LOGITS_NAME).with_context(|| {
                format!("{} returned no `{LOGITS_NAME}` output", info.file_name())
            })?;
            let view = value
                .try_extract_array::<f32>()
                .map_err(|e| {
                    anyhow!(
                        "{}: `{LOGITS_NAME}` is not a float32 tensor: {e}",
                        info.file_name()
                    )
                })?
                .into_dimensionality::<Ix5>()
                .map_err(|_| {
                    anyhow!("{}: `{LOGITS_NAME}` is not 5-dimensional", info.file_name())
                })?;
            let expected = [n, info.num_classes, out.x, out.y, out.z];
            ensure!(
                view.shape() == expected,
                "{}: `{LOGITS_NAME}` has shape {:?}, expected {expected:?}",
                info.file_name(),
                view.shape()
            );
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

/// A graph to load: its scale and parameter count per the manifest, its file, the sha256 it records.
type Listed = (Option<Scale>, PathBuf, Option<u64>, Option<String>);

/// Refuses a graph whose bytes are not the ones the exporter recorded.
fn verify_checksum(file: &Path, want: &str) -> Result<()> {
    let bytes = std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
    let got = crate::manifest::sha256_hex(&bytes);
    ensure!(
        got.eq_ignore_ascii_case(want),
        "{} does not match the sha256 in {MANIFEST_NAME} (recorded {}..., file {}...): the file changed \
         after export (a partial copy, or an edit); restore or re-export it, or pass --no-verify to open \
         a graph you edited on purpose",
        file.display(),
        &want[..want.len().min(12)],
        &got[..12]
    );
    Ok(())
}

/// The graphs of a models directory: the manifest's list, else every `*.onnx` file.
fn list_directory(dir: &Path) -> Result<(Option<Manifest>, Vec<Listed>)> {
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
                "{}/{MANIFEST_NAME} lists {} but that file is missing; re-export the models",
                dir.display(),
                g.file.display()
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
        "{} holds neither {MANIFEST_NAME} nor any .onnx graph; pass the directory the exporter wrote",
        dir.display()
    );
    Ok((
        None,
        files.into_iter().map(|f| (None, f, None, None)).collect(),
    ))
}

fn configure(path: &Path, options: &EngineOptions, level: Optimization) -> Result<SessionBuilder> {
    let env = environment(options.ort_library.as_deref())?;
    let name = display_name(path);
    let fail = |what: &str, e: String| {
        anyhow!("{name}: cannot set {what} on the ONNX Runtime session: {e}")
    };
    let mut b = Session::builder(env).map_err(|e| fail("up a builder", e.to_string()))?;
    b = b
        .with_optimization_level(level.to_ort())
        .map_err(|e| fail("the optimization level", e.to_string()))?;
    if let Some(t) = options.threads {
        b = b
            .with_intra_threads(t)
            .map_err(|e| fail("the thread count", e.to_string()))?;
    }
    if let Some(spin) = options.spinning {
        b = b
            .with_intra_op_spinning(spin)
            .map_err(|e| fail("thread spinning", e.to_string()))?;
    }
    Ok(b)
}

/// Creates one session, through the optimized-model cache when one is configured.
fn create_session(path: &Path, options: &EngineOptions) -> Result<Session> {
    let name = display_name(path);
    let commit = |mut b: SessionBuilder, file: &Path| {
        b.commit_from_file(file)
            .map_err(|e| anyhow!("ONNX Runtime cannot load {}: {e}", file.display()))
    };
    let Some(dir) = &options.optimized_cache_dir else {
        return commit(configure(path, options, options.optimization)?, path);
    };
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the optimized-model cache {}", dir.display()))?;
    let cached = dir.join(cache_name(path, options.optimization)?);
    if cached.is_file() {
        // Already optimized offline: optimizing again would only cost start-up time.
        return commit(configure(path, options, Optimization::Disable)?, &cached);
    }
    // ORT writes the optimized file itself, non-atomically; give it a private name and rename when done.
    let tmp = dir.join(format!(
        ".{}.tmp.{}",
        cached
            .file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default(),
        std::process::id()
    ));
    let b = configure(path, options, options.optimization)?
        .with_optimized_model_path(&tmp)
        .map_err(|e| anyhow!("{name}: cannot set the optimized model path: {e}"))?;
    let session = commit(b, path);
    if session.is_ok() && tmp.is_file() {
        std::fs::rename(&tmp, &cached)
            .with_context(|| format!("cannot store the optimized graph as {}", cached.display()))?;
    } else {
        let _ = std::fs::remove_file(&tmp);
    }
    session
}

/// Names a cached optimized graph after its source file, size, modification time and optimization level, so
/// re-exported graphs never pick up a stale cache entry.
fn cache_name(path: &Path, level: Optimization) -> Result<String> {
    let meta =
        std::fs::metadata(path).with_context(|| format!("cannot stat {}", path.display()))?;
    let mtime = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy())
        .unwrap_or_default();
    Ok(format!(
        "{stem}.{}.{}-{mtime}.opt.onnx",
        level.name(),
        meta.len()
    ))
}

fn load_graph(
    path: &Path,
    params: Option<u64>,
    options: &EngineOptions,
    pool: &Arc<rayon::ThreadPool>,
) -> Result<Graph> {
    let file_bytes = std::fs::metadata(path)
        .with_context(|| format!("cannot open {}", path.display()))?
        .len();
    let started = Instant::now();
    // When the native kernels are wanted, the first session only reads the metadata and signature (the
    // runner builds its own trunk session), so it skips graph optimization: 30-80 ms less start-up.
    let probe_only = options.kernels != Kernels::Onnx && !Isa::detect().is_portable();
    let first = if probe_only {
        configure(path, options, Optimization::Disable)?
            .commit_from_file(path)
            .map_err(|e| anyhow!("ONNX Runtime cannot load {}: {e}", path.display()))?
    } else {
        create_session(path, options)?
    };
    let mut info = read_info(&first, path)?;
    info.params = params;
    info.file_bytes = file_bytes;
    // Without AVX2+FMA the portable kernels are slower than ORT's own, so ORT runs everything.
    let spec = match options.kernels {
        Kernels::Native | Kernels::NativeInt8 if Isa::detect().is_portable() => None,
        Kernels::Native | Kernels::NativeInt8 => first
            .metadata()
            .ok()
            .and_then(|m| m.custom(crate::native::METADATA_KEY)),
        Kernels::Onnx => None,
    };
    ensure!(
        spec.is_some() || options.kernels != Kernels::NativeInt8 || Isa::detect().is_portable(),
        "{}: the graph carries no lmsc.native description, which the int8 trunk needs; re-export it \
         with `trainer export --calibrate DATA`, or use --kernels native",
        display_name(path)
    );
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
        let native = load_native(path, &info, &spec, options, pool)?;
        info.native_isa = Some(native.plan().isa.name());
        info.native_kernels = native.plan().kernel_names();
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
        create_session(path, options)?
    } else {
        first
    }];
    let start_time = started.elapsed();
    while sessions.len() < options.sessions_per_graph {
        sessions.push(create_session(path, options)?);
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
    info: &GraphInfo,
    spec: &str,
    options: &EngineOptions,
    pool: &Arc<rayon::ThreadPool>,
) -> Result<NativeRunner> {
    let name = display_name(path);
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let spec = NativeSpec::parse(spec).with_context(|| {
        format!("{name}: bad native kernel description (open it with Kernels::Onnx to bypass)")
    })?;
    let g = info.grid;
    let o = info.output;
    let mut plan = NativePlan::new(
        &bytes,
        &spec,
        [g.x, g.y, g.z],
        [o.x, o.y, o.z],
        Isa::detect(),
    )
    .with_context(|| format!("{name}: cannot set up the native kernels"))?;
    if options.kernels == Kernels::NativeInt8 {
        ensure!(
            !spec.ranges.is_empty(),
            "{name} was exported without calibration ranges, which the int8 trunk needs: re-export it \
             with `trainer export --calibrate DATA`, or use --kernels native"
        );
        let (trunk, _) = crate::native::quantize::int8_trunk(&plan.trunk, &spec.ranges)
            .with_context(|| format!("{name}: cannot build the int8 trunk"))?;
        plan.trunk = trunk;
        plan.int8 = true;
    }
    // ORT's workers spin inside a run (fast hand-offs between its ops) but stop when it returns: the
    // native kernels run next on the same cores, and at 1:8 a spinning pool slowed them ~1.5x.
    let sessions = (0..options.sessions_per_graph)
        .map(|_| {
            configure(path, options, options.optimization)?
                .with_config_entry("session.force_spinning_stop", "1")
                .map_err(|e| anyhow!("{name}: cannot set ONNX Runtime spinning: {e}"))?
                .commit_from_memory(&plan.trunk)
                .map_err(|e| anyhow!("ONNX Runtime cannot load the trunk of {name}: {e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(NativeRunner::new(plan, sessions, Arc::clone(pool)))
}

/// Reads and validates the `lmsc.*` metadata and the input/output signature.
fn read_info(session: &Session, path: &Path) -> Result<GraphInfo> {
    let name = display_name(path);
    let meta = session
        .metadata()
        .map_err(|e| anyhow!("{name}: cannot read the graph metadata: {e}"))?;
    let get = |key: &str| -> Result<String> {
        meta.custom(key).with_context(|| {
            format!(
                "{name} is not an LMSC graph: metadata key {key} missing (export it with the LMSC trainer, \
                 which writes the lmsc.* metadata)"
            )
        })
    };
    let format = get("lmsc.format")?;
    ensure!(
        format == GRAPH_FORMAT,
        "{name}: graph format lmsc.format={format} is not supported (this runtime reads format {GRAPH_FORMAT})"
    );
    let bad = |key: &str, value: &str, expected: &str| {
        anyhow!("{name}: metadata {key}={value:?} is malformed, expected {expected}")
    };
    let scale_s = get("lmsc.scale")?;
    let scale: Scale = scale_s
        .parse()
        .map_err(|_| bad("lmsc.scale", &scale_s, "1_1, 1_2, 1_4 or 1_8"))?;
    let grid_s = get("lmsc.grid_dims")?;
    let grid: GridDims = grid_s
        .parse()
        .ok()
        .filter(|g: &GridDims| {
            g.x.checked_mul(g.y)
                .and_then(|xy| xy.checked_mul(g.z))
                .is_some_and(|n| (1..=MAX_GRID_VOXELS).contains(&n))
        })
        .ok_or_else(|| {
            bad(
                "lmsc.grid_dims",
                &grid_s,
                &format!("like 256x256x32, at most {MAX_GRID_VOXELS} voxels"),
            )
        })?;
    let output_s = get("lmsc.output_dims")?;
    let output: GridDims = output_s
        .parse()
        .map_err(|_| bad("lmsc.output_dims", &output_s, "like 64x64x8"))?;
    let expected_out = grid.at(scale).with_context(|| {
        format!("{name}: lmsc.grid_dims {grid} cannot be divided at scale {scale}")
    })?;
    ensure!(
        output == expected_out,
        "{name}: lmsc.output_dims {output} does not match grid {grid} at scale {scale} ({expected_out})"
    );
    let vs = get("lmsc.voxel_size")?;
    let voxel_size: f32 = vs
        .parse()
        .ok()
        .filter(|v: &f32| v.is_finite() && *v > 0.0)
        .ok_or_else(|| bad("lmsc.voxel_size", &vs, "a positive number of metres"))?;
    let origin_s = get("lmsc.grid_origin")?;
    let grid_origin: [f32; 3] = serde_json::from_str(&origin_s)
        .ok()
        .filter(|o: &[f32; 3]| o.iter().all(|v| v.is_finite()))
        .ok_or_else(|| {
            bad(
                "lmsc.grid_origin",
                &origin_s,
                "a JSON array of 3 finite numbers",
            )
        })?;
    let nc_s = get("lmsc.num_classes")?;
    let num_classes: usize = nc_s
        .parse()
        .ok()
        .filter(|n| (2..=255).contains(n))
        .ok_or_else(|| bad("lmsc.num_classes", &nc_s, "an integer in 2..=255"))?;
    let names_s = get("lmsc.class_names")?;
    let class_names: Vec<String> = serde_json::from_str(&names_s)
        .map_err(|_| bad("lmsc.class_names", &names_s, "a JSON array of strings"))?;
    let colors_s = get("lmsc.class_colors")?;
    let class_colors: Vec<[u8; 3]> = serde_json::from_str(&colors_s).map_err(|_| {
        bad(
            "lmsc.class_colors",
            &colors_s,
            "a JSON array of [r, g, b] in 0..=255",
        )
    })?;
    let inv_s = get("lmsc.inverse_learning_map")?;
    let inverse_learning_map: Vec<u16> = serde_json::from_str(&inv_s).map_err(|_| {
        bad(
            "lmsc.inverse_learning_map",
            &inv_s,
            "a JSON array of raw label ids",
        )
    })?;
    for (key, len) in [
        ("lmsc.class_names", class_names.len()),
        ("lmsc.class_colors", class_colors.len()),
        ("lmsc.inverse_learning_map", inverse_learning_map.len()),
    ] {
        ensure!(
            len == num_classes,
            "{name}: {key} has {len} entries but lmsc.num_classes is {num_classes}"
        );
    }
    let model = get("lmsc.model")?;
    let training_run = meta
        .custom("lmsc.training_run")
        .map(|s| serde_json::from_str(&s).unwrap_or(serde_json::Value::String(s)))
        .unwrap_or(serde_json::Value::Null);

    check_signature(session, &name, grid, output, num_classes)?;
    Ok(GraphInfo {
        path: path.to_path_buf(),
        model,
        scale,
        grid,
        output,
        voxel_size,
        grid_origin,
        num_classes,
        class_names,
        class_colors,
        inverse_learning_map,
        training_run,
        params: None,
        file_bytes: 0,
        native_isa: None,
        native_kernels: Vec::new(),
        notice: None,
    })
}

/// Checks the graph's input and outputs against the contract, so a mismatch fails at open, not mid-run.
fn check_signature(
    session: &Session,
    name: &str,
    grid: GridDims,
    out: GridDims,
    classes: usize,
) -> Result<()> {
    let inputs = session.inputs();
    ensure!(
        inputs.len() == 1 && inputs[0].name() == INPUT_NAME,
        "{name}: expected one input named `{INPUT_NAME}`, found [{}]",
        inputs
            .iter()
            .map(|i| i.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    expect_tensor(
        name,
        INPUT_NAME,
        inputs[0].dtype(),
        TensorElementType::Uint8,
        &[grid.x, grid.y, grid.z],
    )?;
    for (output, ty, dims) in [
        (
            LOGITS_NAME,
            TensorElementType::Float32,
            vec![classes, out.x, out.y, out.z],
        ),
        (
            LABELS_NAME,
            TensorElementType::Uint8,
            vec![out.x, out.y, out.z],
        ),
    ] {
        let o = session
            .outputs()
            .iter()
            .find(|o| o.name() == output)
            .with_context(|| {
                format!(
                    "{name}: no output named `{output}` (found [{}])",
                    session
                        .outputs()
                        .iter()
                        .map(|o| o.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })?;
        expect_tensor(name, output, o.dtype(), ty, &dims)?;
    }
    Ok(())
}

/// `dims` are the expected sizes after the batch axis; dynamic (-1) sizes are accepted.
fn expect_tensor(
    name: &str,
    what: &str,
    t: &ValueType,
    ty: TensorElementType,
    dims: &[usize],
) -> Result<()> {
    let ValueType::Tensor { ty: got, shape, .. } = t else {
        bail!("{name}: `{what}` is not a tensor ({t})");
    };
    ensure!(
        *got == ty,
        "{name}: `{what}` has element type {got}, expected {ty}"
    );
    let rank_ok = shape.len() == dims.len() + 1;
    let dims_ok = rank_ok
        && shape[1..]
            .iter()
            .zip(dims)
            .all(|(&s, &d)| s < 0 || s as usize == d);
    ensure!(
        dims_ok,
        "{name}: `{what}` has shape {shape}, expected [N, {}]",
        dims.iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

fn display_name(path: &Path) -> String {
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
