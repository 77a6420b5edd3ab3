//! Hand-written kernels for the two parts of LMSCNet that ONNX Runtime's CPU kernels serve worst, and
//! the plan that splices them around an ORT run of the rest.
//!
//! * [`stem`]: the first 2D convolution reads a binary grid that is ~0.6% occupied, so it is a scatter of
//!   weight columns from the occupied voxels (~100x less work than the dense convolution).
//! * [`head`]: the 3D segmentation head, direct 8-channel convolutions with fused epilogues.
//!
//! The exporter describes both in the graph's `lmsc.native` metadata ([`NativeSpec`]): the tensor names
//! where the ORT part starts and stops, and the (BatchNorm-folded) weights. The graph itself stays plain
//! ONNX that any runtime can execute end to end; this is the same math, bit-for-bit modulo float
//! summation order, and the golden tests check it against libtorch and against the pure-ORT path.

pub mod head;
pub mod runner;
pub mod simd;
pub mod split;
pub mod stem;

use anyhow::{ensure, Context, Result};
use base64::Engine as _;
use serde::{Deserialize, Serialize};

/// The metadata key holding a JSON [`NativeSpec`].
pub const METADATA_KEY: &str = "lmsc.native";
/// The only spec version this runtime reads.
pub const SPEC_VERSION: u32 = 1;

/// What the native kernels need from a graph, written by the exporter.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NativeSpec {
    pub version: u32,
    /// The first convolution + ReLU, when it reads the occupancy grid directly.
    pub stem: Option<StemSpec>,
    pub head: HeadSpec,
}

/// `relu(conv2d(occupancy as [Z, X, Y] channels))`, 3x3, padding 1.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StemSpec {
    /// The graph tensor holding the stem's output, `[N, C, X, Y]` float: where the ORT part starts.
    pub output: String,
    /// Weight `[C, Z, 3, 3]` and bias `[C]`.
    pub conv: Blob,
}

/// A segmentation head, spec §2.3, with BatchNorm folded into `conv1`/`conv2`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HeadSpec {
    /// The graph tensor the head reads, the 2D map `[N, Z, X, Y]`: where the ORT part stops.
    pub input: String,
    pub dilations: Vec<usize>,
    pub conv0: Blob,
    pub conv1: Vec<Blob>,
    pub conv2: Vec<Blob>,
    pub conv_classes: Blob,
}

/// A weight tensor and its bias, as base64 little-endian f32.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Blob {
    pub shape: Vec<usize>,
    pub weight: String,
    pub bias: String,
}

/// Decoded [`Blob`].
#[derive(Clone, Debug)]
pub struct ConvWeights {
    pub shape: Vec<usize>,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Blob {
    pub fn encode(shape: &[usize], weight: &[f32], bias: &[f32]) -> Blob {
        let b64 = |v: &[f32]| {
            let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            base64::engine::general_purpose::STANDARD.encode(bytes)
        };
        Blob {
            shape: shape.to_vec(),
            weight: b64(weight),
            bias: b64(bias),
        }
    }

    pub fn decode(&self, what: &str) -> Result<ConvWeights> {
        let floats = |s: &str, part: &str| -> Result<Vec<f32>> {
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(s)
                .with_context(|| format!("{what}.{part} is not base64"))?;
            ensure!(
                bytes.len() % 4 == 0,
                "{what}.{part}: {} bytes is not a whole number of f32",
                bytes.len()
            );
            let v: Vec<f32> = bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            ensure!(
                v.iter().all(|x| x.is_finite()),
                "{what}.{part} holds a non-finite weight"
            );
            Ok(v)
        };
        let weight = floats(&self.weight, "weight")?;
        let bias = floats(&self.bias, "bias")?;
        let count = self
            .shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .filter(|&n| n > 0)
            .with_context(|| format!("{what}: bad shape {:?}", self.shape))?;
        ensure!(
            weight.len() == count && bias.len() == self.shape[0],
            "{what}: shape {:?} needs {count} weights and {} biases, found {} and {}",
            self.shape,
            self.shape[0],
            weight.len(),
            bias.len()
        );
        Ok(ConvWeights {
            shape: self.shape.clone(),
            weight,
            bias,
        })
    }
}

impl NativeSpec {
    pub fn parse(json: &str) -> Result<NativeSpec> {
        let spec: NativeSpec = serde_json::from_str(json)
            .context("the lmsc.native metadata is not a valid kernel description")?;
        ensure!(
            spec.version == SPEC_VERSION,
            "lmsc.native version {} is not supported (this runtime reads {SPEC_VERSION})",
            spec.version
        );
        Ok(spec)
    }
}

/// Everything needed to run one graph with the native kernels: the kernels with their weights, and the
/// ONNX model of the part in between for ORT.
pub struct NativePlan {
    pub stem: Option<stem::Stem>,
    pub head: head::Head,
    /// The ORT part: from the stem's output (or the occupancy input) to the head's input.
    pub trunk: Vec<u8>,
    /// The name of the trunk's input tensor.
    pub trunk_input: String,
    pub isa: simd::Isa,
}

impl NativePlan {
    /// Builds the plan for a graph whose input grid is `grid` ([X, Y, Z]) and whose head produces
    /// `out` ([X, Y, Z] at the graph's scale).
    pub fn new(
        model_bytes: &[u8],
        spec: &NativeSpec,
        grid: [usize; 3],
        out: [usize; 3],
        isa: simd::Isa,
    ) -> Result<NativePlan> {
        let h = &spec.head;
        let decode_all = |blobs: &[Blob], what: &str| -> Result<Vec<ConvWeights>> {
            blobs
                .iter()
                .enumerate()
                .map(|(i, b)| b.decode(&format!("head.{what}.{i}")))
                .collect()
        };
        let head = head::Head::new(
            [out[2], out[0], out[1]],
            &h.conv0.decode("head.conv0")?,
            &decode_all(&h.conv1, "conv1")?,
            &decode_all(&h.conv2, "conv2")?,
            &h.conv_classes.decode("head.conv_classes")?,
            &h.dilations,
            isa,
        )?;
        let stem = spec
            .stem
            .as_ref()
            .map(|s| stem::Stem::new(&s.conv.decode("stem.conv")?, grid[2]))
            .transpose()?;
        let start = spec.stem.as_ref().map(|s| s.output.as_str());
        let start_dims = stem
            .as_ref()
            .map(|s| [None, Some(s.channels()), Some(grid[0]), Some(grid[1])]);
        let trunk = split::subgraph(
            model_bytes,
            start.zip(start_dims.as_ref().map(|d| &d[..])),
            &h.input,
        )?;
        Ok(NativePlan {
            stem,
            head,
            trunk,
            trunk_input: start.unwrap_or(crate::engine::INPUT_NAME).to_string(),
            isa,
        })
    }
}
