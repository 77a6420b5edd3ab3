//! Rewrites the ORT trunk into QDQ form (int8 weights, uint8 activations) so that ONNX Runtime fuses its
//! convolutions into QLinearConv, which MLAS runs with VNNI / AMX int8 instructions.
//!
//! The exporter measured each 2D tensor's range on calibration frames ([`super::Range`]); here every
//! tensor with a range (but those of the layers kept in float and the trunk's outputs, which the float
//! head reads) gets a QuantizeLinear -> DequantizeLinear pair, and every Conv that reads such a pair a
//! per-channel symmetric int8 weight and an int32 bias behind DequantizeLinear nodes. A Conv output read only by a
//! Relu is left alone: ORT folds the Relu into the quantization of its output. The graph stays valid
//! float ONNX at every edge, so unfused ops just run in float between the pairs.

use super::Range;
use crate::error::{bail, ensure, rejected, Context, Result};
use onnx_protobuf::attribute_proto::AttributeType;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::{AttributeProto, ModelProto, NodeProto, TensorProto};
use protobuf::{EnumOrUnknown, Message};
use std::collections::{HashMap, HashSet};

/// The layers kept in float for a graph that records no choice of its own (`NativeSpec::int8_float`,
/// which the exporter measures since): the encoder at 1:4 and 1:8 of the grid, and the 1:4 concat, which
/// carries `Encoder_block3`'s float output into `conv1_4`. On the models fine-tuned on real scans before
/// the exporter measured, these kept every scale >= 99.8% equal to float on 20 real frames; a model
/// trained longer needed more (99.59% at 1:2 with only these), hence the measured choice.
pub const DEFAULT_FLOAT: [&str; 4] = [
    "Encoder_block3",
    "Encoder_block4",
    "conv_out_scale_1_8",
    "cat_1_4",
];

/// The layer a tensor belongs to: its reference state-dict name up to the first `.` or `#`
/// (`Encoder_block2.1.relu#15` -> `Encoder_block2`), the unit in which layers are kept in float.
pub fn layer_of(tensor: &str) -> &str {
    tensor.split(['.', '#']).next().unwrap_or(tensor)
}

/// The layers of `ranges`, in graph order, each once: the candidates for keeping in float.
pub fn layers(ranges: &[Range]) -> Vec<String> {
    let mut seen = HashSet::new();
    ranges
        .iter()
        .map(|r| layer_of(&r.tensor))
        .filter(|l| seen.insert(*l))
        .map(str::to_string)
        .collect()
}

/// What [`int8_trunk`] changed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct QuantStats {
    /// Tensors given a Q/DQ pair.
    pub tensors: usize,
    /// Convolutions given int8 weights.
    pub convs: usize,
}

