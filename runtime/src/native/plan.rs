//! The plan that runs one graph with the native kernels: which kernels, with which weights (from the
//! graph's own initializers, checked against `lmsc.native`), and the ONNX model of the part ORT runs.

use super::spec::{Blob, ConvWeights, NativeSpec};
use super::{chain, decoder, encoder, fusion, head, simd, split, stem, verify};
use crate::error::{ensure, rejected, Context, Result};
use protobuf::Message as _;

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
    /// Whether `trunk` has been rewritten to int8 ([`super::quantize::int8_trunk`]).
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
