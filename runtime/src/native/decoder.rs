//! The 2D decoder natively: the part between the [`chain`]'s outputs and the head's
//! input, when every node of it is a 3x3 `Conv` (+ `Relu`), a `ConvTranspose` or a channel `Concat`
//! (LMSCNet's are). It is read from the ORT part cut out of the graph, in its node order, weights from
//! its initializers; with it the native path hands ONNX Runtime nothing at any scale.

use super::chain::{self, Chain};
use super::conv2d::{padded, Conv2d, Outputs};
use super::deconv::Deconv;
use super::plane::Plane;
use super::quantize::floats;
use super::simd::Isa;
use crate::error::{ensure, rejected, Context, Result};
use onnx_protobuf::{ModelProto, NodeProto, TensorProto};
use protobuf::Message as _;
use std::collections::HashMap;

/// Where a node's input lives.
#[derive(Clone, Debug)]
enum Src {
    /// A chain tensor, by name.
    Chain(String),
    /// The output of an earlier decoder node.
    Local(usize),
}

enum Op {
    Conv(Conv2d),
    Deconv(Deconv),
    Concat,
}

struct Node {
    op: Op,
    inputs: Vec<Src>,
    /// Real channels and `[X, Y]` of the output.
    channels: usize,
    dims: [usize; 2],
    /// Channels of the output plane (padded).
    padded: usize,
}

pub struct Decoder {
    nodes: Vec<Node>,
    /// The node behind each of the trunk's outputs, in its order (the heads' inputs).
    outputs: Vec<usize>,
    /// The chain tensors it reads (what the chain must keep).
    reads: Vec<String>,
}

/// One plane per node, allocated once per session.
pub struct Buffers {
    planes: Vec<Plane>,
}

/// What is known of a tensor while reading the graph: where it is, its real channels, `[X, Y]`, and
/// the channels its plane holds.
#[derive(Clone)]
struct Known {
    src: Src,
    channels: usize,
    dims: [usize; 2],
    padded: usize,
}