/// The QDQ form of the `trunk` model (as [`super::split::subgraph`] writes it), with the tensors of the
/// layers in `float` (see [`layer_of`]) left in float.
pub fn int8_trunk(
    trunk: &[u8],
    ranges: &[Range],
    float: &[impl AsRef<str>],
) -> Result<(Vec<u8>, QuantStats)> {
    let mut model = ModelProto::parse_from_bytes(trunk)
        .context("the ORT trunk is not a valid ONNX protobuf")?;
    for op in &mut model.opset_import {
        if op.domain.is_empty() && op.version < 13 {
            // Per-axis DequantizeLinear needs opset 13; the trunk's ops read the same there.
            op.version = 13;
        }
    }
    let graph = model
        .graph
        .as_mut()
        .ok_or_else(|| rejected!("the ONNX trunk holds no graph"))?;
    let range: HashMap<&str, &Range> = ranges.iter().map(|r| (r.tensor.as_str(), r)).collect();
    let float: HashSet<&str> = float.iter().map(|l| l.as_ref()).collect();
    let mut consumers: HashMap<String, Vec<String>> = HashMap::new();
    for n in &graph.node {
        for i in &n.input {
            consumers
                .entry(i.clone())
                .or_default()
                .push(n.op_type.clone());
        }
    }
    let inputs: HashSet<String> = graph.input.iter().map(|v| v.name.clone()).collect();
    let outputs: HashSet<String> = graph.output.iter().map(|v| v.name.clone()).collect();
    // Ranges that name none of the trunk's tensors come from another graph; keeping every layer in
    // float, by contrast, is a valid (if pointless) choice.
    let known: HashSet<&str> = graph
        .node
        .iter()
        .flat_map(|n| n.output.iter())
        .chain(graph.input.iter().map(|v| &v.name))
        .map(|s| s.as_str())
        .collect();
    ensure!(
        ranges.iter().any(|r| known.contains(r.tensor.as_str())),
        rejected!("no tensor of the ORT trunk has a calibrated range: the graph's lmsc.native ranges do not match \
         it; re-export with --calibrate"));
    let mut inits: HashMap<String, TensorProto> = std::mem::take(&mut graph.initializer)
        .into_iter()
        .map(|t| (t.name.clone(), t))
        .collect();

    // Which tensors get a Q/DQ pair, with (scale, zero point).
    let wanted = |name: &str, producer: Option<&str>| -> Option<(f32, u8)> {
        let r = range.get(name)?;
        if float.contains(layer_of(name)) {
            return None;
        }
        let read = consumers.get(name).map_or(&[][..], |v| &v[..]);
        // The trunk's outputs feed the native float head: a uint8 step there moved 0.4-0.6% of the
        // labels at 1:4 and 1:8 (real scans); kept in float, only the trunk's inner tensors round.
        if read.is_empty() || outputs.contains(name) {
            return None;
        }
        if producer == Some("Conv") && !read.is_empty() && read.iter().all(|op| op == "Relu") {
            return None;
        }
        Some(uint8_params(r.min, r.max))
    };

    let mut stats = QuantStats::default();
    let mut new_inits: Vec<TensorProto> = Vec::new();
    let mut nodes: Vec<NodeProto> = Vec::new();
    // Tensors read through a Q/DQ pair, with their scale: a Conv gets int8 weights only when its input is
    // one of them (ORT then fuses it into a QLinearConv); a Conv on a float input would only round its
    // weights and still run in float.
    let mut paired: HashMap<String, f32> = HashMap::new();
    // Graph inputs: pairs up front, consumers read the dequantized copy.
    let mut rename: HashMap<String, String> = HashMap::new();
    for name in graph.input.iter().map(|v| v.name.clone()) {
        if let Some((scale, zp)) = wanted(&name, None) {
            let dq = format!("{name}.dq");
            push_pair(&mut nodes, &mut new_inits, &name, &dq, scale, zp);
            paired.insert(dq.clone(), scale);
            rename.insert(name, dq);
            stats.tensors += 1;
        }
    }
    for mut node in std::mem::take(&mut graph.node) {
        for i in node.input.iter_mut() {
            if let Some(r) = rename.get(i.as_str()) {
                *i = r.clone();
            }
        }
        if node.op_type == "Conv" {
            // The input's scale: its own range (a graph input or a produced tensor with a pair).
            let x = node.input.first().cloned().unwrap_or_default();
            if let Some(&sx) = paired.get(x.as_str()) {
                quantize_conv(&mut node, &mut inits, &mut new_inits, &mut nodes, sx)?;
                stats.convs += 1;
            }
        }
        let produced: Vec<(usize, String)> = node
            .output
            .iter()
            .enumerate()
            .filter(|(_, o)| !inputs.contains(*o))
            .map(|(k, o)| (k, o.clone()))
            .collect();
        let op = node.op_type.clone();
        let mut pairs = Vec::new();
        for (k, out) in produced {
            if let Some((scale, zp)) = wanted(&out, Some(&op)) {
                let raw = format!("{out}.f32");
                node.output[k] = raw.clone();
                pairs.push((raw, out, scale, zp));
            }
        }
        nodes.push(node);
        for (raw, out, scale, zp) in pairs {
            push_pair(&mut nodes, &mut new_inits, &raw, &out, scale, zp);
            paired.insert(out, scale);
            stats.tensors += 1;
        }
    }
    // The float weights the int8 ones replaced would only make ORT warn about unused initializers.
    let read: HashSet<&str> = nodes
        .iter()
        .flat_map(|n| n.input.iter().map(|s| s.as_str()))
        .collect();
    let kept: Vec<TensorProto> = inits
        .into_values()
        .chain(new_inits)
        .filter(|t| read.contains(t.name.as_str()))
        .collect();
    graph.node = nodes;
    graph.initializer = kept;
    let bytes = model
        .write_to_bytes()
        .context("cannot serialize the int8 ORT trunk")?;
    Ok((bytes, stats))
}

