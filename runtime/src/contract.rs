//! The graph contract, defined once: the tensor names and `lmsc.*` metadata every exported graph
//! carries, so a graph file describes itself (geometry, class tables, where its weights came from). The
//! trainer's exporter writes a [`GraphContract`] with [`GraphContract::to_pairs`]; the engine reads it
//! back with [`GraphContract::parse`], which checks every value, so a wrong file fails at open.

use crate::error::{ensure, rejected, Result};
use crate::grid::{GridDims, Scale, GRID_ORIGIN, NUM_CLASSES, VOXEL_SIZE};
use crate::labels::{CLASS_COLORS, CLASS_NAMES, INVERSE_LEARNING_MAP};

/// Version of the contract (`lmsc.format`).
pub const GRAPH_FORMAT: &str = "1";
/// The input: `uint8 [N, X, Y, Z]` occupancy, 0/1.
pub const INPUT_NAME: &str = "occupancy";
/// The class scores: `float32 [N, C, X, Y, Z]` at the graph's scale.
pub const LOGITS_NAME: &str = "logits";
/// The arg-max of the logits: `uint8 [N, X, Y, Z]`.
pub const LABELS_NAME: &str = "labels";

/// Largest input grid a graph may declare (64 times SemanticKITTI's). Callers allocate grids of the size
/// the metadata states, and a graph with symbolic axes cannot be checked against its shapes, so the
/// metadata alone must not be able to ask for gigabytes.
pub const MAX_GRID_VOXELS: usize = 1 << 27;

/// What a graph says about itself.
#[derive(Clone, Debug, PartialEq)]
pub struct GraphContract {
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
    /// Where the weights came from, stored verbatim.
    pub training_run: serde_json::Value,
}

impl GraphContract {
    /// The contract of a SemanticKITTI model's graph at `scale`: the voxelizer's geometry and the
    /// dataset's class tables.
    pub fn semantic_kitti(
        model: &str,
        scale: Scale,
        grid: GridDims,
        num_classes: usize,
        training_run: serde_json::Value,
    ) -> Result<Self> {
        ensure!(
            num_classes == NUM_CLASSES,
            rejected!(
                "the LMSC graph contract carries the SemanticKITTI class tables ({NUM_CLASSES} classes) \
                 but this model has {num_classes} classes; train with {NUM_CLASSES} classes to export it"
            )
        );
        Ok(GraphContract {
            model: model.to_string(),
            scale,
            grid,
            output: grid.at(scale)?,
            voxel_size: VOXEL_SIZE,
            grid_origin: GRID_ORIGIN,
            num_classes,
            class_names: CLASS_NAMES.iter().map(|s| s.to_string()).collect(),
            class_colors: CLASS_COLORS.to_vec(),
            inverse_learning_map: INVERSE_LEARNING_MAP.to_vec(),
            training_run,
        })
    }

    /// The metadata pairs, as the exporter writes them into the graph.
    pub fn to_pairs(&self) -> Vec<(String, String)> {
        let pairs = [
            ("lmsc.format", GRAPH_FORMAT.to_string()),
            ("lmsc.model", self.model.clone()),
            ("lmsc.scale", self.scale.name().to_string()),
            ("lmsc.grid_dims", self.grid.to_string()),
            ("lmsc.output_dims", self.output.to_string()),
            ("lmsc.voxel_size", self.voxel_size.to_string()),
            ("lmsc.grid_origin", json(&self.grid_origin)),
            ("lmsc.num_classes", self.num_classes.to_string()),
            ("lmsc.class_names", json(&self.class_names)),
            ("lmsc.class_colors", json(&self.class_colors)),
            (
                "lmsc.inverse_learning_map",
                json(&self.inverse_learning_map),
            ),
            ("lmsc.training_run", json(&self.training_run)),
        ];
        pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
    }

