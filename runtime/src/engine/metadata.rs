//! What a graph says about itself: the `lmsc.*` metadata, read into [`GraphInfo`] and checked against
//! the graph's input and outputs, so a wrong file fails at open, not mid-run.

use super::{display_name, GRAPH_FORMAT, INPUT_NAME, LABELS_NAME, LOGITS_NAME};
use crate::grid::{GridDims, Scale};
use anyhow::{anyhow, bail, ensure, Context, Result};
use ort::session::Session;
use ort::value::{TensorElementType, ValueType};
use std::path::{Path, PathBuf};

/// Largest input grid a graph may declare (64 times SemanticKITTI's). Callers allocate grids of the size
/// the metadata states, and a graph with symbolic axes cannot be checked against its shapes, so the
/// metadata alone must not be able to ask for gigabytes.
const MAX_GRID_VOXELS: usize = 1 << 27;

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
    /// With an int8 trunk, the layers it kept in float (the graph's measured choice, or the override).
    pub int8_float: Option<Vec<String>>,
    /// Something the user should hear about how this graph runs (native kernels asked for but not
    /// usable on it, say); the CLI prints it once.
    pub notice: Option<String>,
}

impl GraphInfo {
    pub(super) fn file_name(&self) -> String {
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

/// Reads and validates the `lmsc.*` metadata and the input/output signature.
pub(super) fn read_info(session: &Session, path: &Path) -> Result<GraphInfo> {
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
        int8_float: None,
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