/// Asymmetric uint8 parameters covering `[min(lo, 0), max(hi, 0)]`, as ONNX QuantizeLinear expects zero
/// to be exactly representable.
fn uint8_params(lo: f32, hi: f32) -> (f32, u8) {
    let (lo, hi) = (lo.min(0.0), hi.max(0.0));
    let scale = if hi > lo { (hi - lo) / 255.0 } else { 1.0 };
    let zp = (-lo / scale).round().clamp(0.0, 255.0) as u8;
    (scale, zp)
}

/// `input -> QuantizeLinear -> DequantizeLinear -> output`.
fn push_pair(
    nodes: &mut Vec<NodeProto>,
    inits: &mut Vec<TensorProto>,
    input: &str,
    output: &str,
    scale: f32,
    zp: u8,
) {
    let (s, z, q) = (
        format!("{output}.scale"),
        format!("{output}.zp"),
        format!("{output}.q"),
    );
    inits.push(tensor_f32(&s, &[], &[scale]));
    inits.push(raw_tensor(&z, &[], DataType::UINT8, vec![zp]));
    nodes.push(node("QuantizeLinear", &[input, &s, &z], &q, None));
    nodes.push(node("DequantizeLinear", &[&q, &s, &z], output, None));
}

/// Replaces a Conv's float weight and bias by int8 / int32 initializers behind DequantizeLinear.
fn quantize_conv(
    conv: &mut NodeProto,
    inits: &mut HashMap<String, TensorProto>,
    new_inits: &mut Vec<TensorProto>,
    nodes: &mut Vec<NodeProto>,
    x_scale: f32,
) -> Result<()> {
    let w_name = conv
        .input
        .get(1)
        .cloned()
        .ok_or_else(|| rejected!("a Conv without a weight"))?;
    let w = inits
        .get(&w_name)
        .ok_or_else(|| rejected!("Conv weight {w_name:?} is not an initializer"))?;
    let dims = w.dims.clone();
    let wv = floats(w)?;
    let m = *dims
        .first()
        .ok_or_else(|| rejected!("a Conv weight without dimensions"))? as usize;
    ensure!(
        m > 0 && wv.len() % m == 0,
        rejected!("Conv weight {w_name:?} has a bad shape {dims:?}")
    );
    let per = wv.len() / m;
    let mut w_scale = vec![0f32; m];
    let mut wq = vec![0u8; wv.len()];
    for c in 0..m {
        let row = &wv[c * per..(c + 1) * per];
        let amax = row.iter().fold(0f32, |a, v| a.max(v.abs()));
        let s = if amax > 0.0 { amax / 127.0 } else { 1.0 };
        w_scale[c] = s;
        for (q, v) in wq[c * per..(c + 1) * per].iter_mut().zip(row) {
            *q = ((v / s).round().clamp(-127.0, 127.0) as i8) as u8;
        }
    }
    conv.input[1] = dequantized_const(
        nodes,
        new_inits,
        &format!("{w_name}.int8"),
        (&dims, DataType::INT8, wq),
        &w_scale,
        vec![0; m],
    );

    if let Some(b_name) = conv.input.get(2).cloned().filter(|b| !b.is_empty()) {
        let b = inits
            .get(&b_name)
            .ok_or_else(|| rejected!("Conv bias {b_name:?} is not an initializer"))?;
        let bv = floats(b)?;
        ensure!(
            bv.len() == m,
            rejected!(
                "Conv bias {b_name:?} has {} values for {m} channels",
                bv.len()
            )
        );
        let b_scale: Vec<f32> = w_scale.iter().map(|s| s * x_scale).collect();
        let bq: Vec<u8> = bv
            .iter()
            .zip(&b_scale)
            .flat_map(|(v, s)| ((v / s).round() as i32).to_le_bytes())
            .collect();
        conv.input[2] = dequantized_const(
            nodes,
            new_inits,
            &format!("{b_name}.int32"),
            (&[m as i64], DataType::INT32, bq),
            &b_scale,
            vec![0; 4 * m],
        );
    }
    Ok(())
}

