//! Hand-written kernels for the parts of LMSCNet that ONNX Runtime's CPU kernels serve worst, and
//! the plan that splices them around an ORT run of the rest.
//!
//! * [`stem`]: the first 2D convolution reads a binary grid that is ~0.6% occupied, so it is a scatter of
//!   weight columns from the occupied voxels (~100x less work than the dense convolution).
//! * [`encoder`]: the convolution after it, computed only near occupied columns (its output is one
//!   constant vector elsewhere), with the next block's 2x2 max-pool fused in.
//! * [`chain`]: the encoder convolutions after the stem as Winograd F(2x2, 3x3) ([`conv2d`]), the
//!   first only near occupied columns: ORT runs them near the FMA peak already, so only fewer
//!   multiplies beat it; and [`decoder`] the rest up to the head (with [`deconv`]). Both are read
//!   from the graph itself; with them ORT runs nothing.
//! * [`head`]: the 3D segmentation head, direct 8-channel convolutions with fused epilogues.
//!
//! [`quantize`] can rewrite the ORT part to int8 from activation ranges the exporter measured.
//!
//! The exporter describes the stem, encoder and head in the graph's `lmsc.native` metadata ([`NativeSpec`]): the tensor names
//! where the ORT part starts and stops, and the (BatchNorm-folded) weights. The graph itself stays plain
//! ONNX that any runtime can execute end to end; this is the same math, bit-for-bit modulo float
//! summation order, and the golden tests check it against libtorch and against the pure-ORT path.

pub mod chain;
pub mod conv2d;
pub mod decoder;
pub mod deconv;
pub mod encoder;
pub mod fusion;
pub mod head;
pub mod plane;
pub mod quantize;
pub mod runner;
pub mod simd;
pub mod split;
pub mod stem;
pub mod verify;

use crate::error::{ensure, rejected, Context, Result};
use base64::Engine as _;
use protobuf::Message as _;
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
    /// ([`quantize`]); empty when the exporter had no calibration data.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ranges: Vec<Range>,
    /// The layers ([`quantize::layer_of`]) the int8 trunk keeps in float, chosen by the exporter from
    /// measured agreement with float; `None` for graphs exported before it measured
    /// ([`quantize::DEFAULT_FLOAT`] applies).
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

/// Which native kernels a [`NativePlan`] uses where there is a choice (the engine decides from the
/// CPU, `tuning.json` and [`crate::engine::KernelOverrides`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PlanChoice {
    /// The encoder blocks after the stem as native Winograd convolutions (else ORT runs them).
    pub use_chain: bool,
    /// The decoder natively too (needs `use_chain`).
    pub use_decoder: bool,
    /// The 3D head's algorithm; `None`: [`head::HeadAlgo::default_for`] the ISA.
    pub head: Option<head::HeadAlgo>,
}

/// Everything needed to run one graph with the native kernels: the kernels with their weights, and the
/// ONNX model of the part in between for ORT.
pub struct NativePlan {
    pub stem: Option<stem::Stem>,
    pub next: Option<encoder::Conv3x3>,
    /// The encoder convolutions after the stem, as Winograd convolutions, when the plan runs them.
    pub chain: Option<chain::Chain>,
    /// The decoder after the chain, when the plan runs it (then there is no trunk).
    pub decoder: Option<decoder::Decoder>,
    pub head: head::Head,
    /// Coarse heads fused into the output, coarsest first ([`NativeSpec::fused`]).
    pub fused: Vec<fusion::FusedHead>,
    /// The ORT part: from the native kernels' outputs (or the occupancy input) to the heads' inputs
    /// (its outputs); `None` when the chain produces every head's input itself.
    pub trunk: Option<Vec<u8>>,
    /// Where each head's input comes from: the head's, then each fused head's.
    pub head_inputs: Vec<HeadInput>,
    /// The trunk's inputs, in the order it declares them.
    pub trunk_inputs: Vec<TrunkInput>,
    pub isa: simd::Isa,
    /// Whether `trunk` has been rewritten to int8 ([`quantize::int8_trunk`]).
    pub int8: bool,
    /// The layers the int8 trunk kept in float.
    pub int8_float: Vec<String>,
}

/// Where one head's input `[N, Z, X, Y]` comes from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum HeadInput {
    /// A tensor the [`chain`] produces, by name.
    Chain(String),
    /// Output `k` of the trunk (of the [`decoder`] when it runs the trunk).
    Trunk(usize),
}

/// Which tensor feeds one input of the trunk.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TrunkInput {
    /// The occupancy grid, as the whole graph takes it.
    Occupancy(String),
    /// The stem's output, `[N, C, X, Y]`.
    Stem(String),
    /// `Encoder_block1`'s output, `[N, C, X, Y]`.
    Next(String),
    /// Its max-pool, `[N, C, X/2, Y/2]`.
    Pooled(String),
    /// A tensor the [`chain`] produces, `[N, C, X', Y']`.
    Chain(chain::Tensor),
}

