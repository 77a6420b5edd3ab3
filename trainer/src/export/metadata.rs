//! The `lmsc.*` metadata every exported graph carries: the runtime's [`GraphContract`], filled from the
//! model's configuration, so the exporter writes exactly what the engine reads and checks.

use crate::model::ModelConfig;
use anyhow::Result;
use lmsc_runtime::contract::GraphContract;
use lmsc_runtime::grid::Scale;

/// The metadata pairs for `scale`'s graph of a model with `cfg`; `training_run` is stored verbatim.
pub fn metadata(
    cfg: &ModelConfig,
    scale: Scale,
    training_run: &serde_json::Value,
) -> Result<Vec<(String, String)>> {
    let contract = GraphContract::semantic_kitti(
        cfg.variant.name(),
        scale,
        cfg.grid,
        cfg.num_classes,
        training_run.clone(),
    )?;
    Ok(contract.to_pairs())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Variant;

    #[test]
    fn the_model_config_fills_the_contract() {
        let cfg = ModelConfig::semantic_kitti(Variant::Multiscale);
        let m = metadata(&cfg, Scale::S1_4, &serde_json::json!({"epoch": 3})).unwrap();
        let get = |k: &str| m.iter().find(|(key, _)| key == k).map(|p| p.1.clone());
        let c = GraphContract::parse("g", get).unwrap();
        assert_eq!(c.model, "LMSCNet");
        assert_eq!(
            (c.scale, c.grid, c.num_classes),
            (Scale::S1_4, cfg.grid, 20)
        );
        assert_eq!(c.training_run, serde_json::json!({"epoch": 3}));
        let mut bad = cfg;
        bad.num_classes = 5;
        assert!(metadata(&bad, Scale::S1_1, &serde_json::Value::Null).is_err());
    }
}