/// A quantized constant `name` (`dims`, element type, little-endian bytes) behind a per-axis-0
/// DequantizeLinear with `scale` and zero points `zp` (bytes of the same type); returns the float name.
fn dequantized_const(
    nodes: &mut Vec<NodeProto>,
    inits: &mut Vec<TensorProto>,
    name: &str,
    (dims, elem, raw): (&[i64], DataType, Vec<u8>),
    scale: &[f32],
    zp: Vec<u8>,
) -> String {
    let (s, z) = (format!("{name}.scale"), format!("{name}.zp"));
    let channels = [scale.len() as i64];
    inits.push(raw_tensor(name, dims, elem, raw));
    inits.push(tensor_f32(&s, &channels, scale));
    inits.push(raw_tensor(&z, &channels, elem, zp));
    let out = format!("{name}.dq");
    nodes.push(node("DequantizeLinear", &[name, &s, &z], &out, Some(0)));
    out
}

fn raw_tensor(name: &str, dims: &[i64], elem: DataType, raw: Vec<u8>) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: elem as i32,
        raw_data: raw,
        ..Default::default()
    }
}

pub(crate) fn floats(t: &TensorProto) -> Result<Vec<f32>> {
    if t.data_type != DataType::FLOAT as i32 {
        bail!(rejected!("initializer {:?} is not float", t.name));
    }
    if !t.float_data.is_empty() {
        return Ok(t.float_data.clone());
    }
    ensure!(
        t.raw_data.len().is_multiple_of(4),
        rejected!(
            "initializer {:?} holds {} bytes, not whole floats",
            t.name,
            t.raw_data.len()
        )
    );
    Ok(t.raw_data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

fn tensor_f32(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    raw_tensor(
        name,
        dims,
        DataType::FLOAT,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

fn node(op: &str, inputs: &[&str], output: &str, axis: Option<i64>) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name: format!("{output}.{op}"),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        attribute: axis
            .map(|a| AttributeProto {
                name: "axis".into(),
                type_: EnumOrUnknown::new(AttributeType::INT),
                i: a,
                ..Default::default()
            })
            .into_iter()
            .collect(),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_is_exact_and_relu_ranges_have_zero_point_zero() {
        for (lo, hi) in [
            (0.0, 6.0),
            (-1.5, 3.0),
            (0.2, 4.0),
            (-2.0, -0.5),
            (0.0, 0.0),
        ] {
            let (s, zp) = uint8_params(lo, hi);
            assert!(s > 0.0);
            // 0.0 quantizes to exactly the zero point, and the range ends stay within 0..=255.
            let q = |v: f32| (v / s).round() + zp as f32;
            assert_eq!(q(0.0), zp as f32);
            assert!(
                (0.0..=255.5).contains(&q(lo.min(0.0))) && (0.0..=255.5).contains(&q(hi.max(0.0)))
            );
        }
        // ReLU outputs: ORT folds the ReLU into the quantization only with zero point 0.
        assert_eq!(uint8_params(0.0, 6.0).1, 0);
        assert_eq!(uint8_params(0.3, 6.0).1, 0);
    }

    /// `x -> Conv a -> Encoder_block3.c -> Conv b -> Relu -> Conv c -> out`, every tensor calibrated.
    fn chain() -> (Vec<u8>, Vec<Range>) {
        let conv = |x: &str, w: &str, y: &str| NodeProto {
            input: vec![x.into(), w.into()],
            ..node("Conv", &[], y, None)
        };
        let value = |name: &str| onnx_protobuf::ValueInfoProto {
            name: name.into(),
            ..Default::default()
        };
        let graph = onnx_protobuf::GraphProto {
            node: vec![
                conv("x", "a.w", "Encoder_block3.c#1"),
                conv("Encoder_block3.c#1", "b.w", "b#2"),
                node("Relu", &["b#2"], "b.relu#3", None),
                conv("b.relu#3", "c.w", "c#4"),
            ],
            initializer: ["a.w", "b.w", "c.w"]
                .iter()
                .map(|w| tensor_f32(w, &[2, 1, 1, 1], &[0.5, -0.25]))
                .collect(),
            input: vec![value("x")],
            output: vec![value("c#4")],
            ..Default::default()
        };
        let model = ModelProto {
            graph: protobuf::MessageField::some(graph),
            ..Default::default()
        };
        let ranges = ["x", "Encoder_block3.c#1", "b#2", "b.relu#3", "c#4"]
            .iter()
            .map(|t| Range {
                tensor: t.to_string(),
                min: -1.0,
                max: 2.0,
            })
            .collect();
        (model.write_to_bytes().unwrap(), ranges)
    }

    #[test]
    fn only_convolutions_on_quantized_inputs_get_int8_weights() {
        let (bytes, ranges) = chain();
        let (q, stats) = int8_trunk(&bytes, &ranges, &["Encoder_block3"]).unwrap();
        // Pairs on the graph input and the Relu's output; not on the float-kept tensor, the Conv output
        // that only a Relu reads, or the graph output.
        assert_eq!(
            stats,
            QuantStats {
                tensors: 2,
                convs: 2
            }
        );
        let g = ModelProto::parse_from_bytes(&q).unwrap().graph.unwrap();
        let weight_of = |out: &str| {
            let n = g
                .node
                .iter()
                .find(|n| n.output.iter().any(|o| o.starts_with(out)))
                .unwrap();
            n.input[1].clone()
        };
        assert_eq!(weight_of("Encoder_block3.c#1"), "a.w.int8.dq");
        // Conv b reads a float tensor: rounding its weights would cost accuracy and buy no QLinearConv.
        assert_eq!(weight_of("b#2"), "b.w");
        assert_eq!(weight_of("c#4"), "c.w.int8.dq");
        assert!(g.initializer.iter().any(|t| t.name == "b.w"));
        assert!(!g.initializer.iter().any(|t| t.name == "a.w"));
    }

    #[test]
    fn layers_kept_in_float_get_no_pairs_and_no_int8_weights() {
        let (bytes, ranges) = chain();
        assert_eq!(layers(&ranges), ["x", "Encoder_block3", "b", "c"]);
        assert_eq!(layer_of("Encoder_block2.1.relu#15"), "Encoder_block2");
        // Nothing in float: the Conv output read by Conv b gets a pair, so b gets int8 weights too.
        let none: [&str; 0] = [];
        let (_, all) = int8_trunk(&bytes, &ranges, &none).unwrap();
        assert_eq!(
            all,
            QuantStats {
                tensors: 3,
                convs: 3
            }
        );
        // Layer b in float: its Relu output keeps no pair, so Conv c stays float as well.
        let (_, b) = int8_trunk(&bytes, &ranges, &["Encoder_block3", "b"]).unwrap();
        assert_eq!(
            b,
            QuantStats {
                tensors: 1,
                convs: 1
            }
        );
        // Every layer in float is a valid choice: the trunk stays float.
        let (_, f) = int8_trunk(&bytes, &ranges, &layers(&ranges)).unwrap();
        assert_eq!(f, QuantStats::default());
    }

    #[test]
    fn ranges_that_match_no_tensor_are_an_error() {
        let model = ModelProto::default();
        let bytes = model.write_to_bytes().unwrap();
        assert!(int8_trunk(&bytes, &[], &DEFAULT_FLOAT).is_err());
        let r = [Range {
            tensor: "nowhere".into(),
            min: 0.0,
            max: 1.0,
        }];
        let m = ModelProto {
            graph: protobuf::MessageField::some(Default::default()),
            ..Default::default()
        };
        let err = int8_trunk(&m.write_to_bytes().unwrap(), &r, &DEFAULT_FLOAT).unwrap_err();
        assert!(err.to_string().contains("--calibrate"), "{err}");
    }
}
