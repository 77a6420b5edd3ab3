//! What a graph says about itself: the `lmsc.*` metadata, read into [`GraphInfo`] and checked against
//! the graph's input and outputs, so a wrong file fails at open, not mid-run.

use super::display_name;
use crate::contract::{GraphContract, INPUT_NAME, LABELS_NAME, LOGITS_NAME};
use crate::error::{bail, ensure, rejected, Result};
use crate::grid::{GridDims, Scale};
use ort::session::Session;
use ort::value::{TensorElementType, ValueType};
use std::path::{Path, PathBuf};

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
    /// usable on it, say, or that no digest vouched for it); the CLI prints it once.
    pub notice: Option<String>,
    /// Lower-case hex sha256 of the bytes that were loaded (and hashed: ONNX Runtime gets those bytes).
    pub sha256: String,
    /// Whether `sha256` matched the one `manifest.json` records ([`super::Verify`]).
    pub verified: bool,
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
            .ok_or_else(|| {
                rejected!(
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
        .map_err(|e| rejected!("{name}: cannot read the graph metadata: {e}"))?;
    let c = GraphContract::parse(&name, |key| meta.custom(key))?;
    check_signature(session, &name, c.grid, c.output, c.num_classes)?;
    Ok(GraphInfo {
        path: path.to_path_buf(),
        model: c.model,
        scale: c.scale,
        grid: c.grid,
        output: c.output,
        voxel_size: c.voxel_size,
        grid_origin: c.grid_origin,
        num_classes: c.num_classes,
        class_names: c.class_names,
        class_colors: c.class_colors,
        inverse_learning_map: c.inverse_learning_map,
        training_run: c.training_run,
        params: None,
        file_bytes: 0,
        native_isa: None,
        native_kernels: Vec::new(),
        int8_float: None,
        notice: None,
        sha256: String::new(),
        verified: false,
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
        rejected!(
            "{name}: expected one input named `{INPUT_NAME}`, found [{}]",
            inputs
                .iter()
                .map(|i| i.name())
                .collect::<Vec<_>>()
                .join(", ")
        )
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
            .ok_or_else(|| {
                rejected!(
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
        bail!(rejected!("{name}: `{what}` is not a tensor ({t})"));
    };
    ensure!(
        *got == ty,
        rejected!("{name}: `{what}` has element type {got}, expected {ty}")
    );
    let rank_ok = shape.len() == dims.len() + 1;
    let dims_ok = rank_ok
        && shape[1..]
            .iter()
            .zip(dims)
            .all(|(&s, &d)| s < 0 || s as usize == d);
    ensure!(
        dims_ok,
        rejected!(
            "{name}: `{what}` has shape {shape}, expected [N, {}]",
            dims.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )
    );
    Ok(())
}
