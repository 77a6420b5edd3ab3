//! Lowers the network IR ([`Graph`]) for one output scale to an ONNX graph that follows the LMSC graph
//! contract: input `occupancy` uint8 `[N, X, Y, Z]`, outputs `logits` float32 `[N, K, X/s, Y/s, Z/s]`
//! and `labels` uint8 `[N, X/s, Y/s, Z/s]`.
//!
//! The graph is walked node by node over the early-exit subgraph ([`Graph::needed`]); there is no second
//! description of the network here, only one lowering rule per [`Op`].
//!
//! Two inference-only rewrites, both exact:
//! * BatchNorm folds into the bias-free Conv3d before it (computed in f64, then cast), so the graph has
//!   fewer ops and there is no BN node whose fusion the runtime's optimizer could miss.
//! * With [`Conv3dLowering::AsConv2d`] the 3D head runs as 2D convolutions: ONNX Runtime's fast NCHWc
//!   kernels exist only for 2D convolutions, while a Conv3d runs as vol2col + SGEMM.

use super::proto::{attr_float, attr_int, attr_ints, value_info, Dim, GraphBuilder};
use crate::model::graph::{Graph, Node, Op, ValueId, BN_EPS};
use crate::model::Net;
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::grid::Scale;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::GraphProto;
use std::fmt;
use std::str::FromStr;
use tch::Kind;

/// Contract names (see `lmsc_runtime::engine`).
pub const INPUT: &str = "occupancy";
pub const LOGITS: &str = "logits";
pub const LABELS: &str = "labels";
/// The dynamic batch axis.
pub const BATCH: &str = "N";

/// How the segmentation heads' 3D convolutions are written.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Conv3dLowering {
    /// One ONNX `Conv` with a rank-5 weight per Conv3d, on `[B, C, Z, X, Y]`.
    Native,
    /// The head in layout `[B*Z, C, X, Y]`; each Conv3d becomes a gather of z-shifted slices and one
    /// 2D `Conv` (see [`conv3d_as_conv2d`]).
    #[default]
    AsConv2d,
}

impl Conv3dLowering {
    pub const fn name(self) -> &'static str {
        match self {
            Conv3dLowering::Native => "native",
            Conv3dLowering::AsConv2d => "as-conv2d",
        }
    }
}

