//! One lowering rule per [`Op`](crate::model::graph::Op): each function emits the ONNX nodes of one
//! IR node and returns the value it produces, with its layout. The walk that calls them is
//! [`super::lower_with_native`].

use super::fold::{param, to_f32, Conv3dWeights};
use super::{Conv3dLowering, Layout, LowerOptions, Val, INPUT, LABELS, LOGITS};
use crate::export::proto::{attr_float, attr_int, attr_ints, GraphBuilder};
use crate::export::zfold::{self, Folded, FoldedConv, PadCache, ZOrder};
use crate::model::graph::BN_EPS;
use crate::model::Net;
use anyhow::{bail, ensure, Context, Result};
use onnx_protobuf::tensor_proto::DataType;

/// A 2D weight and bias of `hint`, read from the checkpoint and stored as initializers.
fn weight_and_bias(
    b: &mut GraphBuilder,
    net: &Net,
    hint: &str,
    weight_shape: &[usize],
    cout: usize,
) -> Result<(String, String)> {
    let p = |leaf: &str, shape: &[usize]| param(net, &format!("{hint}.{leaf}"), shape);
    let w = b.f32_tensor(
        &format!("{hint}.weight"),
        weight_shape,
        &to_f32(&p("weight", weight_shape)?),
    );
    let bias = b.f32_tensor(
        &format!("{hint}.bias"),
        &[cout],
        &to_f32(&p("bias", &[cout])?),
    );
    Ok((w, bias))
}

/// `Op::Input`: the uint8 occupancy grid, cast to float.
pub(super) fn input(b: &mut GraphBuilder, hint: &str) -> Val {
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

/// `Op::HeightToChannels`: `[B, X, Y, Z]` -> the bird's-eye image `[B, Z, X, Y]`.
pub(super) fn height_to_channels(b: &mut GraphBuilder, hint: &str, x: &Val) -> Result<Val> {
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
    Ok(Val {
        name,
        layout: Layout::Bev,
    })
}

/// `Op::Conv2d`.
pub(super) fn conv2d(
    b: &mut GraphBuilder,
    net: &Net,
    hint: &str,
    x: &Val,
    (cin, cout, k, pad): (usize, usize, usize, usize),
) -> Result<Val> {
    ensure!(x.layout == Layout::Bev, "{hint}: Conv2d expects a 2D map");
    let (w, bias) = weight_and_bias(b, net, hint, &[cout, cin, k, k], cout)?;
    let name = b.node(
        "Conv",
        hint,
        &[&x.name, &w, &bias],
        vec![
            attr_ints("kernel_shape", &[k as i64; 2]),
            attr_ints("pads", &[pad as i64; 4]),
        ],
    );
    Ok(Val {
        name,
        layout: Layout::Bev,
    })
}

/// `Op::ConvTranspose2d`. ONNX and PyTorch share the `[cin, cout, k, k]` weight layout and the output
/// size rule, so the weights go in as they are.
pub(super) fn conv_transpose2d(
    b: &mut GraphBuilder,
    net: &Net,
    hint: &str,
    x: &Val,
    (cin, cout, k, stride, pad): (usize, usize, usize, usize, usize),
) -> Result<Val> {
    ensure!(
        x.layout == Layout::Bev,
        "{hint}: ConvTranspose2d expects a 2D map"
    );
    let (w, bias) = weight_and_bias(b, net, hint, &[cin, cout, k, k], cout)?;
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
    Ok(Val {
        name,
        layout: Layout::Bev,
    })
}

/// `Op::MaxPool2d`: a `k`x`k` pool with stride `k`.
pub(super) fn max_pool2d(b: &mut GraphBuilder, hint: &str, x: &Val, k: usize) -> Result<Val> {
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
    Ok(Val {
        name,
        layout: Layout::Bev,
    })
}

/// `Op::Relu`, in whatever layout its input has.
pub(super) fn relu(b: &mut GraphBuilder, hint: &str, x: &Val) -> Val {
    let layout = x.layout.clone();
    let name = b.node("Relu", hint, &[&x.name], vec![]);
    Val { name, layout }
}

/// `Op::Concat` of 2D maps along channels.
pub(super) fn concat(b: &mut GraphBuilder, hint: &str, ins: &[&Val]) -> Result<Val> {
    ensure!(
        ins.iter().all(|v| v.layout == Layout::Bev),
        "{hint}: Concat is lowered for 2D maps only"
    );
    let names: Vec<&str> = ins.iter().map(|v| v.name.as_str()).collect();
    let name = b.node("Concat", hint, &names, vec![attr_int("axis", 1)]);
    Ok(Val {
        name,
        layout: Layout::Bev,
    })
}

/// `Op::Add`. Two z-folded volumes in different orders or groupings are first brought to one (natural
/// order when the orders differ); `shape` is the IR shape `[1, C, Z, X, Y]` of the sum.
pub(super) fn add(
    b: &mut GraphBuilder,
    hint: &str,
    x: &Val,
    y: &Val,
    shape: &[usize],
) -> Result<Val> {
    match (x.folded(), y.folded()) {
        (Some(fx), Some(fy)) if fx.order != fy.order || fx.group != fy.group => {
            let (c, z, xy) = (shape[1], shape[2], (shape[3], shape[4]));
            let (fx, fy) = if fx.order != fy.order {
                (
                    zfold::to_natural(b, hint, &fx, z, c, xy)?,
                    zfold::to_natural(b, hint, &fy, z, c, xy)?,
                )
            } else {
                (
                    zfold::regroup(b, hint, &fx, 1, c, xy),
                    zfold::regroup(b, hint, &fy, 1, c, xy),
                )
            };
            let name = b.node("Add", hint, &[&fx.name, &fy.name], vec![]);
            Ok(Val::from(Folded { name, ..fx }))
        }
        _ => {
            let (lx, ly) = (&x.layout, &y.layout);
            ensure!(lx == ly, "{hint}: Add of values in different layouts");
            let layout = lx.clone();
            let name = b.node("Add", hint, &[&x.name, &y.name], vec![]);
            Ok(Val { name, layout })
        }
    }
}

/// `Op::ChannelsToHeight`: a 2D map becomes the head's volume; `shape` is its IR shape `[1, 1, Z, X, Y]`.
pub(super) fn channels_to_height(
    b: &mut GraphBuilder,
    hint: &str,
    x: &Val,
    shape: &[usize],
    opts: &LowerOptions,
) -> Result<Val> {
    ensure!(
        x.layout == Layout::Bev,
        "{hint}: ChannelsToHeight expects a 2D map"
    );
    Ok(match opts.conv3d {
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
            let dims = b.i64_tensor(
                &format!("{hint}.shape"),
                &[-1, 1, shape[3] as i64, shape[4] as i64],
            );
            let name = b.node("Reshape", hint, &[&x.name, &dims], vec![]);
            Val {
                name,
                layout: Layout::Folded {
                    order: ZOrder::natural(shape[2]),
                    group: 1,
                },
            }
        }
    })
}

