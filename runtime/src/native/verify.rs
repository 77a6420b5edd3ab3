//! Checks the kernels' weights, copied (BatchNorm-folded) into `lmsc.native`, against the graph's own
//! initializers at load. The two copies must be one model: an edit to either one would otherwise make
//! `--kernels native` and `--kernels onnx` silently compute different things.
//!
//! The stem and encoder convolutions are plain `Conv` nodes, compared element for element, as are head
//! convolutions exported as plain Conv3d. By default the head's 3D convolutions appear in the graph
//! z-folded (see the exporter's `zfold`): a 2D weight
//! `[|rel| * Cout, |S| * Cin, 3, 3]` holding the 3D weight at `(r, s)` where `s = r + kz * d - d`, zero
//! elsewhere. The fold's `rel` and `S` are not written down, so each is recovered by trying the few
//! layouts the fold can produce and accepting the one that reproduces the graph's weight exactly.

use super::quantize::floats;
use super::{Blob, NativeSpec};
use crate::error::{bail, ensure, rejected, Result};
use onnx_protobuf::{GraphProto, NodeProto, TensorProto};
use std::collections::{HashMap, HashSet};

/// Relative tolerance: both copies are the same f64 weights rounded to f32, so they agree to the bit;
/// this only absorbs a re-encoding that rounds differently.
const TOLERANCE: f32 = 1e-6;

/// Refuses a spec whose weights are not the graph's.
pub fn against_graph(graph: &GraphProto, spec: &NativeSpec) -> Result<()> {
    let g = Index::new(graph);
    let named = spec
        .stem
        .iter()
        .flat_map(|s| {
            std::iter::once(&s.output).chain(s.next.iter().flat_map(|n| [&n.output, &n.pooled]))
        })
        .chain([&spec.head.input])
        .chain(spec.fused.iter().map(|f| &f.head.input));
    for t in named {
        ensure!(
            g.producer.contains_key(t.as_str()),
            rejected!("no node produces tensor {t:?} named by lmsc.native; re-export the models")
        );
    }
    if let Some(stem) = &spec.stem {
        let conv = g.conv_feeding(&stem.output)?;
        g.same_conv2d(conv, &stem.conv, "stem.conv")?;
        if let Some(next) = &stem.next {
            let conv = g.conv_feeding(&next.output)?;
            g.same_conv2d(conv, &next.conv, "stem.next.conv")?;
        }
    }
    same_head(&g, &spec.head, "head")?;
    for (i, f) in spec.fused.iter().enumerate() {
        same_head(&g, &f.head, &format!("fused.{i}.head"))?;
    }
    Ok(())
}

/// The head convolutions `h` describes against those the graph runs after `h.input`.
fn same_head(g: &Index<'_>, h: &super::HeadSpec, what: &str) -> Result<()> {
    ensure!(
        g.producer.contains_key(h.input.as_str()),
        rejected!(
            "no node produces tensor {:?} named by lmsc.native; re-export the models",
            h.input
        )
    );
    let convs = g.convs_after(&h.input);
    let mut expected: Vec<(&Blob, usize, String)> = vec![(&h.conv0, 1, format!("{what}.conv0"))];
    for (i, &d) in h.dilations.iter().enumerate() {
        let (Some(c1), Some(c2)) = (h.conv1.get(i), h.conv2.get(i)) else {
            bail!(rejected!(
                "lmsc.native: {what} branch {i} lacks conv1 or conv2"
            ));
        };
        expected.push((c1, d, format!("{what}.conv1.{i}")));
        expected.push((c2, d, format!("{what}.conv2.{i}")));
    }
    expected.push((&h.conv_classes, 1, format!("{what}.conv_classes")));
    ensure!(
        convs.len() == expected.len(),
        rejected!(
            "lmsc.native describes a head of {} convolutions, but the graph has {} after {:?}",
            expected.len(),
            convs.len(),
            h.input
        )
    );
    for (conv, (blob, d, what)) in convs.into_iter().zip(expected) {
        g.same_folded_conv3d(conv, blob, d, &what)?;
    }
    Ok(())
}