impl fmt::Display for Conv3dLowering {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Conv3dLowering {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "native" => Ok(Conv3dLowering::Native),
            "as-conv2d" => Ok(Conv3dLowering::AsConv2d),
            _ => bail!("conv3d lowering {s:?}: expected native or as-conv2d"),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct LowerOptions {
    pub conv3d: Conv3dLowering,
    /// As-conv2d only: how many consecutive z slices one 2D convolution produces (a divisor of the
    /// head's height). `None` picks per layer so the gathered channel count suits NCHWc kernels.
    pub z_group: Option<usize>,
}

/// Where a value's axes are. Only the heads' layout depends on the lowering.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    /// `[B, X, Y, Z]`: the occupancy grid.
    Grid,
    /// `[B, C, X, Y]`: a bird's-eye feature map.
    Bev,
    /// `[B, C, Z, X, Y]`.
    Volume,
    /// `[B*Z, C, X, Y]`, i.e. `[B, Z, C, X, Y]` in memory.
    Folded,
}

struct Val {
    name: String,
    layout: Layout,
}

/// Parameter access with the shape the IR promises checked, as f64 for exact folding.
fn param(net: &Net, name: &str, shape: &[usize]) -> Result<Vec<f64>> {
    let t = net.param(name)?;
    let got: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
    ensure!(
        got == shape,
        "parameter {name} has shape {got:?}, the network graph expects {shape:?}"
    );
    let flat = t.flatten(0, -1).to_kind(Kind::Double);
    Vec::<f64>::try_from(&flat).with_context(|| format!("reading parameter {name}"))
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// A Conv3d's weights after any BatchNorm folding: `[cout, cin, k, k, k]` over (z, x, y), and a bias.
struct Conv3dWeights {
    cin: usize,
    cout: usize,
    k: usize,
    pad: usize,
    dilation: usize,
    weight: Vec<f64>,
    bias: Vec<f64>,
}

impl Conv3dWeights {
    fn read(net: &Net, node: &Node) -> Result<Conv3dWeights> {
        let Op::Conv3d {
            cin,
            cout,
            k,
            pad,
            dilation,
            bias,
        } = node.op
        else {
            bail!("{} is not a Conv3d", node.name);
        };
        let weight = param(net, &format!("{}.weight", node.name), &[cout, cin, k, k, k])?;
        let bias = if bias {
            param(net, &format!("{}.bias", node.name), &[cout])?
        } else {
            vec![0.0; cout]
        };
        Ok(Conv3dWeights {
            cin,
            cout,
            k,
            pad,
            dilation,
            weight,
            bias,
        })
    }

    /// Applies an inference-mode BatchNorm after this convolution:
    /// `gamma * (conv(x) + b - mean) / sqrt(var + eps) + beta`, per output channel.
    fn fold_batch_norm(&mut self, net: &Net, bn: &Node) -> Result<()> {
        let c = self.cout;
        let get = |leaf: &str| param(net, &format!("{}.{leaf}", bn.name), &[c]);
        let (gamma, beta, mean, var) = (
            get("weight")?,
            get("bias")?,
            get("running_mean")?,
            get("running_var")?,
        );
        let per_out = self.weight.len() / c;
        for o in 0..c {
            ensure!(
                var[o] >= 0.0,
                "{}.running_var[{o}] = {} is negative: the checkpoint is corrupt",
                bn.name,
                var[o]
            );
            let scale = gamma[o] / (var[o] + BN_EPS).sqrt();
            for w in &mut self.weight[o * per_out..(o + 1) * per_out] {
                *w *= scale;
            }
            self.bias[o] = (self.bias[o] - mean[o]) * scale + beta[o];
        }
        Ok(())
    }

    fn at(&self, o: usize, c: usize, kz: usize, kx: usize, ky: usize) -> f64 {
        let k = self.k;
        self.weight[(((o * self.cin + c) * k + kz) * k + kx) * k + ky]
    }
}

/// The z offset each kernel tap reads, relative to the output slice.
fn tap_offsets(k: usize, pad: usize, dilation: usize) -> Vec<i64> {
    (0..k)
        .map(|kz| (kz * dilation) as i64 - pad as i64)
        .collect()
}

/// Input slice offsets one group of `g` consecutive output slices reads, restricted to offsets that
/// reach at least one real slice (the others only ever see zero padding).
fn group_offsets(offsets: &[i64], g: usize, z: usize) -> Vec<i64> {
    let mut s: Vec<i64> = (0..g as i64)
        .flat_map(|j| offsets.iter().map(move |o| j + o))
        .filter(|&s| (0..z / g).any(|base| (0..z as i64).contains(&((base * g) as i64 + s))))
        .collect();
    s.sort_unstable();
    s.dedup();
    s
}

/// Picks how many z slices one 2D convolution produces. ONNX Runtime's NCHWc convolution needs an
/// input channel count below 16 or a multiple of 16; gathering two slices per group turns the heads'
/// 3x8 = 24 channels into 4x8 = 32 (dilation 1) or 6x8 = 48 (dilation 2, 3).
fn auto_z_group(w: &Conv3dWeights, z: usize) -> usize {
    let offsets = tap_offsets(w.k, w.pad, w.dilation);
    for g in [1, 2, 4] {
        if z % g != 0 {
            continue;
        }
        let cin = group_offsets(&offsets, g, z).len() * w.cin;
        if cin < 16 || cin % 16 == 0 {
            return g;
        }
    }
    1
}

/// Lowers `scale`'s subgraph of `net` to an ONNX graph (no metadata).
pub fn lower(net: &Net, scale: Scale, opts: &LowerOptions) -> Result<GraphProto> {
    let graph: &Graph = &net.graph;
    let grid = net.config.grid;
    let out_id = graph.output(scale)?;
    let need = graph.needed(&[scale])?;
    let shapes = graph.shapes([1, grid.x, grid.y, grid.z])?;
    let n = graph.nodes.len();

    // A Conv3d whose only consumer is a BatchNorm3d is emitted at the BatchNorm, with the BN folded in.
    let mut consumers = vec![0usize; n];
    for (i, node) in graph.nodes.iter().enumerate() {
        if need[i] {
            for &j in &node.inputs {
                consumers[j] += 1;
            }
        }
    }
    let folds_into_bn = |j: ValueId| {
        matches!(graph.nodes[j].op, Op::Conv3d { .. })
            && consumers[j] == 1
            && graph.nodes.iter().enumerate().any(|(i, node)| {
                need[i] && matches!(node.op, Op::BatchNorm3d { .. }) && node.inputs == [j]
            })
    };

    let mut b = GraphBuilder::default();
    let mut values: Vec<Option<Val>> = (0..n).map(|_| None).collect();
    for (i, node) in graph.nodes.iter().enumerate() {
        if !need[i] || (matches!(node.op, Op::Conv3d { .. }) && folds_into_bn(i)) {
            continue;
        }
        let input = |k: usize| -> Result<&Val> {
            let j = *node
                .inputs
                .get(k)
                .with_context(|| format!("{} has no input {k}", node.name))?;
            values[j].as_ref().with_context(|| {
                format!(
                    "{}: input {} was not lowered",
                    node.name, graph.nodes[j].name
                )
            })
        };
        let hint = node.name.as_str();
        let p = |leaf: &str, shape: &[usize]| param(net, &format!("{hint}.{leaf}"), shape);
        let val = match node.op {
            Op::Input => {
                let name = b.node(
                    "Cast",
                    hint,
                    &[INPUT],
                    vec![attr_int("to", DataType::FLOAT as i64)],
                );
                Val {
                    name,
                    layout: Layout::Grid,
                }
            }
            Op::HeightToChannels => {
                let x = input(0)?;
                ensure!(
                    x.layout == Layout::Grid,
                    "{hint}: expected the occupancy grid"
                );
                let name = b.node(
                    "Transpose",
                    hint,
                    &[&x.name],
                    vec![attr_ints("perm", &[0, 3, 1, 2])],
                );
                Val {
                    name,
                    layout: Layout::Bev,
                }
            }
            Op::Conv2d { cin, cout, k, pad } => {
                let x = input(0)?;
                ensure!(x.layout == Layout::Bev, "{hint}: Conv2d expects a 2D map");
                let w = b.f32_tensor(
                    &format!("{hint}.weight"),
                    &[cout, cin, k, k],
                    &to_f32(&p("weight", &[cout, cin, k, k])?),
                );
                let bias = b.f32_tensor(
                    &format!("{hint}.bias"),
                    &[cout],
                    &to_f32(&p("bias", &[cout])?),
                );
                let name = b.node(
                    "Conv",
                    hint,
                    &[&x.name, &w, &bias],
                    vec![
                        attr_ints("kernel_shape", &[k as i64; 2]),
                        attr_ints("pads", &[pad as i64; 4]),
                    ],
                );
                Val {
                    name,
                    layout: Layout::Bev,
                }
            }
            Op::ConvTranspose2d {
                cin,
                cout,
                k,
                stride,
                pad,
            } => {
                let x = input(0)?;
                ensure!(
                    x.layout == Layout::Bev,
                    "{hint}: ConvTranspose2d expects a 2D map"
                );
                // ONNX and PyTorch share the [cin, cout, k, k] weight layout and the output size rule.
                let w = b.f32_tensor(
                    &format!("{hint}.weight"),
                    &[cin, cout, k, k],
                    &to_f32(&p("weight", &[cin, cout, k, k])?),
                );
                let bias = b.f32_tensor(
                    &format!("{hint}.bias"),
                    &[cout],
                    &to_f32(&p("bias", &[cout])?),
                );
                let name = b.node(
                    "ConvTranspose",
                    hint,
                    &[&x.name, &w, &bias],
                    vec![
                        attr_ints("kernel_shape", &[k as i64; 2]),
                        attr_ints("strides", &[stride as i64; 2]),
                        attr_ints("pads", &[pad as i64; 4]),
                    ],
                );
                Val {
                    name,
                    layout: Layout::Bev,
                }
            }
            Op::MaxPool2d { k } => {
                let x = input(0)?;
                ensure!(
                    x.layout == Layout::Bev,
                    "{hint}: MaxPool2d expects a 2D map"
                );
                let name = b.node(
                    "MaxPool",
                    hint,
                    &[&x.name],
                    vec![
                        attr_ints("kernel_shape", &[k as i64; 2]),
                        attr_ints("strides", &[k as i64; 2]),
                    ],
                );
                Val {
                    name,
                    layout: Layout::Bev,
                }
            }
            Op::Relu => {
                let x = input(0)?;
                let layout = x.layout;
                let name = b.node("Relu", hint, &[&x.name], vec![]);
                Val { name, layout }
            }
            Op::Concat => {
                let ins: Vec<&Val> = (0..node.inputs.len()).map(input).collect::<Result<_>>()?;
                ensure!(
                    ins.iter().all(|v| v.layout == Layout::Bev),
                    "{hint}: Concat is lowered for 2D maps only"
                );
                let names: Vec<&str> = ins.iter().map(|v| v.name.as_str()).collect();
                let name = b.node("Concat", hint, &names, vec![attr_int("axis", 1)]);
                Val {
                    name,
                    layout: Layout::Bev,
                }
            }
            Op::Add => {
                let (x, y) = (input(0)?, input(1)?);
                ensure!(
                    x.layout == y.layout,
                    "{hint}: Add of values in different layouts"
                );
                let layout = x.layout;
                let name = b.node("Add", hint, &[&x.name, &y.name], vec![]);
                Val { name, layout }
            }
            Op::ChannelsToHeight => {
                let x = input(0)?;
                ensure!(
                    x.layout == Layout::Bev,
                    "{hint}: ChannelsToHeight expects a 2D map"
                );
                let s = &shapes[i]; // [1, 1, Z, X, Y]
                match opts.conv3d {
                    Conv3dLowering::Native => {
                        let axes = b.i64_tensor(&format!("{hint}.axes"), &[1]);
                        let name = b.node("Unsqueeze", hint, &[&x.name, &axes], vec![]);
                        Val {
                            name,
                            layout: Layout::Volume,
                        }
                    }
                    Conv3dLowering::AsConv2d => {
                        // [B, C, X, Y] is already [B, Z, 1, X, Y] in memory.
                        let shape = b.i64_tensor(
                            &format!("{hint}.shape"),
                            &[-1, 1, s[3] as i64, s[4] as i64],
                        );
                        let name = b.node("Reshape", hint, &[&x.name, &shape], vec![]);
                        Val {
                            name,
                            layout: Layout::Folded,
                        }
                    }
                }
            }
            Op::Conv3d { .. } => {
                let w = Conv3dWeights::read(net, node)?;
                conv3d(
                    &mut b,
                    hint,
                    input(0)?,
                    &w,
                    &shapes[node.inputs[0]],
                    &shapes[i],
                    opts,
                )?
            }
            Op::BatchNorm3d { c } => {
                let j = node.inputs[0];
                if folds_into_bn(j) {
                    let conv = &graph.nodes[j];
                    let mut w = Conv3dWeights::read(net, conv)?;
                    w.fold_batch_norm(net, node)?;
                    let x = values[conv.inputs[0]]
                        .as_ref()
                        .with_context(|| format!("{}: input not lowered", conv.name))?;
                    conv3d(
                        &mut b,
                        &conv.name,
                        x,
                        &w,
                        &shapes[conv.inputs[0]],
                        &shapes[j],
                        opts,
                    )?
                } else {
                    // Channels are axis 1 in both head layouts, so ONNX BatchNormalization applies as is.
                    let x = input(0)?;
                    let layout = x.layout;
                    let ins: Vec<String> = ["weight", "bias", "running_mean", "running_var"]
                        .iter()
                        .map(|leaf| -> Result<String> {
                            Ok(b.f32_tensor(
                                &format!("{hint}.{leaf}"),
                                &[c],
                                &to_f32(&p(leaf, &[c])?),
                            ))
                        })
                        .collect::<Result<_>>()?;
                    let name = b.node(
                        "BatchNormalization",
                        hint,
                        &[&x.name, &ins[0], &ins[1], &ins[2], &ins[3]],
                        vec![attr_float("epsilon", BN_EPS as f32)],
                    );
                    Val { name, layout }
                }
            }
            Op::VolumeToFileLayout => {
                ensure!(
                    i == out_id,
                    "{hint}: a file-layout volume that is not the graph output"
                );
                let x = input(0)?;
                output_heads(&mut b, hint, x, &shapes[node.inputs[0]])?;
                Val {
                    name: LOGITS.into(),
                    layout: Layout::Grid,
                }
            }
        };
        values[i] = Some(val);
    }
    ensure!(
        matches!(graph.nodes[out_id].op, Op::VolumeToFileLayout),
        "scale {scale}: the output node {} is not a file-layout volume",
        graph.nodes[out_id].name
    );

    let out = &shapes[out_id]; // [1, K, X/s, Y/s, Z/s]
    let batch = Dim::Param(BATCH);
    let f = Dim::Fixed;
    let inputs = vec![value_info(
        INPUT,
        DataType::UINT8,
        &[batch.clone(), f(grid.x), f(grid.y), f(grid.z)],
    )];
    let outputs = vec![
        value_info(
            LOGITS,
            DataType::FLOAT,
            &[batch.clone(), f(out[1]), f(out[2]), f(out[3]), f(out[4])],
        ),
        value_info(
            LABELS,
            DataType::UINT8,
            &[batch, f(out[2]), f(out[3]), f(out[4])],
        ),
    ];
    Ok(b.finish(&format!("lmsc_{}", scale.name()), inputs, outputs))
}

/// Emits `logits` (file layout) and `labels` from the head's logits `x` (shape `[1, K, Z, X, Y]` in
/// IR terms). The arg-max runs on the head's own layout so `labels` never waits for the big transpose.
fn output_heads(b: &mut GraphBuilder, hint: &str, x: &Val, s: &[usize]) -> Result<()> {
    let (k, z, xs, ys) = (s[1] as i64, s[2] as i64, s[3] as i64, s[4] as i64);
    let argmax = b.node(
        "ArgMax",
        hint,
        &[&x.name],
        vec![
            attr_int("axis", 1),
            attr_int("keepdims", 0),
            attr_int("select_last_index", 0),
        ],
    );
    let classes = b.node(
        "Cast",
        hint,
        &[&argmax],
        vec![attr_int("to", DataType::UINT8 as i64)],
    );
    match x.layout {
        Layout::Volume => {
            // [B, K, Z, X, Y] -> [B, K, X, Y, Z]; classes [B, Z, X, Y] -> [B, X, Y, Z].
            b.node_named(
                "Transpose",
                hint,
                &[&x.name],
                vec![attr_ints("perm", &[0, 1, 3, 4, 2])],
                Some(LOGITS),
            );
            b.node_named(
                "Transpose",
                hint,
                &[&classes],
                vec![attr_ints("perm", &[0, 2, 3, 1])],
                Some(LABELS),
            );
        }
        Layout::Folded => {
            // [B*Z, K, X, Y] = [B, Z, K, X, Y] -> [B, K, X, Y, Z]; classes [B*Z, X, Y] -> [B, X, Y, Z].
            let shape = b.i64_tensor(&format!("{hint}.shape"), &[-1, z, k, xs, ys]);
            let l5 = b.node("Reshape", hint, &[&x.name, &shape], vec![]);
            b.node_named(
                "Transpose",
                hint,
                &[&l5],
                vec![attr_ints("perm", &[0, 2, 3, 4, 1])],
                Some(LOGITS),
            );
            let shape = b.i64_tensor(&format!("{hint}.labels_shape"), &[-1, z, xs, ys]);
            let c4 = b.node("Reshape", hint, &[&classes, &shape], vec![]);
            b.node_named(
                "Transpose",
                hint,
                &[&c4],
                vec![attr_ints("perm", &[0, 2, 3, 1])],
                Some(LABELS),
            );
        }
        other => bail!("{hint}: logits in layout {other:?}, expected a head volume"),
    }
    Ok(())
}

/// Lowers one Conv3d (weights already folded). `sin`/`sout` are the IR shapes `[1, C, Z, X, Y]`.
fn conv3d(
    b: &mut GraphBuilder,
    hint: &str,
    x: &Val,
    w: &Conv3dWeights,
    sin: &[usize],
    sout: &[usize],
    opts: &LowerOptions,
) -> Result<Val> {
    match (opts.conv3d, x.layout) {
        (Conv3dLowering::Native, Layout::Volume) => {
            let k = w.k;
            let wt = b.f32_tensor(
                &format!("{hint}.weight"),
                &[w.cout, w.cin, k, k, k],
                &to_f32(&w.weight),
            );
            let bias = b.f32_tensor(&format!("{hint}.bias"), &[w.cout], &to_f32(&w.bias));
            let name = b.node(
                "Conv",
                hint,
                &[&x.name, &wt, &bias],
                vec![
                    attr_ints("kernel_shape", &[k as i64; 3]),
                    attr_ints("pads", &[w.pad as i64; 6]),
                    attr_ints("dilations", &[w.dilation as i64; 3]),
                ],
            );
            Ok(Val {
                name,
                layout: Layout::Volume,
            })
        }
        (Conv3dLowering::AsConv2d, Layout::Folded) => {
            conv3d_as_conv2d(b, hint, x, w, sin, sout, opts.z_group)
        }
        (lowering, layout) => {
            bail!("{hint}: a Conv3d on a {layout:?} value under {lowering} lowering")
        }
    }
}

/// A 3D convolution on `[B*Z, C, X, Y]` as one 2D convolution, exactly:
/// `out[z] = sum_kz W[kz] *2D* in[z + kz*d - pad]`. For a group of `g` consecutive output slices
/// `z = g*j + r`, the input slices it reads, `g*j + s` for `s` in S = {r + kz*d - pad}, are gathered
/// (Pad along z, one strided Slice per s, Concat on channels) into `[B*Z/g, |S|*C, X, Y]`; a Conv2d with
/// weight `[g*Cout, |S|*C, k, k]` (zero where a tap does not apply) then yields `[B*Z/g, g*Cout, X, Y]`,
/// which is `[B*Z, Cout, X, Y]` in memory.
fn conv3d_as_conv2d(
    b: &mut GraphBuilder,
    hint: &str,
    x: &Val,
    w: &Conv3dWeights,
    sin: &[usize],
    sout: &[usize],
    z_group: Option<usize>,
) -> Result<Val> {
    let (c, z, xs, ys) = (w.cin, sin[2], sin[3], sin[4]);
    ensure!(
        sout[2] == z,
        "{hint}: as-conv2d lowering needs a Conv3d that keeps the height ({z} -> {})",
        sout[2]
    );
    let g = z_group.unwrap_or_else(|| auto_z_group(w, z));
    ensure!(
        g >= 1 && z % g == 0,
        "{hint}: z group {g} does not divide the head height {z}"
    );
    let offsets = tap_offsets(w.k, w.pad, w.dilation);
    let s = group_offsets(&offsets, g, z);
    ensure!(!s.is_empty(), "{hint}: no kernel tap reaches the input");
    let lo = (-s[0]).max(0);
    let hi = (s[s.len() - 1] - (g as i64 - 1)).max(0);

    let shape5 = b.i64_tensor(
        &format!("{hint}.shape5"),
        &[-1, z as i64, c as i64, xs as i64, ys as i64],
    );
    let x5 = b.node("Reshape", hint, &[&x.name, &shape5], vec![]);
    let padded = if lo > 0 || hi > 0 {
        let pads = b.i64_tensor(&format!("{hint}.zpads"), &[0, lo, 0, 0, 0, 0, hi, 0, 0, 0]);
        b.node("Pad", hint, &[&x5, &pads], vec![])
    } else {
        x5
    };
    let axes = b.i64_tensor(&format!("{hint}.axes"), &[1]);
    let steps = b.i64_tensor(&format!("{hint}.steps"), &[g as i64]);
    let mut parts = Vec::with_capacity(s.len());
    for &off in &s {
        let start = b.i64_tensor(&format!("{hint}.start"), &[lo + off]);
        let end = b.i64_tensor(&format!("{hint}.end"), &[lo + off + z as i64]);
        parts.push(b.node(
            "Slice",
            hint,
            &[&padded, &start, &end, &axes, &steps],
            vec![],
        ));
    }
    let gathered = if parts.len() == 1 {
        parts.remove(0)
    } else {
        let names: Vec<&str> = parts.iter().map(String::as_str).collect();
        b.node("Concat", hint, &names, vec![attr_int("axis", 2)])
    };
    let cin2 = s.len() * c;
    let shape4 = b.i64_tensor(
        &format!("{hint}.shape4"),
        &[-1, cin2 as i64, xs as i64, ys as i64],
    );
    let x4 = b.node("Reshape", hint, &[&gathered, &shape4], vec![]);

    let (k, cout) = (w.k, w.cout);
    let mut w2 = vec![0f32; g * cout * cin2 * k * k];
    for r in 0..g {
        for (kz, &o) in offsets.iter().enumerate() {
            let Some(si) = s.iter().position(|&v| v == r as i64 + o) else {
                continue; // this tap only ever reads zero padding
            };
            for oc in 0..cout {
                for ic in 0..c {
                    for kx in 0..k {
                        for ky in 0..k {
                            let dst = (((r * cout + oc) * cin2 + si * c + ic) * k + kx) * k + ky;
                            w2[dst] = w.at(oc, ic, kz, kx, ky) as f32;
                        }
                    }
                }
            }
        }
    }
    let bias2: Vec<f32> = (0..g)
        .flat_map(|_| w.bias.iter().map(|&v| v as f32))
        .collect();
    let wt = b.f32_tensor(&format!("{hint}.weight2d"), &[g * cout, cin2, k, k], &w2);
    let bias = b.f32_tensor(&format!("{hint}.bias2d"), &[g * cout], &bias2);
    let y = b.node(
        "Conv",
        hint,
        &[&x4, &wt, &bias],
        vec![
            attr_ints("kernel_shape", &[k as i64; 2]),
            attr_ints("pads", &[w.pad as i64; 4]),
            attr_ints("dilations", &[w.dilation as i64; 2]),
        ],
    );
    let (xo, yo) = (sout[3] as i64, sout[4] as i64);
    let name = if g == 1 {
        y
    } else {
        let shape = b.i64_tensor(&format!("{hint}.unfold"), &[-1, cout as i64, xo, yo]);
        b.node("Reshape", hint, &[&y, &shape], vec![])
    };
    Ok(Val {
        name,
        layout: Layout::Folded,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn group_offsets_cover_every_tap_once() {
        let taps = tap_offsets(3, 2, 2);
        assert_eq!(taps, vec![-2, 0, 2]);
        assert_eq!(group_offsets(&taps, 1, 32), vec![-2, 0, 2]);
        assert_eq!(group_offsets(&taps, 2, 32), vec![-2, -1, 0, 1, 2, 3]);
        // A single slice never sees its dilated neighbours: only the centre tap survives.
        assert_eq!(group_offsets(&tap_offsets(3, 3, 3), 1, 1), vec![0]);
    }
}
