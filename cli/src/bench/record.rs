//! One line of bench output, and the machine every figure came from.

use super::*;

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
