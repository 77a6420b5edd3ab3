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

//!
//! The rooms: `ops` (the rule per op), `fold` (parameters and the BatchNorm fold), `native_spec` (the
//! `lmsc.native` description), `calibration` (activation ranges for the int8 trunk).

mod calibration;
mod fold;
mod native_spec;
mod ops;

pub use calibration::Calibration;

use super::proto::{value_info, Dim, GraphBuilder};
use super::zfold::{Folded, PadCache, ZOrder};
use crate::model::graph::{Graph, Op, ValueId};
use crate::model::Net;
use anyhow::{bail, ensure, Context, Result};
use fold::Conv3dWeights;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::native::NativeSpec;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::GraphProto;
use std::fmt;
use std::str::FromStr;

/// Contract names (see `lmsc_runtime::engine`).
pub use lmsc_runtime::contract::{
    INPUT_NAME as INPUT, LABELS_NAME as LABELS, LOGITS_NAME as LOGITS,
};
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
    /// grouping per layer ([`super::zfold::choose_grouping`]).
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
    /// `[B, K, X, Y, Z]`: a head's logits after `Op::VolumeToFileLayout`, inside the graph.
    File,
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
        let val = match node.op {
            Op::Input => ops::input(&mut b, hint),
            Op::HeightToChannels => ops::height_to_channels(&mut b, hint, input(0)?)?,
            Op::Conv2d { cin, cout, k, pad } => {
                ops::conv2d(&mut b, net, hint, input(0)?, (cin, cout, k, pad))?
            }
            Op::ConvTranspose2d {
                cin,
                cout,
                k,
                stride,
                pad,
            } => ops::conv_transpose2d(&mut b, net, hint, input(0)?, (cin, cout, k, stride, pad))?,
            Op::MaxPool2d { k } => ops::max_pool2d(&mut b, hint, input(0)?, k)?,
            Op::Relu => ops::relu(&mut b, hint, input(0)?),
            Op::Concat => {
                let ins: Vec<&Val> = (0..node.inputs.len()).map(input).collect::<Result<_>>()?;
                ops::concat(&mut b, hint, &ins)?
            }
            Op::Add => ops::add(&mut b, hint, input(0)?, input(1)?, &shapes[i])?,
            Op::ChannelsToHeight => {
                ops::channels_to_height(&mut b, hint, input(0)?, &shapes[i], opts)?
            }
            Op::Conv3d { .. } => {
                let w = Conv3dWeights::read(net, node)?;
                let shapes_io = (&shapes[node.inputs[0]][..], &shapes[i][..]);
                ops::conv3d(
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
                    // The Conv3d before it was skipped above: emit it here with this BN folded in.
                    let conv = &graph.nodes[j];
                    let mut w = Conv3dWeights::read(net, conv)?;
                    w.fold_batch_norm(net, node)?;
                    let x = values[conv.inputs[0]]
                        .as_ref()
                        .with_context(|| format!("{}: input not lowered", conv.name))?;
                    let shapes_io = (&shapes[conv.inputs[0]][..], &shapes[j][..]);
                    let natural = feeds_add(i);
                    ops::conv3d(
                        &mut b, &mut pads, &conv.name, x, &w, shapes_io, natural, opts,
                    )?
                } else {
                    ops::batch_norm3d(&mut b, net, hint, input(0)?, c)?
                }
            }
            Op::VolumeToFileLayout if i == out_id => {
                ops::output_heads(&mut b, hint, input(0)?, &shapes[node.inputs[0]])?;
                Val {
                    name: LOGITS.into(),
                    layout: Layout::Grid,
                }
            }
            Op::VolumeToFileLayout => {
                ops::to_file_layout(&mut b, hint, input(0)?, &shapes[node.inputs[0]])?
            }
            Op::LogSoftmax => ops::log_softmax(&mut b, hint, input(0)?)?,
            Op::Scale { by } => ops::scale(&mut b, hint, input(0)?, by),
            Op::AddUpsampled { factor } => {
                let v = ops::add_upsampled(&mut b, hint, input(0)?, input(1)?, factor, &shapes[i])?;
                if i == out_id {
                    ops::file_outputs(&mut b, hint, &v)?;
                }
                v
            }
        };
        values[i] = Some(val);
    }
    ensure!(
        matches!(
            graph.nodes[out_id].op,
            Op::VolumeToFileLayout | Op::AddUpsampled { .. }
        ),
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
    let mut native = native_spec::native_spec(net, &need, out_id, tensor)?;
    if let (Some(spec), Some(cal)) = (native.as_mut(), calibration) {
        spec.ranges = cal.ranges_of(net, &need, tensor);
    }
    Ok((
        b.finish(&format!("lmsc_{}", scale.name()), inputs, outputs),
        native,
    ))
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
