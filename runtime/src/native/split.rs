//! Cuts the part ONNX Runtime still runs out of an exported graph: the nodes between the native stem's
//! output and the native head's input. The result is an ordinary ONNX model held in memory.

use crate::error::{bail, ensure, rejected, Context, Result};
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{dimension, Dimension};
use onnx_protobuf::{type_proto, ModelProto, TensorShapeProto, TypeProto, ValueInfoProto};
use protobuf::{Message, MessageField};
use std::collections::{HashMap, HashSet};

/// The subgraph computing the tensors `stops` (its outputs, in that order) from the tensors `starts` (each a new float input of the given
/// dims, where `None` is the batch axis), or from the original inputs when `starts` is empty; and the
/// starts it reads, in the order given (a start the walk never meets is not an input). Metadata is
/// dropped.
pub fn subgraph(
    model_bytes: &[u8],
    starts: &[(&str, &[Option<usize>])],
    stops: &[&str],
) -> Result<(Vec<u8>, Vec<String>)> {
    let mut model = ModelProto::parse_from_bytes(model_bytes)
        .context("the graph is not a valid ONNX protobuf")?;
    let graph = model
        .graph
        .as_mut()
        .ok_or_else(|| rejected!("the ONNX model holds no graph"))?;
    let producer: HashMap<&str, usize> = graph
        .node
        .iter()
        .enumerate()
        .flat_map(|(i, n)| n.output.iter().map(move |o| (o.as_str(), i)))
        .collect();
    let initializers: HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: HashSet<&str> = graph.input.iter().map(|v| v.name.as_str()).collect();
    ensure!(
        !stops.is_empty(),
        rejected!("a trunk needs at least one output")
    );
    for &stop in stops {
        ensure!(
            producer.contains_key(stop),
            rejected!(
                "no node produces tensor {stop:?} named by lmsc.native; re-export the models"
            )
        );
    }
    for &(s, _) in starts {
        ensure!(
            producer.contains_key(s),
            rejected!("no node produces tensor {s:?} named by lmsc.native; re-export the models")
        );
    }

    // Walk back from `stop`, cutting at the starts.
    let is_start = |t: &str| starts.iter().any(|&(s, _)| s == t);
    let mut reached: HashSet<String> = HashSet::new();
    let mut keep = vec![false; graph.node.len()];
    let mut used_inits = HashSet::new();
    let mut used_inputs = HashSet::new();
    let mut stack = stops.to_vec();
    let mut seen = HashSet::new();
    while let Some(t) = stack.pop() {
        if t.is_empty() || !seen.insert(t) {
            continue;
        }
        if is_start(t) {
            reached.insert(t.to_string());
            continue;
        }
        if initializers.contains(t) {
            used_inits.insert(t.to_string());
        } else if let Some(&i) = producer.get(t) {
            if !keep[i] {
                keep[i] = true;
                stack.extend(graph.node[i].input.iter().map(|s| s.as_str()));
            }
        } else if inputs.contains(t) {
            if !starts.is_empty() {
                let names: Vec<&str> = starts.iter().map(|&(s, _)| s).collect();
                bail!(rejected!("tensors {stops:?} depend on graph input {t:?} other than through {names:?}: the \
                     lmsc.native cut does not separate the graph; re-export the models"));
            }
            used_inputs.insert(t.to_string());
        } else {
            bail!(rejected!(
                "tensor {t:?} has no producer: the graph is malformed"
            ));
        }
    }

    let nodes = std::mem::take(&mut graph.node);
    graph.node = nodes
        .into_iter()
        .zip(&keep)
        .filter_map(|(n, &k)| k.then_some(n))
        .collect();
    graph.initializer.retain(|t| used_inits.contains(&t.name));
    graph.value_info.clear();
    let used: Vec<String> = starts
        .iter()
        .filter(|(s, _)| reached.contains(*s))
        .map(|(s, _)| s.to_string())
        .collect();
    if starts.is_empty() {
        graph.input.retain(|v| used_inputs.contains(&v.name));
    } else {
        graph.input = starts
            .iter()
            .filter(|(s, _)| reached.contains(*s))
            .map(|&(name, dims)| float_tensor(name, Some(dims)))
            .collect();
    }
    graph.output = stops.iter().map(|s| float_tensor(s, None)).collect();
    model.metadata_props.clear();
    let bytes = model
        .write_to_bytes()
        .context("cannot serialize the ONNX Runtime part of the graph")?;
    Ok((bytes, used))
}

