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
//!   kernels exist only for 2D convolutions, while a Conv3d runs as vol2col + SGEMM (see [`super::zfold`]).

use super::proto::{attr_float, attr_int, attr_ints, value_info, Dim, GraphBuilder};
use super::zfold::{self, Folded, FoldedConv, PadCache, ZOrder};
use crate::model::graph::{Graph, Node, Op, ValueId, BN_EPS};
use crate::model::Net;
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::native::{Blob, HeadSpec, NativeSpec, NextSpec, Range, StemSpec, SPEC_VERSION};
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
    /// 2D `Conv` (see [`super::zfold`]).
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
    /// As-conv2d only: force this many consecutive z slices per 2D convolution; `None` picks the
    /// grouping per layer ([`zfold::choose_grouping`]).
    pub z_group: Option<usize>,
}

/// Where a value's axes are. Only the heads' layout depends on the lowering.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Layout {
    /// `[B, X, Y, Z]`: the occupancy grid.
    Grid,
    /// `[B, C, X, Y]`: a bird's-eye feature map.
    Bev,
    /// `[B, C, Z, X, Y]`.
    Volume,
    /// `[B*L/group, group*C, X, Y]`, i.e. `[B, L, C, X, Y]` in memory, heights in slot `order`.
    Folded { order: ZOrder, group: usize },
}

struct Val {
    name: String,
    layout: Layout,
}

impl Val {
    fn folded(&self) -> Option<Folded> {
        match &self.layout {
            Layout::Folded { order, group } => Some(Folded {
                name: self.name.clone(),
                order: order.clone(),
                group: *group,
            }),
            _ => None,
        }
    }
}

impl From<Folded> for Val {
    fn from(f: Folded) -> Val {
        Val {
            name: f.name,
            layout: Layout::Folded {
                order: f.order,
                group: f.group,
            },
        }
    }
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
}

/// Lowers `scale`'s subgraph of `net` to an ONNX graph (no metadata).
pub fn lower(net: &Net, scale: Scale, opts: &LowerOptions) -> Result<GraphProto> {
    Ok(lower_with_native(net, scale, opts, None)?.0)
}

