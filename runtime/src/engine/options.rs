//! What a caller chooses: how sessions are made ([`EngineOptions`], [`Optimization`], [`Kernels`]) and which
//! outputs one call returns ([`Want`]).

use crate::error::{bail, invalid, Result};
use crate::grid::Scale;
use crate::native::head::HeadAlgo;
use ort::session::builder::GraphOptimizationLevel;
use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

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

    pub(super) fn to_ort(self) -> GraphOptimizationLevel {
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
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        Optimization::ALL_LEVELS
            .into_iter()
            .find(|o| o.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| {
                invalid!("optimization level {s:?}: expected disable, basic, extended or all")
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
    /// Per graph, the path that measured fastest on this CPU: [`Kernels::NativeInt8`] where
    /// `lmsc-runtime bench --tune` recorded it beating float in every round (`tuning.json` in the
    /// models directory, keyed by CPU, ISA and graph sha256, see [`super::tuning`]), else
    /// [`Kernels::Native`]. Whether int8 pays depends on both: on Zen 3 it took 0.78-0.94x the float
    /// time at 1:2-1:8 on one model and 0.94-1.02x on the next, which keeps more layers in float.
    /// Opt-in, as int8 is: labels move where classes are close.
    Auto,
}

impl Kernels {
    pub const ALL: [Kernels; 4] = [
        Kernels::Native,
        Kernels::NativeInt8,
        Kernels::Onnx,
        Kernels::Auto,
    ];

    pub const fn name(self) -> &'static str {
        match self {
            Kernels::Native => "native",
            Kernels::NativeInt8 => "native-int8",
            Kernels::Onnx => "onnx",
            Kernels::Auto => "auto",
        }
    }
}

impl fmt::Display for Kernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Kernels {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "native" => Ok(Kernels::Native),
            "native-int8" | "int8" => Ok(Kernels::NativeInt8),
            "onnx" | "ort" => Ok(Kernels::Onnx),
            "auto" => Ok(Kernels::Auto),
            _ => bail!(invalid!(
                "kernels {s:?}: expected native, native-int8, onnx or auto"
            )),
        }
    }
}

/// What opening does with a graph that no digest vouches for: no `sha256` for it in `manifest.json`, a
/// lone `.onnx`, or checks skipped ([`EngineOptions::verify_checksums`] off). A graph whose digest is
/// recorded and does not match is refused under both.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Verify {
    /// Open it, with a notice in [`GraphInfo::notice`](super::GraphInfo) (the CLI prints it): the
    /// library's and the CLI's default, where graphs under development are opened by hand.
    #[default]
    Warn,
    /// Refuse it (`Error::ModelRejected`): the C API's default, for software that runs unattended.
    Strict,
}

impl Verify {
    pub const ALL: [Verify; 2] = [Verify::Warn, Verify::Strict];

    pub const fn name(self) -> &'static str {
        match self {
            Verify::Warn => "warn",
            Verify::Strict => "strict",
        }
    }
}

impl fmt::Display for Verify {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Verify {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        Verify::ALL
            .into_iter()
            .find(|v| v.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| invalid!("verify {s:?}: expected warn or strict"))
    }
}

/// Coarse-to-fine gating of the fused 1:1 head ([`crate::native::head::gate`]): compute it only
/// near what the fused coarse heads or the scan see, every other voxel empty. Only graphs with fused
/// coarse heads (the shipped 1:1) and the native head are gated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Gate {
    /// Today's exact path: every voxel computed.
    Off,
    /// Gated, with the default [`crate::native::head::gate::GateRule`].
    On,
    /// On where the bench measured it faster (docs/performance.md, "Gated 1:1 head"): AVX2.
    #[default]
    Auto,
}

impl Gate {
    pub const ALL: [Gate; 3] = [Gate::Off, Gate::On, Gate::Auto];