/// `Op::BatchNorm3d` not folded into a convolution. Channels are axis 1 in both head layouts, so ONNX
/// BatchNormalization applies as is.
pub(super) fn batch_norm3d(
    b: &mut GraphBuilder,
    net: &Net,
    hint: &str,
    x: &Val,
    c: usize,
) -> Result<Val> {
    let layout = x.layout.clone();
    let ins: Vec<String> = ["weight", "bias", "running_mean", "running_var"]
        .iter()
        .map(|leaf| -> Result<String> {
            let v = param(net, &format!("{hint}.{leaf}"), &[c])?;
            Ok(b.f32_tensor(&format!("{hint}.{leaf}"), &[c], &to_f32(&v)))
        })
        .collect::<Result<_>>()?;
    let name = b.node(
        "BatchNormalization",
        hint,
        &[&x.name, &ins[0], &ins[1], &ins[2], &ins[3]],
        vec![attr_float("epsilon", BN_EPS as f32)],
    );
    Ok(Val { name, layout })
}

/// `Op::VolumeToFileLayout` at the graph output: emits `logits` (file layout) and `labels` from the
/// head's logits `x` (shape `[1, K, Z, X, Y]` in IR terms). The arg-max runs on the head's own layout
/// so `labels` never waits for the big transpose.
pub(super) fn output_heads(b: &mut GraphBuilder, hint: &str, x: &Val, s: &[usize]) -> Result<()> {
    let z = s[2] as i64;
    let (xs, ys) = (s[3] as i64, s[4] as i64);
    // ArgMax needs the classes alone on axis 1: natural order, one height per batch item.
    let logits = natural_logits(b, hint, x, s)?;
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
    file_logits(b, hint, &logits, &x.layout, s, Some(LOGITS))?;
    match x.layout {
        // classes [B, Z, X, Y] -> [B, X, Y, Z].
        Layout::Volume => {
            b.node_named(
                "Transpose",
                hint,
                &[&classes],
                vec![attr_ints("perm", &[0, 2, 3, 1])],
                Some(LABELS),
            );
        }
        // classes [B*Z, X, Y] -> [B, X, Y, Z].
        _ => {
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
    }
    Ok(())
}

/// `Op::VolumeToFileLayout` inside the graph (a head the fused 1:1 output reads): the logits
/// `[B, K, X, Y, Z]`.
pub(super) fn to_file_layout(
    b: &mut GraphBuilder,
    hint: &str,
    x: &Val,
    s: &[usize],
) -> Result<Val> {
    let logits = natural_logits(b, hint, x, s)?;
    let name = file_logits(b, hint, &logits, &x.layout, s, None)?;
    Ok(Val {
        name,
        layout: Layout::File,
    })
}

/// The head's logits with the classes alone on axis 1: as they are for a volume, in natural z order
/// for a z-folded one.
fn natural_logits(b: &mut GraphBuilder, hint: &str, x: &Val, s: &[usize]) -> Result<String> {
    Ok(match x.folded() {
        Some(f) => zfold::to_natural(b, hint, &f, s[2], s[1], (s[3], s[4]))?.name,
        None => x.name.clone(),
    })
}

/// [`natural_logits`] (of a value in `layout`) transposed to file layout `[B, K, X, Y, Z]`.
fn file_logits(
    b: &mut GraphBuilder,
    hint: &str,
    logits: &str,
    layout: &Layout,
    s: &[usize],
    out: Option<&str>,
) -> Result<String> {
    let (k, z, xs, ys) = (s[1] as i64, s[2] as i64, s[3] as i64, s[4] as i64);
    Ok(match layout {
        // [B, K, Z, X, Y] -> [B, K, X, Y, Z].
        Layout::Volume => b.node_named(
            "Transpose",
            hint,
            &[logits],
            vec![attr_ints("perm", &[0, 1, 3, 4, 2])],
            out,
        ),
        // [B*Z, K, X, Y] = [B, Z, K, X, Y] -> [B, K, X, Y, Z].
        Layout::Folded { .. } => {
            let shape = b.i64_tensor(&format!("{hint}.shape"), &[-1, z, k, xs, ys]);
            let l5 = b.node("Reshape", hint, &[logits, &shape], vec![]);
            b.node_named(
                "Transpose",
                hint,
                &[&l5],
                vec![attr_ints("perm", &[0, 2, 3, 4, 1])],
                out,
            )
        }
        other => bail!("{hint}: logits in layout {other:?}, expected a head volume"),
    })
}

/// `Op::LogSoftmax` over the classes of file-layout logits.
pub(super) fn log_softmax(b: &mut GraphBuilder, hint: &str, x: &Val) -> Result<Val> {
    ensure!(
        x.layout == Layout::File,
        "{hint}: LogSoftmax is lowered for file-layout logits"
    );
    let name = b.node("LogSoftmax", hint, &[&x.name], vec![attr_int("axis", 1)]);
    Ok(Val {
        name,
        layout: Layout::File,
    })
}

/// `Op::Scale`: a multiplication by a scalar initializer.
pub(super) fn scale(b: &mut GraphBuilder, hint: &str, x: &Val, by: f32) -> Val {
    let c = b.f32_tensor(&format!("{hint}.by"), &[], &[by]);
    let name = b.node("Mul", hint, &[&x.name, &c], vec![]);
    Val {
        name,
        layout: x.layout.clone(),
    }
}

/// `Op::AddUpsampled`: `a + nearest_upsample(c)` on file-layout volumes, the upsampling as
/// Reshape `[N, K, X', 1, Y', 1, Z', 1]` -> Expand (x factor on the unit axes) -> Reshape; `fine` is the
/// IR shape `[1, K, X, Y, Z]` of `a`.
pub(super) fn add_upsampled(
    b: &mut GraphBuilder,
    hint: &str,
    a: &Val,
    c: &Val,
    factor: usize,
    fine: &[usize],
) -> Result<Val> {
    ensure!(
        a.layout == Layout::File && c.layout == Layout::File,
        "{hint}: AddUpsampled is lowered for file-layout volumes"
    );
    let f = factor as i64;
    let (x, y, z) = (fine[2] as i64, fine[3] as i64, fine[4] as i64);
    let split = b.i64_tensor(
        &format!("{hint}.split"),
        &[0, 0, x / f, 1, y / f, 1, z / f, 1],
    );
    let s8 = b.node("Reshape", hint, &[&c.name, &split], vec![]);
    let rep = b.i64_tensor(&format!("{hint}.repeat"), &[1, 1, 1, f, 1, f, 1, f]);
    let e = b.node("Expand", hint, &[&s8, &rep], vec![]);
    let merge = b.i64_tensor(&format!("{hint}.merge"), &[0, 0, x, y, z]);
    let up = b.node("Reshape", hint, &[&e, &merge], vec![]);
    let name = b.node("Add", hint, &[&a.name, &up], vec![]);
    Ok(Val {
        name,
        layout: Layout::File,
    })
}

/// The graph outputs from file-layout scores that are not a head's own (the fused 1:1 output):
/// `logits` as they are, `labels` their arg-max.
pub(super) fn file_outputs(b: &mut GraphBuilder, hint: &str, x: &Val) -> Result<()> {
    ensure!(
        x.layout == Layout::File,
        "{hint}: the graph output is not a file-layout volume"
    );
    b.node_named("Identity", hint, &[&x.name], vec![], Some(LOGITS));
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
    b.node_named(
        "Cast",
        hint,
        &[&argmax],
        vec![attr_int("to", DataType::UINT8 as i64)],
        Some(LABELS),
    );
    Ok(())
}

/// Lowers one Conv3d (weights already folded). `shapes` are the IR shapes `[1, C, Z, X, Y]` of its input
/// and output; `natural` asks the as-conv2d lowering for an output in natural z order.
#[allow(clippy::too_many_arguments)]
pub(super) fn conv3d(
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