impl Decoder {
    /// The decoder of the ORT part `trunk` (an ONNX model whose inputs are chain tensors and whose
    /// output is the head's input), or `None` when a node is not one the kernels run.
    pub fn from_trunk(
        trunk: &[u8],
        chain_tensors: &[chain::Tensor],
        chain: &Chain,
        isa: Isa,
    ) -> Result<Option<Decoder>> {
        let model = ModelProto::parse_from_bytes(trunk).context("the ORT part is not ONNX")?;
        let graph = model
            .graph
            .as_ref()
            .ok_or_else(|| rejected!("the ORT part holds no graph"))?;
        let inits: HashMap<&str, &TensorProto> = graph
            .initializer
            .iter()
            .map(|t| (t.name.as_str(), t))
            .collect();
        let mut consumers: HashMap<&str, usize> = HashMap::new();
        for n in &graph.node {
            for i in &n.input {
                *consumers.entry(i.as_str()).or_default() += 1;
            }
        }
        let mut known: HashMap<String, Known> = HashMap::new();
        for t in chain_tensors {
            let Some(padded) = chain.padded_channels(&t.name) else {
                continue;
            };
            known.insert(
                t.name.clone(),
                Known {
                    src: Src::Chain(t.name.clone()),
                    channels: t.channels,
                    dims: t.dims,
                    padded,
                },
            );
        }
        let outputs: Vec<String> = graph.output.iter().map(|o| o.name.clone()).collect();
        ensure!(!outputs.is_empty(), rejected!("the ORT part has no output"));
        let mut nodes: Vec<Node> = Vec::new();
        // Outputs of the Relus fused into the Conv before them.
        let mut fused: Vec<&str> = Vec::new();
        for n in &graph.node {
            if n.op_type == "Relu"
                && n.output
                    .first()
                    .is_some_and(|o| fused.contains(&o.as_str()))
            {
                continue;
            }
            let input =
                |i: usize| -> Option<Known> { known.get(n.input.get(i)?.as_str()).cloned() };
            let (node, out_name) = match n.op_type.as_str() {
                "Conv" => {
                    let Some(x) = input(0) else { return Ok(None) };
                    if x.dims[0] % 2 != 0 || x.dims[1] % 2 != 0 {
                        return Ok(None);
                    }
                    let Some(w) = chain::conv3x3(n, &inits, x.channels) else {
                        return Ok(None);
                    };
                    let w = w.with_context(|| format!("cannot read Conv node {:?}", n.name))?;
                    // A Relu that is the conv output's only reader is fused.
                    let relu = graph.node.iter().find(|r| {
                        r.op_type == "Relu"
                            && r.output.len() == 1
                            && r.input.first() == n.output.first()
                            && consumers.get(n.output[0].as_str()) == Some(&1)
                    });
                    let conv = Conv2d::new(&w, relu.is_some(), isa)?;
                    if conv.padded_inputs() != x.padded {
                        return Ok(None);
                    }
                    let out = match relu {
                        Some(r) => {
                            fused.push(r.output[0].as_str());
                            r.output[0].clone()
                        }
                        None => n.output[0].clone(),
                    };
                    let (channels, padded) = (conv.channels(), conv.padded_channels());
                    (
                        Node {
                            op: Op::Conv(conv),
                            inputs: vec![x.src],
                            channels,
                            dims: x.dims,
                            padded,
                        },
                        out,
                    )
                }
                "ConvTranspose" => {
                    let Some(x) = input(0) else { return Ok(None) };
                    let Some(d) = deconv(n, &inits, x.channels, isa)? else {
                        return Ok(None);
                    };
                    let dims = [d.out_len(x.dims[0])?, d.out_len(x.dims[1])?];
                    (
                        Node {
                            channels: d.channels(),
                            padded: d.padded_channels(),
                            op: Op::Deconv(d),
                            inputs: vec![x.src],
                            dims,
                        },
                        n.output[0].clone(),
                    )
                }
                "Concat" => {
                    let axis = n.attribute.iter().find(|a| a.name == "axis").map(|a| a.i);
                    if axis != Some(1) {
                        return Ok(None);
                    }
                    let mut xs = Vec::new();
                    for i in 0..n.input.len() {
                        let Some(x) = input(i) else { return Ok(None) };
                        xs.push(x);
                    }
                    let Some(first) = xs.first() else {
                        return Ok(None);
                    };
                    let dims = first.dims;
                    if xs.iter().any(|x| x.dims != dims) {
                        return Ok(None);
                    }
                    let channels: usize = xs.iter().map(|x| x.channels).sum();
                    (
                        Node {
                            op: Op::Concat,
                            inputs: xs.into_iter().map(|x| x.src).collect(),
                            channels,
                            dims,
                            padded: padded(channels, super::conv2d::lanes(isa)),
                        },
                        n.output[0].clone(),
                    )
                }
                _ => return Ok(None),
            };
            known.insert(
                out_name,
                Known {
                    src: Src::Local(nodes.len()),
                    channels: node.channels,
                    dims: node.dims,
                    padded: node.padded,
                },
            );
            nodes.push(node);
        }
        // Every head reads a decoder node.
        let mut out_nodes = Vec::with_capacity(outputs.len());
        for o in &outputs {
            match known.get(o).map(|k| &k.src) {
                Some(Src::Local(i)) => out_nodes.push(*i),
                _ => return Ok(None),
            }
        }
        let mut reads: Vec<String> = Vec::new();
        for n in &nodes {
            for s in &n.inputs {
                if let Src::Chain(name) = s {
                    if !reads.contains(name) {
                        reads.push(name.clone());
                    }
                }
            }
        }
        Ok(Some(Decoder {
            nodes,
            outputs: out_nodes,
            reads,
        }))
    }

    /// The chain tensors it reads.
    pub fn reads(&self) -> &[String] {
        &self.reads
    }

    /// The planes a run writes; an error when memory cannot be had.
    pub fn buffers(&self) -> Result<Buffers> {
        Ok(Buffers {
            planes: self
                .nodes
                .iter()
                .map(|n| Plane::zeros(n.padded, n.dims[0], n.dims[1]))
                .collect::<Result<_>>()?,
        })
    }

    /// How many outputs [`Decoder::run`] fills (the trunk's outputs).
    pub fn outputs(&self) -> usize {
        self.outputs.len()
    }