    /// Reads and checks the metadata of graph `name`; `get` looks a key up in its custom metadata.
    pub fn parse(name: &str, get: impl Fn(&str) -> Option<String>) -> Result<Self> {
        let need = |key: &str| -> Result<String> {
            get(key).ok_or_else(|| {
                rejected!(
                    "{name} is not an LMSC graph: metadata key {key} missing (export it with the LMSC \
                     trainer, which writes the lmsc.* metadata)"
                )
            })
        };
        let format = need("lmsc.format")?;
        ensure!(
            format == GRAPH_FORMAT,
            rejected!(
                "{name}: graph format lmsc.format={format} is not supported (this runtime reads format \
                 {GRAPH_FORMAT})"
            )
        );
        let bad = |key: &str, value: &str, expected: &str| {
            rejected!("{name}: metadata {key}={value:?} is malformed, expected {expected}")
        };
        let scale_s = need("lmsc.scale")?;
        let scale: Scale = scale_s
            .parse()
            .map_err(|_| bad("lmsc.scale", &scale_s, "1_1, 1_2, 1_4 or 1_8"))?;
        let grid_s = need("lmsc.grid_dims")?;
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
        let output_s = need("lmsc.output_dims")?;
        let output: GridDims = output_s
            .parse()
            .map_err(|_| bad("lmsc.output_dims", &output_s, "like 64x64x8"))?;
        let expected_out = grid.at(scale).map_err(|e| {
            rejected!("{name}: lmsc.grid_dims {grid} cannot be divided at scale {scale}: {e}")
        })?;
        ensure!(
            output == expected_out,
            rejected!(
                "{name}: lmsc.output_dims {output} does not match grid {grid} at scale {scale} \
                 ({expected_out})"
            )
        );
        let vs = need("lmsc.voxel_size")?;
        let voxel_size: f32 = vs
            .parse()
            .ok()
            .filter(|v: &f32| v.is_finite() && *v > 0.0)
            .ok_or_else(|| bad("lmsc.voxel_size", &vs, "a positive number of metres"))?;
        let origin_s = need("lmsc.grid_origin")?;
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
        let nc_s = need("lmsc.num_classes")?;
        let num_classes: usize = nc_s
            .parse()
            .ok()
            .filter(|n| (2..=255).contains(n))
            .ok_or_else(|| bad("lmsc.num_classes", &nc_s, "an integer in 2..=255"))?;
        let names_s = need("lmsc.class_names")?;
        let class_names: Vec<String> = serde_json::from_str(&names_s)
            .map_err(|_| bad("lmsc.class_names", &names_s, "a JSON array of strings"))?;
        let colors_s = need("lmsc.class_colors")?;
        let class_colors: Vec<[u8; 3]> = serde_json::from_str(&colors_s).map_err(|_| {
            bad(
                "lmsc.class_colors",
                &colors_s,
                "a JSON array of [r, g, b] in 0..=255",
            )
        })?;
        let inv_s = need("lmsc.inverse_learning_map")?;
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
                rejected!("{name}: {key} has {len} entries but lmsc.num_classes is {num_classes}")
            );
        }
        let model = need("lmsc.model")?;
        let training_run = get("lmsc.training_run")
            .map(|s| serde_json::from_str(&s).unwrap_or(serde_json::Value::String(s)))
            .unwrap_or(serde_json::Value::Null);
        Ok(GraphContract {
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
        })
    }
}

/// JSON text of a contract value; serializing these plain types cannot fail.
fn json(v: &impl serde::Serialize) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contract() -> GraphContract {
        GraphContract::semantic_kitti(
            "LMSCNet",
            Scale::S1_4,
            GridDims::SEMANTIC_KITTI,
            NUM_CLASSES,
            serde_json::json!({"epoch": 3}),
        )
        .unwrap()
    }

    #[test]
    fn geometry_strings_follow_the_contract() {
        let pairs = contract().to_pairs();
        let get = |k: &str| pairs.iter().find(|(key, _)| key == k).unwrap().1.clone();
        assert_eq!(get("lmsc.grid_dims"), "256x256x32");
        assert_eq!(get("lmsc.output_dims"), "64x64x8");
        assert_eq!(get("lmsc.voxel_size"), "0.2");
        assert_eq!(get("lmsc.grid_origin"), "[0.0,-25.6,-2.0]");
        assert_eq!(get("lmsc.model"), "LMSCNet");
        let names: Vec<String> = serde_json::from_str(&get("lmsc.class_names")).unwrap();
        assert_eq!(names.len(), 20);
    }

    #[test]
    fn what_is_written_reads_back_the_same() {
        let c = contract();
        let pairs = c.to_pairs();
        let get = |k: &str| pairs.iter().find(|(key, _)| key == k).map(|p| p.1.clone());
        assert_eq!(GraphContract::parse("g.onnx", get).unwrap(), c);
    }

    #[test]
    fn another_class_count_cannot_be_exported() {
        let e = GraphContract::semantic_kitti(
            "LMSCNet",
            Scale::S1_1,
            GridDims::SEMANTIC_KITTI,
            5,
            serde_json::Value::Null,
        )
        .unwrap_err();
        assert!(matches!(e, crate::Error::ModelRejected(_)), "{e}");
    }

    #[test]
    fn a_missing_or_malformed_key_is_refused_naming_it() {
        let pairs = contract().to_pairs();
        for key in ["lmsc.scale", "lmsc.grid_dims", "lmsc.class_names"] {
            let missing = |k: &str| {
                (k != key).then(|| pairs.iter().find(|(p, _)| p == k).map(|p| p.1.clone()))?
            };
            let e = GraphContract::parse("g.onnx", missing).unwrap_err();
            assert!(e.to_string().contains(key), "{e}");
            let garbled = |k: &str| {
                if k == key {
                    Some("[[[".to_string())
                } else {
                    pairs.iter().find(|(p, _)| p == k).map(|p| p.1.clone())
                }
            };
            let e = GraphContract::parse("g.onnx", garbled).unwrap_err();
            assert!(matches!(e, crate::Error::ModelRejected(_)) && e.to_string().contains(key));
        }
    }
}