    pub const fn name(self) -> &'static str {
        match self {
            Gate::Off => "off",
            Gate::On => "on",
            Gate::Auto => "auto",
        }
    }

    /// Whether the head is gated on `isa`.
    pub fn enabled(self, isa: crate::native::simd::Isa) -> bool {
        match self {
            Gate::Off => false,
            Gate::On => true,
            // Measured faster on AVX2 (Zen 3); AVX-512 not measured yet, so it keeps the exact path.
            Gate::Auto => isa.kind() == crate::native::simd::IsaKind::Avx2,
        }
    }
}

impl fmt::Display for Gate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Gate {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        Gate::ALL
            .into_iter()
            .find(|v| v.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| invalid!("gate {s:?}: expected on, off or auto"))
    }
}

/// Who runs one stage of the graph where the engine has a choice, for measuring one path against
/// another (the CLI reads `LMSC_ENCODER` / `LMSC_DECODER=ort|native` into these).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum StageKernels {
    /// The engine's choice: native, unless `tuning.json` measured ORT faster here (encoder).
    #[default]
    Auto,
    /// The native kernels.
    Native,
    /// ONNX Runtime.
    Ort,
}

/// Overrides of the engine's per-CPU kernel choices; `Default` overrides nothing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct KernelOverrides {
    /// The 3D head's algorithm (`LMSC_HEAD=direct|winograd`); `None`: Winograd on AVX2, direct
    /// elsewhere ([`HeadAlgo::default_for`]).
    pub head: Option<HeadAlgo>,
    /// The float path's encoder blocks after the stem.
    pub encoder: StageKernels,
    /// The decoder, when the encoder runs natively.
    pub decoder: StageKernels,
}

/// How to create sessions. `Default` gives ORT's defaults (one intra-op thread per physical core, all
/// optimizations), one session per graph, every graph loaded.
#[derive(Clone, Debug)]
pub struct EngineOptions {
    /// Path to `libonnxruntime.so`; `None` searches (see [`find_ort_library`](super::find_ort_library)).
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
    /// Whether a graph no digest vouches for opens (with a notice) or is refused ([`Verify`]).
    pub verify: Verify,
    /// The layers the int8 trunk keeps in float, instead of the set each graph records (for measuring
    /// another choice; see `native::quantize::layer_of`).
    pub int8_float: Option<Vec<String>>,
    /// The observed-voxel rule: a voxel the scan hit (any return in its block at the output scale) is
    /// labelled with its best non-empty class, never empty ([`crate::observed`]). On by default: the
    /// ground truth labels such voxels, and the networks alone call many of them empty (README,
    /// "Observed voxels"). The native head applies it inside its arg-max; on the ONNX Runtime path it
    /// costs the float logits. Off gives the graph's own arg-max.
    pub observed: bool,
    /// Which native kernel runs where the engine would choose itself; for measurements.
    pub overrides: KernelOverrides,
    /// Coarse-to-fine gating of the fused 1:1 head ([`Gate`]); `Off` is the ungated path.
    pub gate: Gate,
    /// The gate's margin and threshold, instead of the measured default (for measuring another).
    pub gate_rule: Option<crate::native::head::gate::GateRule>,
    /// Whether a gated 1:1 graph also gates its fused 1:2 head by the 1:4 head's output (the 1:4
    /// head, the coarsest fused one, always runs whole).
    pub gate_coarse: bool,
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
            verify: Verify::Warn,
            int8_float: None,
            observed: true,
            overrides: KernelOverrides::default(),
            gate: Gate::default(),
            gate_rule: None,
            gate_coarse: true,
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
    pub(super) const fn needs_logits(self) -> bool {
        self.0 & (Want::LOGITS.0 | Want::PROBABILITIES.0) != 0
    }
}

impl std::ops::BitOr for Want {
    type Output = Want;
    fn bitor(self, rhs: Want) -> Want {
        Want(self.0 | rhs.0)
    }
}
