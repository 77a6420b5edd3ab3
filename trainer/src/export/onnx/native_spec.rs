//! The `lmsc.native` description: where the stem and the 3D head sit in a lowered graph and their
//! (BatchNorm-folded) weights, for the runtime's own kernels.

use super::fold::{param, to_f32, Conv3dWeights};
use crate::model::graph::{Op, ValueId};
use crate::model::Net;
use anyhow::Result;
use lmsc_runtime::native::{
    Blob, FusedHeadSpec, HeadSpec, NativeSpec, NextSpec, StemSpec, SPEC_VERSION,
};

/// Finds the stem (first Conv2d + ReLU on the occupancy grid) and the output head of the subgraph by the
/// structure [`crate::model::lmscnet`] builds, and packs their weights (BatchNorm folded, as lowered).
pub(super) fn native_spec(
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
    // The fused 1:1 output ([`crate::model::fusion`]) ends in its own nodes; its head is the 1:1 one.
    let fused = net.fusion().active();
    let out_name = &graph.nodes[out_id].name;
    let prefix = match out_name.strip_suffix(".to_file_layout") {
        Some(p) => p.to_string(),
        None if out_name == "fusion.1_1" => "seg_head_1_1".to_string(),
        None => return Ok(None),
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
    let head_spec = |prefix: &str| -> Result<Option<HeadSpec>> {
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
        Ok(Some(HeadSpec {
            input,
            dilations,
            conv0,
            conv1,
            conv2,
            conv_classes,
        }))
    };
    let Some(head) = head_spec(&prefix)? else {
        return Ok(None);
    };
    let mut fused_heads = Vec::new();
    if out_name == "fusion.1_1" {
        for t in &fused {
            let Some(h) = head_spec(&format!("seg_head_{}", t.scale.name()))? else {
                return Ok(None);
            };
            fused_heads.push(FusedHeadSpec {
                factor: t.scale.factor(),
                weight: t.weight,
                head: h,
            });
        }
    }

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
        // Unfused graphs stay readable by runtimes that predate fusion.
        version: if fused_heads.is_empty() {
            1
        } else {
            SPEC_VERSION
        },
        stem,
        head,
        fused: fused_heads,
        ranges: Vec::new(),
        int8_float: None,
    }))
}
