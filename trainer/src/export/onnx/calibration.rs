//! Activation ranges for the runtime's int8 trunk, measured with the tch forward on calibration grids.

use crate::model::graph::{Op, ValueId};
use crate::model::Net;
use anyhow::{ensure, Context, Result};
use lmsc_runtime::native::Range;

/// Activation ranges of every network value, measured by the tch forward on calibration grids.
#[derive(Clone, Debug)]
pub struct Calibration {
    /// `(min, max)` per IR value; `None` where no calibration batch computed it.
    pub ranges: Vec<Option<(f32, f32)>>,
    /// How many grids the ranges cover.
    pub frames: usize,
    /// The grids themselves (`[N, X, Y, Z]`), on which the exporter measures which layers the int8 path
    /// keeps in float ([`crate::export::int8_float`]).
    pub grids: ndarray::Array4<u8>,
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
        let dims: Vec<usize> = grids.size().iter().map(|&d| d as usize).collect();
        let flat = Vec::<u8>::try_from(
            grids
                .to_device(tch::Device::Cpu)
                .to_kind(tch::Kind::Uint8)
                .flatten(0, -1),
        )
        .context("copying the calibration grids")?;
        let grids = ndarray::Array4::from_shape_vec((dims[0], dims[1], dims[2], dims[3]), flat)
            .context("calibration grids must be [N, X, Y, Z]")?;
        Ok(Calibration {
            ranges,
            frames: n as usize,
            grids,
        })
    }

    /// The ranges of the 2D values of a lowered graph (the part an int8 ORT trunk can take), by
    /// ONNX tensor name.
    pub(super) fn ranges_of(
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