/// [`lower`], plus the description of the graph's stem and head for the runtime's native kernels
/// (`None` when the subgraph does not have their shape).
pub fn lower_with_native(
    net: &Net,
    scale: Scale,
    opts: &LowerOptions,
    calibration: Option<&Calibration>,
) -> Result<(GraphProto, Option<NativeSpec>)> {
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

    // Convolutions feeding an Add produce natural z order, so sums of them need no re-ordering.
    let feeds_add = |j: ValueId| {
        graph
            .nodes
            .iter()
            .enumerate()
            .any(|(i, node)| need[i] && matches!(node.op, Op::Add) && node.inputs.contains(&j))
    };

    let mut b = GraphBuilder::default();
    let mut pads = PadCache::default();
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
                let layout = x.layout.clone();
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
                match (x.folded(), y.folded()) {
                    (Some(fx), Some(fy)) if fx.order != fy.order || fx.group != fy.group => {
                        // Bring both to one z order and grouping: natural order when the orders differ.
                        let s = &shapes[i]; // [1, C, Z, X, Y]
                        let (c, z, xy) = (s[1], s[2], (s[3], s[4]));
                        let (fx, fy) = if fx.order != fy.order {
                            (
                                zfold::to_natural(&mut b, hint, &fx, z, c, xy)?,
                                zfold::to_natural(&mut b, hint, &fy, z, c, xy)?,
                            )
                        } else {
                            (
                                zfold::regroup(&mut b, hint, &fx, 1, c, xy),
                                zfold::regroup(&mut b, hint, &fy, 1, c, xy),
                            )
                        };
                        let name = b.node("Add", hint, &[&fx.name, &fy.name], vec![]);
                        Val::from(Folded { name, ..fx })
                    }
                    _ => {
                        let (lx, ly) = (&x.layout, &y.layout);
                        ensure!(lx == ly, "{hint}: Add of values in different layouts");
                        let layout = lx.clone();
                        let name = b.node("Add", hint, &[&x.name, &y.name], vec![]);
                        Val { name, layout }
                    }
                }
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
                            layout: Layout::Folded {
                                order: ZOrder::natural(s[2]),
                                group: 1,
                            },
                        }
                    }
                }
            }
            Op::Conv3d { .. } => {
                let w = Conv3dWeights::read(net, node)?;
                let shapes_io = (&shapes[node.inputs[0]][..], &shapes[i][..]);
                conv3d(
                    &mut b,
                    &mut pads,
                    hint,
                    input(0)?,
                    &w,
                    shapes_io,
                    feeds_add(i),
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
                    let shapes_io = (&shapes[conv.inputs[0]][..], &shapes[j][..]);
                    let natural = feeds_add(i);
                    conv3d(
                        &mut b, &mut pads, &conv.name, x, &w, shapes_io, natural, opts,
                    )?
                } else {
                    // Channels are axis 1 in both head layouts, so ONNX BatchNormalization applies as is.
                    let x = input(0)?;
                    let layout = x.layout.clone();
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
    let tensor = |id: ValueId| values[id].as_ref().map(|v| v.name.clone());
    let mut native = native_spec(net, &need, out_id, tensor)?;
    if let (Some(spec), Some(cal)) = (native.as_mut(), calibration) {
        spec.ranges = cal.ranges_of(net, &need, tensor);
    }
    Ok((
        b.finish(&format!("lmsc_{}", scale.name()), inputs, outputs),
        native,
    ))
}

/// Finds the stem (first Conv2d + ReLU on the occupancy grid) and the output head of the subgraph by the
/// structure [`crate::model::lmscnet`] builds, and packs their weights (BatchNorm folded, as lowered).
fn native_spec(
    net: &Net,
    need: &[bool],
    out_id: ValueId,
    tensor: impl Fn(ValueId) -> Option<String>,
) -> Result<Option<NativeSpec>> {
    let graph = &net.graph;
    let find = |name: &str| {
        graph
            .nodes
            .iter()
            .position(|n| n.name == name)
            .filter(|&i| need[i])
    };
    let consumer_of = |j: ValueId, want: fn(&Op) -> bool| {
        graph
            .nodes
            .iter()
            .enumerate()
            .find(|(i, n)| need[*i] && n.inputs == [j] && want(&n.op))
            .map(|(i, _)| i)
    };
    let Some(prefix) = graph.nodes[out_id].name.strip_suffix(".to_file_layout") else {
        return Ok(None);
    };
    let conv3d = |name: &str, bn: Option<&str>| -> Result<Option<Blob>> {
        let Some(i) = find(name) else {
            return Ok(None);
        };
        let mut w = Conv3dWeights::read(net, &graph.nodes[i])?;
        if let Some(bn) = bn {
            let Some(j) = find(bn) else {
                return Ok(None);
            };
            w.fold_batch_norm(net, &graph.nodes[j])?;
        }
        if w.k != 3 || w.pad != w.dilation {
            return Ok(None);
        }
        Ok(Some(Blob::encode(
            &[w.cout, w.cin, 3, 3, 3],
            &to_f32(&w.weight),
            &to_f32(&w.bias),
        )))
    };
    let (Some(to_volume), Some(conv0), Some(conv_classes)) = (
        find(&format!("{prefix}.to_volume")),
        conv3d(&format!("{prefix}.conv0"), None)?,
        conv3d(&format!("{prefix}.conv_classes"), None)?,
    ) else {
        return Ok(None);
    };
    let (mut conv1, mut conv2, mut dilations) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0.. {
        let name = format!("{prefix}.conv1.{i}");
        let Some(node) = find(&name) else { break };
        let Op::Conv3d { dilation, .. } = graph.nodes[node].op else {
            return Ok(None);
        };
        let (Some(a), Some(b)) = (
            conv3d(&name, Some(&format!("{prefix}.bn1.{i}")))?,
            conv3d(
                &format!("{prefix}.conv2.{i}"),
                Some(&format!("{prefix}.bn2.{i}")),
            )?,
        ) else {
            return Ok(None);
        };
        conv1.push(a);
        conv2.push(b);
        dilations.push(dilation);
    }
    let Some(input) = tensor(graph.nodes[to_volume].inputs[0]) else {
        return Ok(None);
    };

    let grid_z = net.config.grid.z;
    let stem = (|| -> Result<Option<StemSpec>> {
        let Some(bev) = graph
            .nodes
            .iter()
            .position(|n| matches!(n.op, Op::HeightToChannels))
        else {
            return Ok(None);
        };
        let Some(conv) = consumer_of(bev, |op| matches!(op, Op::Conv2d { k: 3, pad: 1, .. }))
        else {
            return Ok(None);
        };
        let Some(relu) = consumer_of(conv, |op| matches!(op, Op::Relu)) else {
            return Ok(None);
        };
        let Op::Conv2d { cin, cout, .. } = graph.nodes[conv].op else {
            return Ok(None);
        };
        if cin != grid_z {
            return Ok(None);
        }
        let name = &graph.nodes[conv].name;
        let w = param(net, &format!("{name}.weight"), &[cout, cin, 3, 3])?;
        let b = param(net, &format!("{name}.bias"), &[cout])?;
        // The block's second conv + ReLU, and the max-pool that reads it.
        let next = (|| -> Result<Option<NextSpec>> {
            let Some(conv2) = consumer_of(relu, |op| matches!(op, Op::Conv2d { k: 3, pad: 1, .. }))
            else {
                return Ok(None);
            };
            let Some(relu2) = consumer_of(conv2, |op| matches!(op, Op::Relu)) else {
                return Ok(None);
            };
            let Some(pool) = consumer_of(relu2, |op| matches!(op, Op::MaxPool2d { k: 2 })) else {
                return Ok(None);
            };
            let Op::Conv2d {
                cin: c2in,
                cout: c2out,
                ..
            } = graph.nodes[conv2].op
            else {
                return Ok(None);
            };
            let name = &graph.nodes[conv2].name;
            let w = param(net, &format!("{name}.weight"), &[c2out, c2in, 3, 3])?;
            let b = param(net, &format!("{name}.bias"), &[c2out])?;
            Ok(tensor(relu2)
                .zip(tensor(pool))
                .map(|(output, pooled)| NextSpec {
                    output,
                    pooled,
                    conv: Blob::encode(&[c2out, c2in, 3, 3], &to_f32(&w), &to_f32(&b)),
                }))
        })()?;
        Ok(tensor(relu).map(|output| StemSpec {
            output,
            conv: Blob::encode(&[cout, cin, 3, 3], &to_f32(&w), &to_f32(&b)),
            next,
        }))
    })()?;
    Ok(Some(NativeSpec {
        version: SPEC_VERSION,
        stem,
        head: HeadSpec {
            input,
            dilations,
            conv0,
            conv1,
            conv2,
            conv_classes,
        },
        ranges: Vec::new(),
    }))
}

/// Activation ranges of every network value, measured by the tch forward on calibration grids.
#[derive(Clone, Debug)]
pub struct Calibration {
    /// `(min, max)` per IR value; `None` where no calibration batch computed it.
    pub ranges: Vec<Option<(f32, f32)>>,
    /// How many grids the ranges cover.
    pub frames: usize,
}

impl Calibration {
    /// Runs every scale of `net` over `grids` (`[B, X, Y, Z]`, 0/1) in batches of `batch`.
    pub fn measure(net: &Net, grids: &tch::Tensor, batch: i64) -> Result<Calibration> {
        let n = grids.size().first().copied().unwrap_or(0);
        ensure!(n > 0, "no calibration grids");
        let scales = net.graph.scales();
        let mut ranges: Vec<Option<(f32, f32)>> = vec![None; net.graph.nodes.len()];
        let mut start = 0;
        while start < n {
            let len = batch.max(1).min(n - start);
            let r = net.value_ranges(&grids.narrow(0, start, len), &scales)?;
            for (acc, new) in ranges.iter_mut().zip(r) {
                *acc = match (*acc, new) {
                    (Some((a, b)), Some((c, d))) => Some((a.min(c), b.max(d))),
                    (a, b) => a.or(b),
                };
            }
            start += len;
        }
        Ok(Calibration {
            ranges,
            frames: n as usize,
        })
    }

    /// The ranges of the 2D values of a lowered graph (the part an int8 ORT trunk can take), by
    /// ONNX tensor name.
    fn ranges_of(
        &self,
        net: &Net,
        need: &[bool],
        tensor: impl Fn(ValueId) -> Option<String>,
    ) -> Vec<Range> {
        net.graph
            .nodes
            .iter()
            .enumerate()
            .filter(|&(i, node)| {
                need[i]
                    && matches!(
                        node.op,
                        Op::Conv2d { .. }
                            | Op::Relu
                            | Op::MaxPool2d { .. }
                            | Op::Concat
                            | Op::ConvTranspose2d { .. }
                    )
            })
            .filter_map(|(i, _)| {
                let (min, max) = self.ranges.get(i).copied().flatten()?;
                Some(Range {
                    tensor: tensor(i)?,
                    min,
                    max,
                })
            })
            .collect()
    }
}

/// Emits `logits` (file layout) and `labels` from the head's logits `x` (shape `[1, K, Z, X, Y]` in
/// IR terms). The arg-max runs on the head's own layout so `labels` never waits for the big transpose.
fn output_heads(b: &mut GraphBuilder, hint: &str, x: &Val, s: &[usize]) -> Result<()> {
    let (k, z, xs, ys) = (s[1] as i64, s[2] as i64, s[3] as i64, s[4] as i64);
    // ArgMax needs the classes alone on axis 1: natural order, one height per batch item.
    let logits = match x.folded() {
        Some(f) => zfold::to_natural(b, hint, &f, s[2], s[1], (s[3], s[4]))?.name,
        None => x.name.clone(),
    };
    let argmax = b.node(
        "ArgMax",
        hint,
        &[&logits],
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
    let transpose = |b: &mut GraphBuilder, x: &str, perm: &[i64], out: &str| {
        b.node_named(
            "Transpose",
            hint,
            &[x],
            vec![attr_ints("perm", perm)],
            Some(out),
        );
    };
    match x.layout {
        Layout::Volume => {
            // [B, K, Z, X, Y] -> [B, K, X, Y, Z]; classes [B, Z, X, Y] -> [B, X, Y, Z].
            transpose(b, &logits, &[0, 1, 3, 4, 2], LOGITS);
            transpose(b, &classes, &[0, 2, 3, 1], LABELS);
        }
        Layout::Folded { .. } => {
            // [B*Z, K, X, Y] = [B, Z, K, X, Y] -> [B, K, X, Y, Z]; classes [B*Z, X, Y] -> [B, X, Y, Z].
            let shape = b.i64_tensor(&format!("{hint}.shape"), &[-1, z, k, xs, ys]);
            let l5 = b.node("Reshape", hint, &[&logits, &shape], vec![]);
            transpose(b, &l5, &[0, 2, 3, 4, 1], LOGITS);
            let shape = b.i64_tensor(&format!("{hint}.labels_shape"), &[-1, z, xs, ys]);
            let c4 = b.node("Reshape", hint, &[&classes, &shape], vec![]);
            transpose(b, &c4, &[0, 2, 3, 1], LABELS);
        }
        ref other => bail!("{hint}: logits in layout {other:?}, expected a head volume"),
    }
    Ok(())
}

/// Lowers one Conv3d (weights already folded). `shapes` are the IR shapes `[1, C, Z, X, Y]` of its input
/// and output; `natural` asks the as-conv2d lowering for an output in natural z order.
#[allow(clippy::too_many_arguments)]
fn conv3d(
    b: &mut GraphBuilder,
    pads: &mut PadCache,
    hint: &str,
    x: &Val,
    w: &Conv3dWeights,
    shapes: (&[usize], &[usize]),
    natural: bool,
    opts: &LowerOptions,
) -> Result<Val> {
    let (sin, sout) = shapes;
    match (opts.conv3d, &x.layout) {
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
        (Conv3dLowering::AsConv2d, Layout::Folded { .. }) => {
            ensure!(
                sout[2] == sin[2],
                "{hint}: the as-conv2d lowering needs a Conv3d that keeps the height ({} -> {})",
                sin[2],
                sout[2]
            );
            let conv = FoldedConv {
                cin: w.cin,
                cout: w.cout,
                k: w.k,
                pad: w.pad,
                dilation: w.dilation,
                weight: &w.weight,
                bias: &w.bias,
                z: sin[2],
                xy_in: (sin[3], sin[4]),
            };
            let x = x.folded().context("folded input")?;
            Ok(zfold::conv3d(b, pads, hint, &x, &conv, opts.z_group, natural)?.into())
        }
        (lowering, layout) => {
            bail!("{hint}: a Conv3d on a {layout:?} value under {lowering} lowering")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{ModelConfig, Variant};
    use lmsc_runtime::grid::GridDims;
    use tch::Device;

    fn tiny() -> Net {
        tch::manual_seed(0);
        let cfg = ModelConfig {
            grid: GridDims::new(16, 16, 8),
            num_classes: 20,
            variant: Variant::Multiscale,
        };
        Net::new(cfg, Device::Cpu).unwrap()
    }

    /// Module prefixes of the weights a lowered graph stores.
    fn modules(g: &GraphProto) -> Vec<String> {
        let mut m: Vec<String> = g
            .initializer
            .iter()
            .filter(|t| t.name.contains(".weight"))
            .map(|t| {
                t.name
                    .split(".weight")
                    .next()
                    .unwrap_or_default()
                    .to_string()
            })
            .collect();
        m.sort();
        m.dedup();
        m
    }

    #[test]
    fn each_scale_holds_only_its_early_exit_subgraph() {
        let net = tiny();
        for conv3d in [Conv3dLowering::Native, Conv3dLowering::AsConv2d] {
            let opts = LowerOptions {
                conv3d,
                z_group: None,
            };
            let g8 = lower(&net, Scale::S1_8, &opts).unwrap();
            let m8 = modules(&g8);
            assert!(m8.iter().any(|m| m.starts_with("seg_head_1_8.")));
            assert!(m8.iter().any(|m| m == "conv_out_scale_1_8"));
            for absent in [
                "deconv1_8",
                "conv1_4",
                "conv1_1",
                "seg_head_1_1.",
                "seg_head_1_4.",
            ] {
                assert!(
                    !m8.iter().any(|m| m.starts_with(absent)),
                    "1_8 has {absent}"
                );
            }
            let m1 = modules(&lower(&net, Scale::S1_1, &opts).unwrap());
            assert!(m1.iter().any(|m| m == "conv1_1"));
            for absent in ["seg_head_1_8.", "seg_head_1_4.", "seg_head_1_2."] {
                assert!(
                    !m1.iter().any(|m| m.starts_with(absent)),
                    "1_1 has {absent}"
                );
            }
            // BatchNorm is folded: no BN node and no BN parameters in the graph.
            assert!(g8.node.iter().all(|n| n.op_type != "BatchNormalization"));
            assert!(!m8.iter().any(|m| m.contains(".bn")));
            let inputs: Vec<&str> = g8.input.iter().map(|v| v.name.as_str()).collect();
            let outputs: Vec<&str> = g8.output.iter().map(|v| v.name.as_str()).collect();
            assert_eq!((inputs, outputs), (vec![INPUT], vec![LOGITS, LABELS]));
        }
    }
}