struct Index<'a> {
    nodes: &'a [NodeProto],
    producer: HashMap<&'a str, usize>,
    inits: HashMap<&'a str, &'a TensorProto>,
}

/// One initializer's floats and dims.
struct Weights {
    name: String,
    dims: Vec<usize>,
    values: Vec<f32>,
}

impl<'a> Index<'a> {
    fn new(graph: &'a GraphProto) -> Index<'a> {
        Index {
            nodes: &graph.node,
            producer: graph
                .node
                .iter()
                .enumerate()
                .flat_map(|(i, n)| n.output.iter().map(move |o| (o.as_str(), i)))
                .collect(),
            inits: graph
                .initializer
                .iter()
                .map(|t| (t.name.as_str(), t))
                .collect(),
        }
    }

    /// The `Conv` whose output reaches `tensor` through activations only.
    fn conv_feeding(&self, tensor: &str) -> Result<&'a NodeProto> {
        let mut t = tensor;
        for _ in 0..4 {
            let node = self
                .producer
                .get(t)
                .map(|&i| &self.nodes[i])
                .ok_or_else(|| rejected!("no node produces {t:?}, which lmsc.native names"))?;
            match node.op_type.as_str() {
                "Conv" => return Ok(node),
                "Relu" | "Identity" => t = node.input.first().map_or("", |s| s.as_str()),
                op => {
                    bail!(rejected!(
                        "{tensor:?} comes from a {op}, not the convolution lmsc.native describes"
                    ))
                }
            }
        }
        bail!(rejected!("no convolution found before {tensor:?}"))
    }

    /// Every `Conv` computed from `tensor`, in graph (topological) order.
    fn convs_after(&self, tensor: &str) -> Vec<&'a NodeProto> {
        let mut reached: HashSet<&str> = HashSet::from([tensor]);
        let mut convs = Vec::new();
        for n in self.nodes {
            // A head's input may also feed the decoder (a fused coarse head's does), which leaves it
            // through a transposed convolution: only the head is followed.
            if n.op_type != "ConvTranspose" && n.input.iter().any(|i| reached.contains(i.as_str()))
            {
                reached.extend(n.output.iter().map(|o| o.as_str()));
                if n.op_type == "Conv" {
                    convs.push(n);
                }
            }
        }
        convs
    }

    /// Input `k` of `node` as an initializer.
    fn weights(&self, node: &NodeProto, k: usize) -> Result<Weights> {
        let name = node
            .input
            .get(k)
            .ok_or_else(|| rejected!("convolution {:?} has no input {k}", node.name))?;
        let t = self
            .inits
            .get(name.as_str())
            .ok_or_else(|| rejected!("{name:?} is not an initializer of the graph"))?;
        Ok(Weights {
            name: name.clone(),
            dims: t.dims.iter().map(|&d| d.max(0) as usize).collect(),
            values: floats(t)?,
        })
    }

    fn same_conv2d(&self, conv: &NodeProto, blob: &Blob, what: &str) -> Result<()> {
        let b = blob.decode(what)?;
        let (w, bias) = (self.weights(conv, 1)?, self.weights(conv, 2)?);
        ensure!(
            w.dims == b.shape,
            rejected!(
                "lmsc.native {what} is {:?}, the graph's {} is {:?}",
                b.shape,
                w.name,
                w.dims
            )
        );
        compare(&b.weight, &w.values, what, &w.name)?;
        compare(&b.bias, &bias.values, &format!("{what} bias"), &bias.name)
    }

    fn same_folded_conv3d(
        &self,
        conv: &NodeProto,
        blob: &Blob,
        d: usize,
        what: &str,
    ) -> Result<()> {
        let b = blob.decode(what)?;
        let (w, bias) = (self.weights(conv, 1)?, self.weights(conv, 2)?);
        let &[cout, cin, 3, 3, 3] = &b.shape[..] else {
            bail!(rejected!(
                "lmsc.native {what} is {:?}, not a 3x3x3 convolution",
                b.shape
            ));
        };
        if w.dims == b.shape {
            // Exported as a plain Conv3d (no z-folding).
            compare(&b.weight, &w.values, what, &w.name)?;
            return compare(&b.bias, &bias.values, &format!("{what} bias"), &bias.name);
        }
        let &[rows, cols, 3, 3] = &w.dims[..] else {
            bail!(rejected!(
                "the graph's {} is {:?}, not the 2D form of {what}",
                w.name,
                w.dims
            ));
        };
        ensure!(
            rows % cout == 0 && cols % cin == 0 && bias.values.len() == rows,
            rejected!(
                "the graph's {} ({:?}) cannot hold {what} ({:?}) z-folded",
                w.name,
                w.dims,
                b.shape
            )
        );
        let (groups, inputs) = (rows / cout, cols / cin);
        for r in 0..groups {
            compare(
                &b.bias,
                &bias.values[r * cout..(r + 1) * cout],
                &format!("{what} bias"),
                &bias.name,
            )?;
        }
        let taps = [-(d as i64), 0, d as i64];
        let mut rels: Vec<Vec<i64>> = vec![(0..groups as i64).collect()];
        if groups == 2 && d > 1 {
            rels.push(vec![0, d as i64]);
        }
        for rel in &rels {
            let mut reach: Vec<i64> = rel
                .iter()
                .flat_map(|r| taps.iter().map(move |t| r + t))
                .collect();
            reach.sort_unstable();
            reach.dedup();
            for offsets in combinations(&reach, inputs) {
                if folds_to(&b.weight, [cout, cin], rel, &offsets, &taps, &w.values) {
                    return Ok(());
                }
            }
        }
        bail!(rejected!(
            "lmsc.native {what} differs from the graph's {}: the two copies of the model disagree \
             (one of them was edited); re-export the graph, or open it with --kernels onnx",
            w.name
        ))
    }
}

