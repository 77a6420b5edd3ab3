//! Which trunk layers the runtime's int8 path keeps in float, chosen per graph from measurement.
//!
//! A fixed list went stale: a model trained longer lost 0.3-0.4% of its labels to rounding layers the list
//! let through. So the exporter runs the graph it just wrote through `lmsc-runtime` on the calibration
//! grids, float against int8, and keeps in float what holds the agreement at [`TARGET`] for the fewest
//! multiply-adds: first each layer alone in int8 (how many labels it moves), then layers in float one at
//! a time, most labels moved per multiply-add first, until the rest agrees. A sensitivity-ordered
//! greedy search, as post-training quantization tools do it, weighted by cost so the big convolutions
//! stay int8 where a cheap layer was the culprit; the measured combination, not the ranking, decides.

use anyhow::{ensure, Context, Result};
use lmsc_runtime::engine::{Engine, EngineOptions, Kernels, Want};
use ndarray::ArrayView4;
use std::path::Path;

/// Share of labels the int8 path must keep equal to float on the calibration grids. Above the 99.8%
/// the shipped-models test asks on other frames, for the margin between frames: at 99.9% `runs/r19`'s
/// 1:4 graph passed here with no float layer (99.902%) and agreed on only 99.77% of the test's
/// simulated frame, so the margin is now 0.2 points.
pub const TARGET: f64 = 0.9995;

/// The chosen layers and what they measured.
#[derive(Clone, Debug, PartialEq)]
pub struct FloatChoice {
    /// Layers kept in float (names as [`lmsc_runtime::native::quantize::layer_of`] gives them), in the order they were added.
    pub layers: Vec<String>,
    /// Share of labels equal to float with them, over the calibration grids.
    pub agreement: f64,
    /// Share with every layer in int8.
    pub all_int8: f64,
    /// Int8 graphs built and run.
    pub trials: usize,
}

/// Chooses the float layers of the graph at `graph` (a single `.onnx` with calibration ranges) among
/// `candidates` (layer, multiply-adds), measured on `grids` (`[N, X, Y, Z]`, 0/1).
pub fn choose(
    graph: &Path,
    candidates: &[(String, u64)],
    grids: ArrayView4<'_, u8>,
    target: f64,
) -> Result<FloatChoice> {
    let open = |kernels: Kernels, float: Option<Vec<String>>| {
        Engine::open_with(
            graph,
            &EngineOptions {
                kernels,
                int8_float: float,
                ..Default::default()
            },
        )
        .with_context(|| format!("opening {} to measure its int8 agreement", graph.display()))
    };
    let float = open(Kernels::Native, None)?;
    let scale = *float
        .scales()
        .first()
        .with_context(|| format!("{} holds no graph", graph.display()))?;
    let reference = float.complete(grids, scale, Want::LABELS)?.labels;
    drop(float);
    let mut trials = 0;
    let mut agreement = |layers: &[String]| -> Result<f64> {
        trials += 1;
        let int8 = open(Kernels::NativeInt8, Some(layers.to_vec()))?;
        ensure!(
            int8.info(scale)?.native_kernels.contains(&"int8-trunk"),
            "{} did not open with an int8 trunk, so its agreement cannot be measured",
            graph.display()
        );
        let labels = int8.complete(grids, scale, Want::LABELS)?.labels;
        let same = labels
            .iter()
            .zip(reference.iter())
            .filter(|(a, b)| a == b)
            .count();
        Ok(same as f64 / reference.len().max(1) as f64)
    };

    let all_int8 = agreement(&[])?;
    let mut layers = Vec::new();
    let mut reached = all_int8;
    if all_int8 < target {
        // How much each layer moves on its own (every other layer in float), per multiply-add it holds.
        let names: Vec<String> = candidates.iter().map(|(l, _)| l.clone()).collect();
        let mut moved = Vec::new();
        for (c, macs) in candidates {
            let others: Vec<String> = names.iter().filter(|o| *o != c).cloned().collect();
            let alone = agreement(&others)?;
            if alone < 1.0 {
                moved.push(((1.0 - alone) / (*macs as f64 + 1.0), c.clone()));
            }
        }
        moved.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (_, c) in moved {
            layers.push(c);
            reached = agreement(&layers)?;
            if reached >= target {
                break;
            }
        }
        if reached < target {
            // Only together do the rest move labels: every layer in float is always exact.
            layers = names;
            reached = agreement(&layers)?;
        }
    }
    Ok(FloatChoice {
        layers,
        agreement: reached,
        all_int8,
        trials,
    })
}
