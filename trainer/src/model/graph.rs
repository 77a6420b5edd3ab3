//! A small dataflow IR: the one definition of the network that the tch forward, the ONNX exporter and
//! the parameter / FLOP counts all walk, so they cannot drift apart.
//!
//! Values are numbered by the node that produces them. Tensor layouts are given per op; the IR's input
//! is the float occupancy in SemanticKITTI file layout `[B, X, Y, Z]`.

use anyhow::{bail, ensure, Result};
use lmsc_runtime::grid::Scale;

/// Index of a node, and of the value it produces.
pub type ValueId = usize;

#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    /// The graph input: occupancy `[B, X, Y, Z]`, float 0/1.
    Input,
    /// `[B, X, Y, Z] -> [B, Z, X, Y]`: height slices become the channels of a bird's-eye image.
    HeightToChannels,
    /// 2D convolution over (x, y). Weight `[cout, cin, k, k]`.
    Conv2d {
        cin: usize,
        cout: usize,
        k: usize,
        pad: usize,
    },
    /// Weight `[cin, cout, k, k]` (PyTorch's transposed layout); output side `(in-1)*stride - 2*pad + k`.
    ConvTranspose2d {
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
    },
    /// Non-overlapping `k x k` max pooling.
    MaxPool2d {
        k: usize,
    },
    Relu,
    /// Concatenation along channels (dim 1) in input order.
    Concat,
    Add,
    /// `[B, C, X, Y] -> [B, 1, C, X, Y]`: the 2D channels become the height axis of a one-channel volume.
    ChannelsToHeight,
    /// 3D convolution over (z, x, y), stride 1. Weight `[cout, cin, k, k, k]`.
    Conv3d {
        cin: usize,
        cout: usize,
        k: usize,
        pad: usize,
        dilation: usize,
        bias: bool,
    },
    /// Per-channel batch norm over `[B, C, Z, X, Y]`.
    BatchNorm3d {
        c: usize,
    },
    /// `[B, K, Z, X, Y] -> [B, K, X, Y, Z]`: logits in file layout.
    VolumeToFileLayout,
    /// Log-softmax over the classes (dim 1) of file-layout logits `[B, K, X, Y, Z]`.
    LogSoftmax,
    /// Multiplication by a constant.
    Scale {
        by: f32,
    },
    /// `a + nearest_upsample(b)` on file-layout volumes: `b` is `[B, K, X/f, Y/f, Z/f]` and each of
    /// its values is added to the `f^3` voxels of `a` it covers.
    AddUpsampled {
        factor: usize,
    },
}

/// BatchNorm constants of the reference (PyTorch defaults).
pub const BN_EPS: f64 = 1e-5;
pub const BN_MOMENTUM: f64 = 0.1;

#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    /// `kaiming_uniform_` with a = 0: bound sqrt(6 / fan_in). LMSCNet's `weights_init` for Conv2d.
    KaimingRelu {
        fan_in: usize,
    },
    /// U(-bound, bound); PyTorch's default for conv weights and biases is bound 1/sqrt(fan_in).
    Uniform {
        bound: f64,
    },
    Zeros,
    Ones,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ParamSpec {
    /// Full state-dict key, e.g. `seg_head_1_1.bn1.0.running_mean`.
    pub name: String,
    pub shape: Vec<usize>,
    /// False for BatchNorm running statistics (buffers).
    pub trainable: bool,
    pub init: Init,
}

impl ParamSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

#[derive(Clone, Debug)]
pub struct Node {
    /// Module path in the reference state dict (`Encoder_block1.0`); parameters are `{name}.{param}`.
    pub name: String,
    pub op: Op,
    pub inputs: Vec<ValueId>,
}

impl Op {
    /// Parameters and buffers in state-dict order, with the reference initialization (lmscnet.md 2.5).
    pub fn params(&self, node: &str) -> Vec<ParamSpec> {
        let p = |n: &str, shape: Vec<usize>, trainable, init| ParamSpec {
            name: format!("{node}.{n}"),
            shape,
            trainable,
            init,
        };
        let default_bound = |fan_in: usize| 1.0 / (fan_in as f64).sqrt();
        match *self {
            Op::Conv2d { cin, cout, k, .. } => {
                let fan_in = cin * k * k;
                vec![
                    p(
                        "weight",
                        vec![cout, cin, k, k],
                        true,
                        Init::KaimingRelu { fan_in },
                    ),
                    p("bias", vec![cout], true, Init::Zeros),
                ]
            }
            Op::ConvTranspose2d { cin, cout, k, .. } => {
                // PyTorch computes fan_in from weight dim 1 (= cout) for transposed convs.
                let b = default_bound(cout * k * k);
                vec![
                    p(
                        "weight",
                        vec![cin, cout, k, k],
                        true,
                        Init::Uniform { bound: b },
                    ),
                    p("bias", vec![cout], true, Init::Uniform { bound: b }),
                ]
            }
            Op::Conv3d {
                cin, cout, k, bias, ..
            } => {
                let b = default_bound(cin * k * k * k);
                let mut v = vec![p(
                    "weight",
                    vec![cout, cin, k, k, k],
                    true,
                    Init::Uniform { bound: b },
                )];
                if bias {
                    v.push(p("bias", vec![cout], true, Init::Uniform { bound: b }));
                }
                v
            }
            Op::BatchNorm3d { c } => vec![
                p("weight", vec![c], true, Init::Ones),
                p("bias", vec![c], true, Init::Zeros),
                p("running_mean", vec![c], false, Init::Zeros),
                p("running_var", vec![c], false, Init::Ones),
            ],
            _ => vec![],
        }
    }

