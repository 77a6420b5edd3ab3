//! Runs one graph as native stem -> ORT trunk -> native head, with per-session scratch buffers.

use super::head::Scratch;
use super::NativePlan;
use crate::pool::Pool;
use anyhow::{anyhow, ensure, Context, Result};
use ndarray::{Array4, Array5, ArrayView4, Axis, Ix4};
use ort::session::Session;
use ort::value::TensorRef;
use std::sync::Arc;

/// One trunk session and the buffers a call through it reuses (the head's ~330 MB at 1:1 are
/// allocated once, not per frame).
pub struct Slot {
    session: Session,
    scratch: Option<Scratch>,
    stem_out: Array4<f32>,
}

pub struct NativeRunner {
    plan: NativePlan,
    slots: Pool<Slot>,
    pool: Arc<rayon::ThreadPool>,
}

impl NativeRunner {
    pub fn new(
        plan: NativePlan,
        sessions: Vec<Session>,
        pool: Arc<rayon::ThreadPool>,
    ) -> NativeRunner {
        let slots = Pool::new(sessions.into_iter().map(|session| Slot {
            session,
            scratch: None,
            stem_out: Array4::zeros((0, 0, 0, 0)),
        }));
        NativeRunner { plan, slots, pool }
    }

    pub fn plan(&self) -> &NativePlan {
        &self.plan
    }

    /// Labels `[N, X, Y, Z]` and, when `logits`, the logits `[N, C, X, Y, Z]` at the graph's scale.
    pub fn run(
        &self,
        name: &str,
        occupancy: ArrayView4<'_, u8>,
        classes: usize,
        logits: bool,
    ) -> Result<(Array4<u8>, Option<Array5<f32>>)> {
        let mut slot = self.slots.acquire(name)?;
        let Slot {
            session,
            scratch,
            stem_out,
        } = &mut *slot;
        let (n, gx, gy, _) = occupancy.dim();
        let trunk_input = self.plan.trunk_input.as_str();
        let outputs = match &self.plan.stem {
            Some(stem) => {
                let c = stem.channels();
                // Every element is overwritten, so a reused buffer needs no clearing.
                if stem_out.dim() != (n, c, gx, gy) {
                    *stem_out = Array4::<f32>::zeros((n, c, gx, gy));
                }
                for (occ, mut out) in occupancy.outer_iter().zip(stem_out.outer_iter_mut()) {
                    let out = out
                        .as_slice_mut()
                        .context("stem output buffer is not contiguous")?;
                    self.pool.install(|| stem.run(occ, out))?;
                }
                let t = TensorRef::from_array_view(&*stem_out)
                    .map_err(|e| anyhow!("cannot pass the stem output to ONNX Runtime: {e}"))?;
                session.run(ort::inputs![trunk_input => t])
            }
            None => {
                let input = occupancy.as_standard_layout();
                let t = TensorRef::from_array_view(&input)
                    .map_err(|e| anyhow!("cannot pass the occupancy grid to ONNX Runtime: {e}"))?;
                session.run(ort::inputs![trunk_input => t])
            }
        }
        .map_err(|e| anyhow!("{name}: the ONNX Runtime part failed on a batch of {n}: {e}"))?;
        let map = outputs[0]
            .try_extract_array::<f32>()
            .map_err(|e| anyhow!("{name}: the head input is not a float tensor: {e}"))?
            .into_dimensionality::<Ix4>()
            .map_err(|_| anyhow!("{name}: the head input is not 4-dimensional"))?;
        let [z, x, y] = self.plan.head.dims();
        ensure!(
            map.shape() == [n, z, x, y],
            "{name}: the head input has shape {:?}, expected [{n}, {z}, {x}, {y}]",
            map.shape()
        );
        let map = map.as_standard_layout();

        let mut labels = Array4::<u8>::zeros((n, x, y, z));
        let mut all_logits = logits.then(|| Array5::<f32>::zeros((n, classes, x, y, z)));
        let scratch = scratch.get_or_insert_with(|| self.plan.head.scratch());
        for i in 0..n {
            let m = map.index_axis(Axis(0), i);
            let m = m.as_slice().context("head input is not contiguous")?;
            let mut l = labels.index_axis_mut(Axis(0), i);
            let l = l.as_slice_mut().context("label buffer is not contiguous")?;
            let mut lg = all_logits.as_mut().map(|a| a.index_axis_mut(Axis(0), i));
            let lg = match lg.as_mut() {
                Some(v) => Some(
                    v.as_slice_mut()
                        .context("logits buffer is not contiguous")?,
                ),
                None => None,
            };
            let head = &self.plan.head;
            self.pool.install(|| head.run(m, scratch, l, lg))?;
        }
        Ok((labels, all_logits))
    }
}