/// Whether the 3D weight `w3` (`[cout, cin, 3, 3, 3]`) folded with output heights `rel` and input
/// offsets `offsets` is `w2` (`[|rel| * cout, |offsets| * cin, 3, 3]`).
fn folds_to(
    w3: &[f32],
    [cout, cin]: [usize; 2],
    rel: &[i64],
    offsets: &[i64],
    taps: &[i64; 3],
    w2: &[f32],
) -> bool {
    let ns = offsets.len();
    for (ri, &r) in rel.iter().enumerate() {
        for (si, &s) in offsets.iter().enumerate() {
            let kz = taps.iter().position(|&t| r + t == s);
            for o in 0..cout {
                for i in 0..cin {
                    let dst = ((ri * cout + o) * ns * cin + si * cin + i) * 9;
                    for k in 0..9 {
                        let want = kz.map_or(0.0, |kz| w3[((o * cin + i) * 3 + kz) * 9 + k]);
                        if !close(want, w2[dst + k]) {
                            return false;
                        }
                    }
                }
            }
        }
    }
    true
}

/// The `k`-element subsets of `items`, in order.
fn combinations(items: &[i64], k: usize) -> Vec<Vec<i64>> {
    if k == 0 {
        return vec![vec![]];
    }
    if items.len() < k {
        return vec![];
    }
    let mut out = Vec::new();
    for (i, &first) in items.iter().enumerate() {
        for mut rest in combinations(&items[i + 1..], k - 1) {
            rest.insert(0, first);
            out.push(rest);
        }
    }
    out
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= TOLERANCE * a.abs().max(b.abs()).max(1.0)
}

fn compare(native: &[f32], graph: &[f32], what: &str, init: &str) -> Result<()> {
    ensure!(
        native.len() == graph.len(),
        rejected!(
            "lmsc.native {what} holds {} values, the graph's {init} {}",
            native.len(),
            graph.len()
        )
    );
    if let Some(i) = (0..native.len()).find(|&i| !close(native[i], graph[i])) {
        bail!(rejected!("lmsc.native {what} differs from the graph's {init} at [{i}] ({} against {}): the two \
             copies of the model disagree (one of them was edited); re-export the graph, or open it \
             with --kernels onnx",
            native[i],
            graph[i]));
    }
    Ok(())
}