fn float_tensor(name: &str, dims: Option<&[Option<usize>]>) -> ValueInfoProto {
    let shape = dims.map(|dims| TensorShapeProto {
        dim: dims
            .iter()
            .map(|d| Dimension {
                value: Some(match d {
                    Some(n) => dimension::Value::DimValue(*n as i64),
                    None => dimension::Value::DimParam("N".into()),
                }),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    });
    ValueInfoProto {
        name: name.into(),
        type_: MessageField::some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: DataType::FLOAT as i32,
                shape: shape.into(),
                ..Default::default()
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::NativeSpec;

    fn fixture(scale: &str) -> (Vec<u8>, NativeSpec) {
        let path = format!(
            "{}/../tests/fixtures/golden/lmsc_{scale}.onnx",
            env!("CARGO_MANIFEST_DIR")
        );
        let bytes = std::fs::read(&path).unwrap();
        let model = ModelProto::parse_from_bytes(&bytes).unwrap();
        let spec = model
            .metadata_props
            .iter()
            .find(|p| p.key == crate::native::METADATA_KEY)
            .map(|p| NativeSpec::parse(&p.value).unwrap())
            .unwrap();
        (bytes, spec)
    }

    /// Cut at Encoder_block1's output and its max-pool: the 1:8 trunk reads only the pooled map, the
    /// 1:1 trunk both (its decoder's skip connection reads the full-resolution map).
    #[test]
    #[cfg_attr(
        miri,
        ignore = "reads the golden ONNX fixtures from disk (Miri isolates the host) and parses their \
                  0.2-0.4 MB of protobuf several times: no unsafe code here, and slow interpreted"
    )]
    fn trunks_read_only_the_cut_tensors_they_need() {
        for (scale, want_full) in [("1_8", false), ("1_1", true)] {
            let (bytes, spec) = fixture(scale);
            let next = spec.stem.as_ref().and_then(|s| s.next.as_ref()).unwrap();
            let dims = [None, Some(8), Some(16), Some(16)];
            let pooled = [None, Some(8), Some(8), Some(8)];
            let starts = [
                (next.output.as_str(), &dims[..]),
                (next.pooled.as_str(), &pooled[..]),
            ];
            let (trunk, used) = subgraph(&bytes, &starts, &[&spec.head.input]).unwrap();
            let mut want = vec![];
            if want_full {
                want.push(next.output.clone());
            }
            want.push(next.pooled.clone());
            assert_eq!(used, want, "{scale}");
            let m = ModelProto::parse_from_bytes(&trunk).unwrap();
            let inputs: Vec<&str> = m.graph.input.iter().map(|v| v.name.as_str()).collect();
            assert_eq!(
                inputs,
                want.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
                "{scale}"
            );
            assert!(m.metadata_props.is_empty());
        }
    }

    #[test]
    #[cfg_attr(
        miri,
        ignore = "reads the golden ONNX fixtures from disk (Miri isolates the host) and parses their \
                  0.2-0.4 MB of protobuf several times: no unsafe code here, and slow interpreted"
    )]
    fn a_cut_that_does_not_separate_the_graph_is_an_error() {
        // At 1:1 the decoder also reads the full-resolution map, so the pool alone does not cut the
        // head off the input.
        let (bytes, spec) = fixture("1_1");
        let next = spec.stem.as_ref().and_then(|s| s.next.as_ref()).unwrap();
        let pooled = [None, Some(8), Some(8), Some(8)];
        let err = subgraph(
            &bytes,
            &[(next.pooled.as_str(), &pooled[..])],
            &[&spec.head.input],
        )
        .unwrap_err();
        assert!(err.to_string().contains("does not separate"), "{err}");
        let err = subgraph(
            &bytes,
            &[("no such tensor", &pooled[..])],
            &[&spec.head.input],
        )
        .unwrap_err();
        assert!(err.to_string().contains("re-export"), "{err}");
    }
}
