//! `trainer info`: parameters and FLOPs per output scale, derived from the graph.

use super::graph::Graph;
use super::lmscnet::{build, ModelConfig, Variant};
use anyhow::Result;
use lmsc_runtime::grid::Scale;
use serde::Serialize;

/// The paper's Table 3 GFLOPs for the 256x256x32 grid, for comparison.
pub const PAPER_GFLOPS: [(Scale, f64); 4] = [
    (Scale::S1_1, 72.6),
    (Scale::S1_2, 13.7),
    (Scale::S1_4, 5.7),
    (Scale::S1_8, 4.4),
];

#[derive(Serialize, Debug)]
pub struct ScaleInfo {
    pub scale: String,
    /// Parameters the inference path of this scale uses (the paper's per-scale count).
    pub params: usize,
    /// 2 x multiply-accumulates for one sample.
    pub gflops: f64,
    pub paper_gflops: Option<f64>,
}

#[derive(Serialize, Debug)]
pub struct ModelInfo {
    pub model: String,
    pub grid: [usize; 3],
    pub num_classes: usize,
    pub trainable_params: usize,
    pub scales: Vec<ScaleInfo>,
}

pub fn model_info(cfg: &ModelConfig) -> Result<ModelInfo> {
    let g: Graph = build(cfg)?;
    let grid = cfg.grid.shape();
    let mut scales = Vec::new();
    for scale in [Scale::S1_8, Scale::S1_4, Scale::S1_2, Scale::S1_1] {
        if g.output(scale).is_err() {
            continue;
        }
        let params = g
            .params(&[scale])?
            .iter()
            .filter(|p| p.trainable)
            .map(|p| p.numel())
            .sum();
        let gflops = 2.0 * g.macs(scale, grid)? as f64 / 1e9;
        let paper = (cfg.grid == lmsc_runtime::grid::GridDims::SEMANTIC_KITTI
            && cfg.num_classes == 20)
            .then(|| {
                PAPER_GFLOPS
                    .iter()
                    .find(|(s, _)| *s == scale)
                    .map(|(_, f)| *f)
            })
            .flatten();
        scales.push(ScaleInfo {
            scale: scale.name().to_string(),
            params,
            gflops,
            paper_gflops: paper,
        });
    }
    let trainable_params = g
        .all_params()
        .iter()
        .filter(|p| p.trainable)
        .map(|p| p.numel())
        .sum();
    Ok(ModelInfo {
        model: cfg.variant.name().into(),
        grid,
        num_classes: cfg.num_classes,
        trainable_params,
        scales,
    })
}

impl ModelInfo {
    pub fn table(&self) -> String {
        let mut s = format!(
            "{} on a {}x{}x{} grid, {} classes: {} trainable parameters\n",
            self.model,
            self.grid[0],
            self.grid[1],
            self.grid[2],
            self.num_classes,
            self.trainable_params
        );
        s += "scale   params     GFLOPs   paper\n";
        for r in &self.scales {
            let paper = r
                .paper_gflops
                .map(|p| format!("{p:.1}"))
                .unwrap_or_else(|| "-".into());
            s += &format!(
                "1:{:<5} {:>9} {:>8.2} {:>7}\n",
                &r.scale[2..],
                r.params,
                r.gflops,
                paper
            );
        }
        s
    }
}

/// Both variants at SemanticKITTI size; used by `trainer info` without arguments.
pub fn default_variants() -> [ModelConfig; 2] {
    [
        ModelConfig::semantic_kitti(Variant::Multiscale),
        ModelConfig::semantic_kitti(Variant::SingleScale),
    ]
}