    /// Runs every node on the chain's last run, on the current rayon pool, and copies each head's
    /// input out channel-major (`[C][X][Y]`), in the trunk's output order.
    pub fn run(
        &self,
        chain: &Chain,
        chain_bufs: &chain::Buffers,
        bufs: &mut Buffers,
        heads_in: &mut [&mut [f32]],
    ) -> Result<()> {
        ensure!(
            heads_in.len() == self.outputs.len(),
            rejected!(
                "the decoder has {} outputs, {} buffers were given",
                self.outputs.len(),
                heads_in.len()
            )
        );
        ensure!(
            bufs.planes.len() == self.nodes.len(),
            rejected!("decoder buffers made for another decoder")
        );
        for (i, n) in self.nodes.iter().enumerate() {
            let (done, rest) = bufs.planes.split_at_mut(i);
            let out = &mut rest[0];
            let plane = |s: &Src| -> Result<&Plane> {
                match s {
                    Src::Chain(name) => chain
                        .plane(chain_bufs, name)
                        .ok_or_else(|| rejected!("the chain did not keep {name:?}")),
                    Src::Local(j) => done
                        .get(*j)
                        .ok_or_else(|| rejected!("decoder node reads a later one")),
                }
            };
            match &n.op {
                Op::Conv(c) => c.run(
                    plane(&n.inputs[0])?,
                    Outputs {
                        full: Some(out),
                        pooled: None,
                    },
                )?,
                Op::Deconv(d) => d.run(plane(&n.inputs[0])?, out)?,
                Op::Concat => {
                    let mut at = 0;
                    for s in &n.inputs {
                        let (p, k) = match s {
                            Src::Chain(name) => (
                                plane(s)?,
                                chain
                                    .channels_of(name)
                                    .ok_or_else(|| rejected!("unknown chain tensor {name:?}"))?,
                            ),
                            Src::Local(j) => (plane(s)?, self.nodes[*j].channels),
                        };
                        out.copy_channels(at, p, k)?;
                        at += k;
                    }
                }
            }
        }
        for (&i, head_in) in self.outputs.iter().zip(heads_in.iter_mut()) {
            let (node, p) = (&self.nodes[i], &bufs.planes[i]);
            ensure!(
                head_in.len() == node.channels * node.dims[0] * node.dims[1],
                rejected!("a head's input buffer does not match the decoder's output")
            );
            p.channels_to_channel_major(node.channels, head_in)?;
        }
        Ok(())
    }
}

/// The transposed convolution of `n`, when it is one the kernel runs.
fn deconv(
    n: &NodeProto,
    inits: &HashMap<&str, &TensorProto>,
    cin: usize,
    isa: Isa,
) -> Result<Option<Deconv>> {
    let (mut k, mut s, mut p) = (None, None, None);
    for a in &n.attribute {
        match a.name.as_str() {
            "kernel_shape" if a.ints.len() == 2 && a.ints[0] == a.ints[1] => k = Some(a.ints[0]),
            "strides" if a.ints.len() == 2 && a.ints[0] == a.ints[1] => s = Some(a.ints[0]),
            "pads" if a.ints.len() == 4 && a.ints.iter().all(|&x| x == a.ints[0]) => {
                p = Some(a.ints[0])
            }
            "dilations" if a.ints.iter().all(|&d| d == 1) => {}
            "group" if a.i == 1 => {}
            "output_padding" if a.ints.iter().all(|&d| d == 0) => {}
            "auto_pad" if a.s.is_empty() || a.s == b"NOTSET" => {}
            _ => return Ok(None),
        }
    }
    let (Some(w), Some(k)) = (n.input.get(1).and_then(|w| inits.get(w.as_str())), k) else {
        return Ok(None);
    };
    let (s, p) = (s.unwrap_or(1), p.unwrap_or(0));
    if k <= 0 || s <= 0 || p < 0 || w.dims.len() != 4 || w.dims[0] != cin as i64 {
        return Ok(None);
    }
    let Ok(cout) = usize::try_from(w.dims[1]) else {
        return Ok(None);
    };
    if w.dims[2] != k || w.dims[3] != k {
        return Ok(None);
    }
    let weight = floats(w)?;
    let bias = match n.input.get(2).filter(|b| !b.is_empty()) {
        Some(b) => match inits.get(b.as_str()) {
            Some(t) => floats(t)?,
            None => return Ok(None),
        },
        None if cout <= weight.len() => vec![0.0; cout],
        None => return Ok(None),
    };
    if weight.iter().chain(&bias).any(|x| !x.is_finite()) || bias.len() != cout {
        return Ok(None);
    }
    // A shape the kernel does not hold stays in ORT.
    match Deconv::new(
        &weight,
        &bias,
        [cin, cout, k as usize],
        s as usize,
        p as usize,
        isa,
    ) {
        Err(crate::Error::Unsupported(_)) => Ok(None),
        r => r.map(Some),
    }
}