    /// Output shape from input shapes; errors name the mismatch so a bad grid fails at build time.
    pub fn out_shape(&self, ins: &[&[usize]]) -> Result<Vec<usize>> {
        let one = |n: usize| -> Result<&[usize]> {
            ensure!(
                ins.len() == 1 && ins[0].len() == n,
                "{self:?}: expected one rank-{n} input, got {ins:?}"
            );
            Ok(ins[0])
        };
        Ok(match *self {
            Op::Input => bail!("Input has no inputs"),
            Op::HeightToChannels => {
                let s = one(4)?;
                vec![s[0], s[3], s[1], s[2]]
            }
            Op::Conv2d { cin, cout, k, pad } => {
                let s = one(4)?;
                ensure!(s[1] == cin, "Conv2d expects {cin} channels, got {}", s[1]);
                vec![s[0], cout, s[2] + 2 * pad + 1 - k, s[3] + 2 * pad + 1 - k]
            }
            Op::ConvTranspose2d {
                cin,
                cout,
                k,
                stride,
                pad,
            } => {
                let s = one(4)?;
                ensure!(
                    s[1] == cin,
                    "ConvTranspose2d expects {cin} channels, got {}",
                    s[1]
                );
                let side = |n: usize| (n - 1) * stride + k - 2 * pad;
                vec![s[0], cout, side(s[2]), side(s[3])]
            }
            Op::MaxPool2d { k } => {
                let s = one(4)?;
                ensure!(
                    s[2] % k == 0 && s[3] % k == 0,
                    "MaxPool2d({k}) of {s:?} does not divide evenly"
                );
                vec![s[0], s[1], s[2] / k, s[3] / k]
            }
            Op::Relu => one(ins[0].len())?.to_vec(),
            Op::Concat => {
                ensure!(!ins.is_empty(), "Concat needs inputs");
                let mut out = ins[0].to_vec();
                for s in &ins[1..] {
                    ensure!(
                        s.len() == out.len() && s[2..] == out[2..] && s[0] == out[0],
                        "Concat of {ins:?}"
                    );
                    out[1] += s[1];
                }
                out
            }
            Op::Add => {
                ensure!(ins.len() == 2 && ins[0] == ins[1], "Add of {ins:?}");
                ins[0].to_vec()
            }
            Op::ChannelsToHeight => {
                let s = one(4)?;
                vec![s[0], 1, s[1], s[2], s[3]]
            }
            Op::Conv3d {
                cin,
                cout,
                k,
                pad,
                dilation,
                ..
            } => {
                let s = one(5)?;
                ensure!(s[1] == cin, "Conv3d expects {cin} channels, got {}", s[1]);
                let side = |n: usize| n + 2 * pad - dilation * (k - 1);
                vec![s[0], cout, side(s[2]), side(s[3]), side(s[4])]
            }
            Op::BatchNorm3d { c } => {
                let s = one(5)?;
                ensure!(s[1] == c, "BatchNorm3d expects {c} channels, got {}", s[1]);
                s.to_vec()
            }
            Op::VolumeToFileLayout => {
                let s = one(5)?;
                vec![s[0], s[1], s[3], s[4], s[2]]
            }
            Op::LogSoftmax | Op::Scale { .. } => one(5)?.to_vec(),
            Op::AddUpsampled { factor } => {
                ensure!(
                    ins.len() == 2 && ins[0].len() == 5 && ins[1].len() == 5,
                    "AddUpsampled of {ins:?}"
                );
                let (a, b) = (ins[0], ins[1]);
                ensure!(
                    factor >= 1 && a[..2] == b[..2] && (2..5).all(|d| b[d] * factor == a[d]),
                    "AddUpsampled({factor}): {b:?} does not upsample to {a:?}"
                );
                a.to_vec()
            }
        })
    }

