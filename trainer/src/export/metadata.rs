//! The `lmsc.*` metadata every exported graph carries, so a graph file describes itself: geometry, class
//! tables and where its weights came from. The runtime reads and checks exactly these keys.

use crate::model::ModelConfig;
use anyhow::{ensure, Result};
use lmsc_runtime::grid::{Scale, GRID_ORIGIN, NUM_CLASSES, VOXEL_SIZE};
use lmsc_runtime::labels::{CLASS_COLORS, CLASS_NAMES, INVERSE_LEARNING_MAP};

/// Version of the graph contract written (`lmsc.format`).
pub const GRAPH_FORMAT: &str = "1";

/// The metadata pairs for `scale`'s graph of a model with `cfg`; `training_run` is stored verbatim.
pub fn metadata(
    cfg: &ModelConfig,
    scale: Scale,
    training_run: &serde_json::Value,
) -> Result<Vec<(String, String)>> {
    ensure!(
        cfg.num_classes == NUM_CLASSES,
        "the LMSC graph contract carries the SemanticKITTI class tables ({NUM_CLASSES} classes) but this \
         model has {} classes; train with {NUM_CLASSES} classes to export it",
        cfg.num_classes
    );
    let out = cfg.grid.at(scale)?;
    let pairs = [
        ("lmsc.format", GRAPH_FORMAT.to_string()),
        ("lmsc.model", cfg.variant.name().to_string()),
        ("lmsc.scale", scale.name().to_string()),
        ("lmsc.grid_dims", cfg.grid.to_string()),
        ("lmsc.output_dims", out.to_string()),
        ("lmsc.voxel_size", VOXEL_SIZE.to_string()),
        ("lmsc.grid_origin", serde_json::to_string(&GRID_ORIGIN)?),
        ("lmsc.num_classes", cfg.num_classes.to_string()),
        ("lmsc.class_names", serde_json::to_string(&CLASS_NAMES)?),
        ("lmsc.class_colors", serde_json::to_string(&CLASS_COLORS)?),
        (
            "lmsc.inverse_learning_map",
            serde_json::to_string(&INVERSE_LEARNING_MAP)?,
        ),
        ("lmsc.training_run", serde_json::to_string(training_run)?),
    ];
    Ok(pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Variant;

    #[test]
    fn geometry_strings_follow_the_contract() {
        let cfg = ModelConfig::semantic_kitti(Variant::Multiscale);
        let m = metadata(&cfg, Scale::S1_4, &serde_json::json!({"epoch": 3})).unwrap();
        let get = |k: &str| m.iter().find(|(key, _)| key == k).unwrap().1.clone();
        assert_eq!(get("lmsc.grid_dims"), "256x256x32");
        assert_eq!(get("lmsc.output_dims"), "64x64x8");
        assert_eq!(get("lmsc.voxel_size"), "0.2");
        assert_eq!(get("lmsc.grid_origin"), "[0.0,-25.6,-2.0]");
        assert_eq!(get("lmsc.model"), "LMSCNet");
        let names: Vec<String> = serde_json::from_str(&get("lmsc.class_names")).unwrap();
        assert_eq!(names.len(), 20);
        let mut bad = cfg;
        bad.num_classes = 5;
        assert!(metadata(&bad, Scale::S1_1, &serde_json::Value::Null).is_err());
    }
}
