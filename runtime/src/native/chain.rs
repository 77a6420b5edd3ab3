//! The run of plain 3x3 convolutions (+ ReLU, + 2x2 max-pool) after the native encoder:
//! `Encoder_block2..4` and `conv_out_scale_1_8`, ~0.94 GMAC of the 1:8 graph. It is found in the
//! graph by its ops and its weights are read from the graph's own initializers, so there is no second
//! copy to keep in step. Each convolution runs as Winograd F(2x2, 3x3) ([`conv2d`](super::conv2d)).
//!
//! The chain hands ONNX Runtime (or the head) only the tensors they read: at 1:8 it ends at the
//! head's input and ORT runs nothing; at finer scales the decoder starts from its skip tensors.

use super::conv2d::{Conv2d, Outputs};
use super::plane::Plane;
use super::quantize::floats;
use super::simd::Isa;
use super::ConvWeights;
use crate::error::{bail, ensure, rejected, Context, Result};
use onnx_protobuf::{GraphProto, NodeProto, TensorProto};
use std::collections::{HashMap, HashSet};

/// What one convolution reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Input {
    /// The chain's input plane (the encoder's pooled output).
    Start,
    /// The full-resolution output of step `s`.
    Full(usize),
    /// The max-pool of step `s`'s output.
    Pooled(usize),
}

struct Step {
    conv: Conv2d,
    input: Input,
    /// The graph tensor of its output (after the fused ReLU, when there is one), and of its pool.
    full_name: String,
    pooled_name: Option<String>,
    /// The map it reads, `[X, Y]`.
    dims: [usize; 2],
    /// Whether the run writes each output (something reads it).
    write_full: bool,
    write_pooled: bool,
    /// Computes only the tiles near occupied columns (the first step, over the stem's output).
    masked: bool,
}

/// The chain's convolutions, ready to run.
pub struct Chain {
    steps: Vec<Step>,
    /// Real channels and `[X, Y]` of the input.
    input: (usize, [usize; 2]),
}

/// One tensor the chain produces: its graph name, real channel count and `[X, Y]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tensor {
    pub name: String,
    pub channels: usize,
    pub dims: [usize; 2],
}

/// The planes one run of a [`Chain`] writes, allocated once per session.
pub struct Buffers {
    full: Vec<Option<Plane>>,
    pooled: Vec<Option<Plane>>,
}

impl Chain {
    /// Walks the graph from tensor `start` (`[C, X, Y]`, the stem's output) along 3x3 convolutions
    /// and 2x2 max-pools while each tensor has exactly one such consumer; `None` when the first op is
    /// neither or the stem's plane does not fill the kernels' vectors. `constant` is the start's value
    /// away from occupied columns: the first convolution then computes only the tiles near them. Every
    /// output is marked unread until [`Chain::keep`] says what is read.
    pub fn find(
        graph: &GraphProto,
        start: &str,
        [c0, nx0, ny0]: [usize; 3],
        constant: Option<&[f32]>,
        isa: Isa,
    ) -> Result<Option<Chain>> {
        if super::conv2d::padded(c0, super::conv2d::lanes(isa)) != c0 {
            return Ok(None);
        }
        let mut consumers: HashMap<&str, Vec<&NodeProto>> = HashMap::new();
        for n in &graph.node {
            for i in &n.input {
                consumers.entry(i.as_str()).or_default().push(n);
            }
        }
        let inits: HashMap<&str, &TensorProto> = graph
            .initializer
            .iter()
            .map(|t| (t.name.as_str(), t))
            .collect();
        let mut steps: Vec<Step> = Vec::new();
        let (mut cur, mut c, mut nx, mut ny) = (start.to_string(), c0, nx0, ny0);
        let mut at = Input::Start;
        loop {
            let next: Vec<&NodeProto> = consumers
                .get(cur.as_str())
                .map(|v| {
                    v.iter()
                        .copied()
                        .filter(|n| conv3x3(n, &inits, c).is_some() || max_pool2(n))
                        .collect()
                })
                .unwrap_or_default();
            let [n] = next[..] else { break };
            if nx % 2 != 0 || ny % 2 != 0 {
                break;
            }
            if n.op_type == "MaxPool" {
                let Input::Full(s) = at else { break };
                steps[s].pooled_name = Some(n.output[0].clone());
                (nx, ny) = (nx / 2, ny / 2);
                cur = n.output[0].clone();
                at = Input::Pooled(s);
                continue;
            }
            let Some(w) = conv3x3(n, &inits, c) else {
                break;
            };
            let w =
                w.with_context(|| format!("cannot read the weights of Conv node {:?}", n.name))?;
            let out = &n.output[0];
            let relu = match consumers.get(out.as_str()).map(|v| &v[..]) {
                Some([r]) if r.op_type == "Relu" && r.output.len() == 1 => {
                    Some(r.output[0].clone())
                }
                _ => None,
            };
            let mut conv = Conv2d::new(&w, relu.is_some(), isa)?;
            let masked = steps.is_empty() && constant.is_some();
            if let (true, Some(k)) = (masked, constant) {
                conv = conv.with_input_constant(k)?;
            }
            c = conv.channels();
            steps.push(Step {
                masked,
                conv,
                input: at,
                full_name: relu.unwrap_or_else(|| out.clone()),
                pooled_name: None,
                dims: [nx, ny],
                write_full: false,
                write_pooled: false,
            });
            at = Input::Full(steps.len() - 1);
            cur = steps[steps.len() - 1].full_name.clone();
        }
        if steps.is_empty() {
            return Ok(None);
        }
        Ok(Some(Chain {
            steps,
            input: (c0, [nx0, ny0]),
        }))
    }

