//! `lmsc.native`: what the native kernels need from a graph, as the exporter writes it (tensor names
//! where the ORT part starts and stops, the BatchNorm-folded weights as base64 blobs).

use super::head;
use crate::error::{ensure, rejected, Context, Result};
use base64::Engine as _;
use serde::{Deserialize, Serialize};

/// The metadata key holding a JSON [`NativeSpec`].
pub const METADATA_KEY: &str = "lmsc.native";
/// The newest spec version this runtime reads (it reads every older one too). 2 added
/// [`NativeSpec::fused`]; an exporter writes 1 when a graph has no fused heads.
pub const SPEC_VERSION: u32 = 2;

/// What the native kernels need from a graph, written by the exporter.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NativeSpec {
    pub version: u32,
    /// The first convolution + ReLU, when it reads the occupancy grid directly.
    pub stem: Option<StemSpec>,
    pub head: HeadSpec,
    /// Coarse heads fused into this graph's output (the 1:1 graph), coarsest first: the output is
    /// the head's logits plus, per voxel, `sum weight * log_softmax(coarse logits)` of the coarse
    /// voxel above it, summed coarsest first at each head's resolution. Empty for a plain head.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fused: Vec<FusedHeadSpec>,
    /// Activation ranges of the graph's 2D tensors on calibration frames, for an int8 trunk
    /// ([`super::quantize`]); empty when the exporter had no calibration data.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ranges: Vec<Range>,
    /// The layers ([`super::quantize::layer_of`]) the int8 trunk keeps in float, chosen by the exporter from
    /// measured agreement with float; `None` for graphs exported before it measured
    /// ([`super::quantize::DEFAULT_FLOAT`] applies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub int8_float: Option<Vec<String>>,
}

/// The `[min, max]` one tensor took over the calibration frames.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Range {
    pub tensor: String,
    pub min: f32,
    pub max: f32,
}

/// `relu(conv2d(occupancy as [Z, X, Y] channels))`, 3x3, padding 1.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StemSpec {
    /// The graph tensor holding the stem's output, `[N, C, X, Y]` float: where the ORT part starts.
    pub output: String,
    /// Weight `[C, Z, 3, 3]` and bias `[C]`.
    pub conv: Blob,
    /// The rest of `Encoder_block1`. Optional, so graphs exported before it still load; runtimes
    /// that predate it ignore it and start ORT at `output`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next: Option<NextSpec>,
}

/// `relu(conv2d(stem output))`, 3x3, padding 1, and the 2x2 max-pool of it that opens the next block.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NextSpec {
    /// The graph tensor holding its output `[N, C, X, Y]` (the 1:1 decoder's skip connection).
    pub output: String,
    /// The graph tensor holding the max-pool of `output`, `[N, C, X/2, Y/2]`.
    pub pooled: String,
    /// Weight `[C, C_stem, 3, 3]` and bias `[C]`.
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

/// A coarse head whose log-probabilities the output adds ([`NativeSpec::fused`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FusedHeadSpec {
    /// Its voxels' side in the output's voxels (2 for the 1:2 head of the 1:1 graph).
    pub factor: usize,
    pub weight: f32,
    pub head: HeadSpec,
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
                rejected!(
                    "{what}.{part}: {} bytes is not a whole number of f32",
                    bytes.len()
                )
            );
            let v: Vec<f32> = bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            ensure!(
                v.iter().all(|x| x.is_finite()),
                rejected!("{what}.{part} holds a non-finite weight")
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
            .ok_or_else(|| rejected!("{what}: bad shape {:?}", self.shape))?;
        ensure!(
            weight.len() == count && bias.len() == self.shape[0],
            rejected!(
                "{what}: shape {:?} needs {count} weights and {} biases, found {} and {}",
                self.shape,
                self.shape[0],
                weight.len(),
                bias.len()
            )
        );
        Ok(ConvWeights {
            shape: self.shape.clone(),
            weight,
            bias,
        })
    }
}

impl NativeSpec {
    /// Why the kernels cannot run this graph although it parses, e.g. a head trained for another
    /// class count: the engine then lets ONNX Runtime run all of it, with a notice.
    pub fn unsupported(&self) -> Option<String> {
        let classes = self.head.conv_classes.shape.first().copied().unwrap_or(0);
        if classes != crate::grid::NUM_CLASSES {
            return Some(format!(
                "the head predicts {classes} classes and the native head kernel is built for {}",
                crate::grid::NUM_CLASSES
            ));
        }
        let planes = self.head.conv0.shape.first().copied().unwrap_or(0);
        if planes != head::PLANES {
            return Some(format!(
                "the head has {planes} feature planes and the native head kernel is built for {}",
                head::PLANES
            ));
        }
        None
    }

    pub fn parse(json: &str) -> Result<NativeSpec> {
        let spec: NativeSpec = serde_json::from_str(json)
            .context("the lmsc.native metadata is not a valid kernel description")?;
        ensure!(
            (1..=SPEC_VERSION).contains(&spec.version),
            rejected!(
                "lmsc.native version {} is not supported (this runtime reads 1 to {SPEC_VERSION})",
                spec.version
            )
        );
        ensure!(
            spec.version >= 2 || spec.fused.is_empty(),
            rejected!("lmsc.native version 1 cannot carry fused heads")
        );
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Graphs exported before the encoder kernel have no `stem.next`; they must still parse (and then
    /// run stem -> ORT -> head).
    #[test]
    fn spec_without_the_encoder_parses() {
        let blob = Blob::encode(&[1, 1, 3, 3], &[0.5; 9], &[0.0]);
        let mut spec = NativeSpec {
            version: SPEC_VERSION,
            stem: Some(StemSpec {
                output: "s".into(),
                conv: blob.clone(),
                next: None,
            }),
            head: HeadSpec {
                input: "h".into(),
                dilations: vec![1],
                conv0: blob.clone(),
                conv1: vec![],
                conv2: vec![],
                conv_classes: blob.clone(),
            },
            fused: vec![],
            ranges: vec![],
            int8_float: None,
        };
        let json = serde_json::to_string(&spec).unwrap();
        assert!(!json.contains("next"), "{json}");
        assert!(NativeSpec::parse(&json)
            .unwrap()
            .stem
            .unwrap()
            .next
            .is_none());
        spec.stem.as_mut().unwrap().next = Some(NextSpec {
            output: "e".into(),
            pooled: "p".into(),
            conv: blob,
        });
        let json = serde_json::to_string(&spec).unwrap();
        let back = NativeSpec::parse(&json)
            .unwrap()
            .stem
            .unwrap()
            .next
            .unwrap();
        assert_eq!((back.output.as_str(), back.pooled.as_str()), ("e", "p"));
    }
}