impl TrunkInput {
    pub fn name(&self) -> &str {
        match self {
            TrunkInput::Occupancy(n)
            | TrunkInput::Stem(n)
            | TrunkInput::Next(n)
            | TrunkInput::Pooled(n) => n,
            TrunkInput::Chain(t) => &t.name,
        }
    }
}

impl NativePlan {
    /// The kernels this plan runs natively, in execution order.
    pub fn kernel_names(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        if self.stem.is_some() {
            v.push("stem");
        }
        if self.next.is_some() {
            v.push("encoder");
        }
        if self.chain.is_some() {
            v.push("winograd-encoder");
        }
        if self.decoder.is_some() {
            v.push("decoder");
        }
        if self.int8 {
            v.push("int8-trunk");
        }
        if !self.fused.is_empty() {
            v.push("fused-heads");
        }
        v.push("head");
        v
    }

    /// Builds the plan for a graph whose input grid is `grid` ([X, Y, Z]) and whose head produces
    /// `out` ([X, Y, Z] at the graph's scale). With `use_chain`, the encoder blocks after the first run
    /// natively too ([`chain`]; not on portable CPUs, where ORT's kernels are faster).
    pub fn new(
        model_bytes: &[u8],
        spec: &NativeSpec,
        grid: [usize; 3],
        out: [usize; 3],
        isa: simd::Isa,
        choice: PlanChoice,
    ) -> Result<NativePlan> {
        let PlanChoice {
            use_chain,
            use_decoder,
            head: head_algo,
        } = choice;
        let model = onnx_protobuf::ModelProto::parse_from_bytes(model_bytes)
            .context("the graph is not a valid ONNX protobuf")?;
        let graph = model
            .graph
            .as_ref()
            .ok_or_else(|| rejected!("the ONNX model holds no graph"))?;
        verify::against_graph(graph, spec)?;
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
        let head = match head_algo {
            Some(a) => head.with_algo(a),
            None => head,
        };
        let mut fused = Vec::with_capacity(spec.fused.len());
        for (i, f) in spec.fused.iter().enumerate() {
            let r = f.factor;
            ensure!(
                r >= 2 && out.iter().all(|&d| d % r == 0) && f.weight.is_finite(),
                rejected!("lmsc.native fused head {i}: factor {r} and weight {} do not fit a {out:?} output",
                f.weight));
            ensure!(
                i == 0
                    || (spec.fused[i - 1].factor > r && spec.fused[i - 1].factor.is_multiple_of(r)),
                rejected!(
                    "lmsc.native fused heads must come coarsest first, each a multiple of the next"
                )
            );
            let fh = &f.head;
            let what = |part: &str| format!("fused.{i}.{part}");
            let blobs = |blobs: &[Blob], part: &str| -> Result<Vec<ConvWeights>> {
                blobs
                    .iter()
                    .enumerate()
                    .map(|(k, b)| b.decode(&what(&format!("{part}.{k}"))))
                    .collect()
            };
            fused.push(fusion::FusedHead {
                head: head::Head::new(
                    [out[2] / r, out[0] / r, out[1] / r],
                    &fh.conv0.decode(&what("conv0"))?,
                    &blobs(&fh.conv1, "conv1")?,
                    &blobs(&fh.conv2, "conv2")?,
                    &fh.conv_classes.decode(&what("conv_classes"))?,
                    &fh.dilations,
                    isa,
                )
                .map(|h| match head_algo {
                    Some(a) => h.with_algo(a),
                    None => h,
                })?,
                factor: r,
                weight: f.weight,
            });
        }
        let stem = spec
            .stem
            .as_ref()
            .map(|s| stem::Stem::new(&s.conv.decode("stem.conv")?, grid[2], isa))
            .transpose()?;
        // With the chain, everything after the stem up to the decoder runs as Winograd convolutions,
        // `Encoder_block1`'s second one included (only near occupied columns, like `encoder`).
        let chain = match (&stem, spec.stem.as_ref()) {
            (Some(st), Some(s)) if use_chain && !isa.is_portable() => chain::Chain::find(
                graph,
                &s.output,
                [st.channels(), grid[0], grid[1]],
                Some(&st.constant()),
                isa,
            )
            .context("cannot set up the Winograd encoder")?,
            _ => None,
        };
        let next_spec = spec.stem.as_ref().and_then(|s| s.next.as_ref());
        let next = match (&stem, next_spec, &chain) {
            (Some(stem), Some(n), None) => Some(encoder::Conv3x3::new(
                &n.conv.decode("stem.next.conv")?,
                &stem.constant(),
                isa,
            )?),
            _ => None,
        };

        // Cut the graph where the native kernels hand over.
        let plane =
            |c: usize, div: usize| [None, Some(c), Some(grid[0] / div), Some(grid[1] / div)];
        let mut starts: Vec<(TrunkInput, [Option<usize>; 4])> = Vec::new();
        match (spec.stem.as_ref(), &stem, next_spec, &next) {
            (Some(_), Some(_), Some(n), Some(conv)) => {
                starts.push((
                    TrunkInput::Next(n.output.clone()),
                    plane(conv.channels(), 1),
                ));
                starts.push((
                    TrunkInput::Pooled(n.pooled.clone()),
                    plane(conv.channels(), 2),
                ));
            }
            (Some(s), Some(st), _, _) => {
                starts.push((TrunkInput::Stem(s.output.clone()), plane(st.channels(), 1)))
            }
            _ => {}
        }
        let chain_tensors = chain.as_ref().map(|c| c.tensors()).unwrap_or_default();
        let chain_dims: Vec<[Option<usize>; 4]> = chain_tensors
            .iter()
            .map(|t| [None, Some(t.channels), Some(t.dims[0]), Some(t.dims[1])])
            .collect();
        let mut cut: Vec<(&str, &[Option<usize>])> =
            starts.iter().map(|(t, d)| (t.name(), &d[..])).collect();
        cut.extend(
            chain_tensors
                .iter()
                .zip(&chain_dims)
                .map(|(t, d)| (t.name.as_str(), &d[..])),
        );
        // Each head's input: a chain tensor, or the next output of the trunk.
        let mut stops: Vec<&str> = Vec::new();
        let head_inputs: Vec<HeadInput> = std::iter::once(&h.input)
            .chain(spec.fused.iter().map(|f| &f.head.input))
            .map(|name| {
                if chain_tensors.iter().any(|t| &t.name == name) {
                    HeadInput::Chain(name.clone())
                } else {
                    stops.push(name);
                    HeadInput::Trunk(stops.len() - 1)
                }
            })
            .collect();
        let (mut trunk, mut used) = if stops.is_empty() {
            (None, Vec::new())
        } else {
            let (t, u) = split::subgraph(model_bytes, &cut, &stops)?;
            (Some(t), u)
        };
        // What is left after the chain is the decoder: natively too, when its nodes allow.
        let decoder = match (&chain, &trunk) {
            (Some(c), Some(t)) if use_decoder => {
                decoder::Decoder::from_trunk(t, &chain_tensors, c, isa)
                    .context("cannot set up the native decoder")?
            }
            _ => None,
        };
        if let Some(d) = &decoder {
            trunk = None;
            used = d.reads().to_vec();
        }
        let mut read: std::collections::HashSet<String> = used.iter().cloned().collect();
        for input in &head_inputs {
            if let HeadInput::Chain(name) = input {
                read.insert(name.clone());
            }
        }
        let chain = chain.and_then(|c| c.keep(&read));
        let trunk_inputs = if decoder.is_some() {
            Vec::new()
        } else if trunk.is_some() && starts.is_empty() {
            vec![TrunkInput::Occupancy(
                crate::contract::INPUT_NAME.to_string(),
            )]
        } else {
            used.iter()
                .filter_map(|u| {
                    starts
                        .iter()
                        .find(|(t, _)| t.name() == u)
                        .map(|(t, _)| t.clone())
                        .or_else(|| {
                            chain_tensors
                                .iter()
                                .find(|t| &t.name == u)
                                .map(|t| TrunkInput::Chain(t.clone()))
                        })
                })
                .collect()
        };
        Ok(NativePlan {
            stem,
            next,
            chain,
            decoder,
            head_inputs,
            head,
            fused,
            trunk,
            trunk_inputs,
            isa,
            int8: false,
            int8_float: Vec::new(),
        })
    }
}

/// Dense references the kernels' tests compare against.
#[cfg(test)]
pub(crate) mod reference {
    use super::ConvWeights;

    /// `relu(conv2d(input))`, 3x3, zero padding 1, on a channel-major `[cin][nx][ny]` map, in f64.
    pub fn conv2d_relu(input: &[f32], w: &ConvWeights, [cin, nx, ny]: [usize; 3]) -> Vec<f32> {
        let cout = w.shape[0];
        let mut out = vec![0.0; cout * nx * ny];
        for o in 0..cout {
            for x in 0..nx {
                for y in 0..ny {
                    let mut s = w.bias[o] as f64;
                    for i in 0..cin {
                        for kx in 0..3 {
                            for ky in 0..3 {
                                let (ix, iy) = (x + kx, y + ky);
                                if ix < 1 || iy < 1 || ix > nx || iy > ny {
                                    continue;
                                }
                                let v = input[(i * nx + ix - 1) * ny + iy - 1] as f64;
                                s += v * w.weight[((o * cin + i) * 3 + kx) * 3 + ky] as f64;
                            }
                        }
                    }
                    out[(o * nx + x) * ny + y] = s.max(0.0) as f32;
                }
            }
        }
        out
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