    /// Every tensor the chain can produce, in order.
    pub fn tensors(&self) -> Vec<Tensor> {
        let mut v = Vec::new();
        for s in &self.steps {
            let channels = s.conv.channels();
            v.push(Tensor {
                name: s.full_name.clone(),
                channels,
                dims: s.dims,
            });
            if let Some(p) = &s.pooled_name {
                v.push(Tensor {
                    name: p.clone(),
                    channels,
                    dims: [s.dims[0] / 2, s.dims[1] / 2],
                });
            }
        }
        v
    }

    /// Keeps only what producing the `read` tensors needs: drops the steps after the last one read
    /// and writes only the outputs something reads. `None` when nothing is read.
    pub fn keep(mut self, read: &HashSet<String>) -> Option<Chain> {
        let reads = |s: &Step| {
            read.contains(&s.full_name) || s.pooled_name.as_ref().is_some_and(|p| read.contains(p))
        };
        let last = self.steps.iter().rposition(reads)?;
        self.steps.truncate(last + 1);
        let inputs: Vec<Input> = self.steps.iter().map(|s| s.input).collect();
        for (i, s) in self.steps.iter_mut().enumerate() {
            s.write_full = read.contains(&s.full_name) || inputs.contains(&Input::Full(i));
            s.write_pooled = s.pooled_name.as_ref().is_some_and(|p| read.contains(p))
                || inputs.contains(&Input::Pooled(i));
        }
        Some(self)
    }

    /// Real channels and `[X, Y]` of the input.
    pub fn input_shape(&self) -> (usize, [usize; 2]) {
        self.input
    }

    /// The planes a run writes; an error when memory cannot be had.
    pub fn buffers(&self) -> Result<Buffers> {
        let plane = |s: &Step, pooled: bool| {
            let div = if pooled { 2 } else { 1 };
            Plane::zeros(s.conv.padded_channels(), s.dims[0] / div, s.dims[1] / div)
        };
        Ok(Buffers {
            full: self
                .steps
                .iter()
                .map(|s| s.write_full.then(|| plane(s, false)).transpose())
                .collect::<Result<_>>()?,
            pooled: self
                .steps
                .iter()
                .map(|s| s.write_pooled.then(|| plane(s, true)).transpose())
                .collect::<Result<_>>()?,
        })
    }

    /// Runs every step on `input` (the stem's plane; `occupied` its `[X * Y]` column flags), on the
    /// current rayon pool.
    pub fn run(&self, input: &Plane, occupied: &[u8], bufs: &mut Buffers) -> Result<()> {
        let (c0, [nx, ny]) = self.input;
        ensure!(
            bufs.full.len() == self.steps.len() && bufs.pooled.len() == self.steps.len(),
            rejected!("chain buffers made for another chain")
        );
        ensure!(
            input.dims() == [c0, nx, ny] && occupied.len() == nx * ny,
            rejected!(
                "chain: input plane {:?} with {} column flags, expected [{c0}, {nx}, {ny}]",
                input.dims(),
                occupied.len()
            )
        );
        let start = input;
        for (i, s) in self.steps.iter().enumerate() {
            let (full_done, full_rest) = bufs.full.split_at_mut(i);
            let (pooled_done, pooled_rest) = bufs.pooled.split_at_mut(i);
            let input = match s.input {
                Input::Start => Some(start),
                Input::Full(p) => full_done[p].as_ref(),
                Input::Pooled(p) => pooled_done[p].as_ref(),
            }
            .ok_or_else(|| rejected!("chain buffers lack a step's input"))?;
            let out = Outputs {
                full: full_rest[0].as_mut(),
                pooled: pooled_rest[0].as_mut(),
            };
            if s.masked {
                let [_, sx, sy] = input.dims();
                let active = super::conv2d::active_tiles(occupied, sx, sy);
                s.conv.run_masked(input, &active, out)?;
            } else {
                s.conv.run(input, out)?;
            }
        }
        Ok(())
    }