    /// Multiply-accumulates per sample (convolutions only, as the paper's GFLOPs = 2 x MACs).
    pub fn macs(&self, out: &[usize]) -> u64 {
        let per_sample: usize = out[1..].iter().product();
        let m = match *self {
            Op::Conv2d { cin, k, .. } => per_sample * cin * k * k,
            Op::Conv3d { cin, k, .. } => per_sample * cin * k * k * k,
            // Each input pixel paints a k x k block per output channel: in_pixels * cin * cout * k^2.
            Op::ConvTranspose2d {
                cin,
                cout,
                k,
                stride,
                ..
            } => {
                let in_pixels = (out[2] / stride) * (out[3] / stride);
                in_pixels * cin * cout * k * k
            }
            _ => 0,
        };
        m as u64
    }
}

/// The network as a list of nodes in execution order, with one logits output per scale.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    pub nodes: Vec<Node>,
    pub outputs: Vec<(Scale, ValueId)>,
}

impl Graph {
    pub fn add(&mut self, name: impl Into<String>, op: Op, inputs: &[ValueId]) -> ValueId {
        self.nodes.push(Node {
            name: name.into(),
            op,
            inputs: inputs.to_vec(),
        });
        self.nodes.len() - 1
    }

    pub fn scales(&self) -> Vec<Scale> {
        self.outputs.iter().map(|(s, _)| *s).collect()
    }

    pub fn output(&self, scale: Scale) -> Result<ValueId> {
        match self.outputs.iter().find(|(s, _)| *s == scale) {
            Some((_, v)) => Ok(*v),
            None => bail!(
                "this network has no {scale} output (it has {:?})",
                self.scales()
            ),
        }
    }

    /// Which nodes the given outputs depend on: the early-exit subgraph.
    pub fn needed(&self, scales: &[Scale]) -> Result<Vec<bool>> {
        let mut need = vec![false; self.nodes.len()];
        let mut stack = scales
            .iter()
            .map(|s| self.output(*s))
            .collect::<Result<Vec<_>>>()?;
        while let Some(v) = stack.pop() {
            if !need[v] {
                need[v] = true;
                stack.extend(&self.nodes[v].inputs);
            }
        }
        Ok(need)
    }

    /// Parameters of the nodes the given outputs need, in execution order.
    pub fn params(&self, scales: &[Scale]) -> Result<Vec<ParamSpec>> {
        let need = self.needed(scales)?;
        Ok(self
            .nodes
            .iter()
            .zip(need)
            .filter(|(_, n)| *n)
            .flat_map(|(node, _)| node.op.params(&node.name))
            .collect())
    }

    /// Every parameter and buffer of the whole (training) network.
    pub fn all_params(&self) -> Vec<ParamSpec> {
        self.nodes
            .iter()
            .flat_map(|n| n.op.params(&n.name))
            .collect()
    }

    /// Shapes of every value for an input of shape `[B, X, Y, Z]`.
    pub fn shapes(&self, input: [usize; 4]) -> Result<Vec<Vec<usize>>> {
        let mut shapes: Vec<Vec<usize>> = Vec::with_capacity(self.nodes.len());
        for node in &self.nodes {
            let s = match node.op {
                Op::Input => input.to_vec(),
                _ => {
                    let ins: Vec<&[usize]> =
                        node.inputs.iter().map(|&i| shapes[i].as_slice()).collect();
                    node.op
                        .out_shape(&ins)
                        .map_err(|e| anyhow::anyhow!("node {} ({:?}): {e}", node.name, node.op))?
                }
            };
            shapes.push(s);
        }
        Ok(shapes)
    }

    /// [`Graph::macs`] by layer (a node's name up to its first `.`: `Encoder_block2`), in graph order.
    pub fn macs_by_layer(&self, scale: Scale, grid: [usize; 3]) -> Result<Vec<(String, u64)>> {
        let shapes = self.shapes([1, grid[0], grid[1], grid[2]])?;
        let need = self.needed(&[scale])?;
        let mut out: Vec<(String, u64)> = Vec::new();
        for (i, n) in self.nodes.iter().enumerate().filter(|(i, _)| need[*i]) {
            let layer = n.name.split('.').next().unwrap_or(&n.name);
            let macs = n.op.macs(&shapes[i]);
            match out.iter_mut().find(|(l, _)| l == layer) {
                Some((_, m)) => *m += macs,
                None => out.push((layer.to_string(), macs)),
            }
        }
        Ok(out)
    }

    /// Multiply-accumulates of one sample through the subgraph that produces `scale`.
    pub fn macs(&self, scale: Scale, grid: [usize; 3]) -> Result<u64> {
        let shapes = self.shapes([1, grid[0], grid[1], grid[2]])?;
        let need = self.needed(&[scale])?;
        Ok(self
            .nodes
            .iter()
            .enumerate()
            .filter(|(i, _)| need[*i])
            .map(|(i, n)| n.op.macs(&shapes[i]))
            .sum())
    }
}