    /// Copies tensor `name` out of the last run, channel-major `[C][X][Y]`.
    pub fn export(&self, bufs: &Buffers, name: &str, out: &mut [f32]) -> Result<()> {
        for (i, s) in self.steps.iter().enumerate() {
            let plane = if s.full_name == name {
                bufs.full[i].as_ref()
            } else if s.pooled_name.as_deref() == Some(name) {
                bufs.pooled[i].as_ref()
            } else {
                continue;
            };
            let plane = plane.ok_or_else(|| rejected!("the chain did not keep {name:?}"))?;
            let [_, nx, ny] = plane.dims();
            let c = s.conv.channels();
            ensure!(
                out.len() == c * nx * ny,
                rejected!(
                    "{name:?}: a buffer of {} floats for [{c}, {nx}, {ny}]",
                    out.len()
                )
            );
            plane.channels_to_channel_major(c, out)?;
            return Ok(());
        }
        bail!(rejected!("the chain does not produce {name:?}"))
    }

    /// The step and whether it is the pool, for tensor `name`.
    fn find_tensor(&self, name: &str) -> Option<(usize, bool)> {
        self.steps.iter().enumerate().find_map(|(i, s)| {
            if s.full_name == name {
                Some((i, false))
            } else if s.pooled_name.as_deref() == Some(name) {
                Some((i, true))
            } else {
                None
            }
        })
    }

    /// The plane holding tensor `name` after a run, when the chain keeps it.
    pub fn plane<'a>(&self, bufs: &'a Buffers, name: &str) -> Option<&'a Plane> {
        let (i, pooled) = self.find_tensor(name)?;
        if pooled {
            bufs.pooled.get(i)?.as_ref()
        } else {
            bufs.full.get(i)?.as_ref()
        }
    }

    /// Real channels of tensor `name`.
    pub fn channels_of(&self, name: &str) -> Option<usize> {
        self.find_tensor(name)
            .map(|(i, _)| self.steps[i].conv.channels())
    }

    /// Channels the plane of tensor `name` holds.
    pub fn padded_channels(&self, name: &str) -> Option<usize> {
        self.find_tensor(name)
            .map(|(i, _)| self.steps[i].conv.padded_channels())
    }

    /// Convolution count, for reports.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }
}

/// The weights of `n` if it is a 3x3, stride-1, padding-1, ungrouped `Conv` over `c` channels whose
/// weight (and bias) are initializers.
pub(super) fn conv3x3(
    n: &NodeProto,
    inits: &HashMap<&str, &TensorProto>,
    c: usize,
) -> Option<Result<ConvWeights>> {
    if n.op_type != "Conv" || n.output.len() != 1 || n.input.len() < 2 {
        return None;
    }
    let attrs_ok = n.attribute.iter().all(|a| match a.name.as_str() {
        "kernel_shape" => a.ints == [3, 3],
        "pads" => a.ints == [1, 1, 1, 1],
        "strides" | "dilations" => a.ints == [1, 1],
        "group" => a.i == 1,
        "auto_pad" => a.s.is_empty() || a.s == b"NOTSET",
        _ => false,
    });
    if !attrs_ok || !n.attribute.iter().any(|a| a.name == "pads") {
        return None;
    }
    let w = inits.get(n.input[1].as_str())?;
    let cout = *w.dims.first()? as usize;
    if w.dims != [cout as i64, c as i64, 3, 3] {
        return None;
    }
    let b = match n.input.get(2).filter(|s| !s.is_empty()) {
        Some(name) => {
            let b = inits.get(name.as_str())?;
            if b.dims != [cout as i64] {
                return None;
            }
            Some(*b)
        }
        None => None,
    };
    Some((|| {
        let weight = floats(w)?;
        let bias = match b {
            Some(b) => floats(b)?,
            None => vec![0.0; cout],
        };
        ensure!(
            weight.len() == cout * c * 9 && bias.len() == cout,
            rejected!("initializer sizes do not match their dims")
        );
        ensure!(
            weight.iter().chain(&bias).all(|x| x.is_finite()),
            rejected!("a weight is not finite")
        );
        Ok(ConvWeights {
            shape: vec![cout, c, 3, 3],
            weight,
            bias,
        })
    })())
}

/// Whether `n` is a 2x2, stride-2, unpadded `MaxPool` with one output.
fn max_pool2(n: &NodeProto) -> bool {
    n.op_type == "MaxPool"
        && n.output.iter().filter(|o| !o.is_empty()).count() == 1
        && n.attribute.iter().any(|a| a.name == "kernel_shape")
        && n.attribute.iter().all(|a| match a.name.as_str() {
            "kernel_shape" | "strides" => a.ints == [2, 2],
            "pads" => a.ints.iter().all(|&p| p == 0),
            "dilations" => a.ints.iter().all(|&d| d == 1),
            "ceil_mode" | "storage_order" => a.i == 0,
            "auto_pad" => a.s.is_empty() || a.s == b"NOTSET",
            _ => false,
        })
}
