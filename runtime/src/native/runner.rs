//! Runs one graph as native stem (-> encoder conv -> Winograd encoder blocks) -> ORT trunk -> native
//! head, with per-session scratch buffers. At 1:8 the chain reaches the head and ORT runs nothing.

use super::encoder::Outputs;
use super::head::Scratch;
use super::plane::Plane;
use super::{chain, decoder, fusion, HeadInput, NativePlan, TrunkInput};
use crate::error::{bail, ensure, rejected, Context, Result};
use crate::pool::Pool;
use ndarray::{Array4, Array5, ArrayView3, ArrayView4, Axis, Ix4};
use ort::session::Session;
use ort::value::TensorRef;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One trunk session and the buffers a call through it reuses (the head's ~330 MB at 1:1 are
/// allocated once, not per frame).
pub struct Slot {
    /// `None` when the plan has no ORT part.
    session: Option<Session>,
    scratch: Option<Scratch>,
    chain: Option<chain::Buffers>,
    decoder: Option<decoder::Buffers>,
    /// Each head's input `[N, Z, X, Y]` (the head's, then each fused head's).
    heads_in: Vec<Array4<f32>>,
    fusion: fusion::Buffers,
    plane: Option<Plane>,
    occupied: Vec<u8>,
    /// The observed-voxel rule's hit mask at the head's scale, `[X][Y][Z]`.
    hit: Vec<u8>,
    /// Per fused head, the scan's hits at its scale when it is gated (its gate's seeds).
    fused_hit: Vec<Vec<u8>>,
    /// One buffer per trunk input, `[N, C, X', Y']`, in `plan.trunk_inputs` order.
    trunk_in: Vec<Array4<f32>>,
}

/// Where the last call's time went, summed over its batch ([`NativeRunner::last_stages`]): the
/// bench prints it so a kernel change shows which stage it moved.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// The 2D trunk (native stem, encoder and decoder, and what ONNX Runtime runs), to the heads' inputs.
    pub trunk: Duration,
    /// The fused coarse heads of a 1:1 graph, whose output is the head's prior.
    pub coarse: Duration,
    /// Building the gated head's block sets (zero when ungated).
    pub gate: Duration,
    /// The 3D head: its convolutions, the arg-max and clearing what the gate skipped.
    pub head: Duration,
}

pub struct NativeRunner {
    plan: NativePlan,
    slots: Pool<Slot>,
    pool: Arc<rayon::ThreadPool>,
    /// The last gated call's class-set and conv0-set fractions ([`NativeRunner::last_gate`]).
    last_gate: std::sync::Mutex<Option<[f64; 2]>>,
    last_stages: std::sync::Mutex<Option<StageTimes>>,
}

impl NativeRunner {
    /// One slot per entry of `sessions` (each `None` when the plan has no ORT part).
    pub fn new(
        plan: NativePlan,
        sessions: Vec<Option<Session>>,
        pool: Arc<rayon::ThreadPool>,
    ) -> NativeRunner {
        let slots = Pool::new(sessions.into_iter().map(|session| Slot {
            session,
            scratch: None,
            chain: None,
            decoder: None,
            heads_in: Vec::new(),
            fusion: fusion::Buffers::default(),
            plane: None,
            occupied: Vec::new(),
            hit: Vec::new(),
            fused_hit: Vec::new(),
            trunk_in: Vec::new(),
        }));
        NativeRunner {
            plan,
            slots,
            pool,
            last_gate: std::sync::Mutex::new(None),
            last_stages: std::sync::Mutex::new(None),
        }
    }

    pub fn plan(&self) -> &NativePlan {
        &self.plan
    }

    /// Fractions of the 1:1 grid the last gated call labelled and computed conv0 on (the largest
    /// set); `None` when no call was gated yet.
    pub fn last_gate(&self) -> Option<[f64; 2]> {
        self.last_gate.lock().ok().and_then(|g| *g)
    }

    /// The stage times of the last call that completed; `None` before the first.
    pub fn last_stages(&self) -> Option<StageTimes> {
        self.last_stages.lock().ok().and_then(|g| *g)
    }

    /// The chain on item `i`'s stem plane, its outputs copied to the trunk's inputs and to the heads'
    /// inputs it produces (at 1:8, the head's).
    #[allow(clippy::too_many_arguments)]
    fn run_chain(
        &self,
        c: &chain::Chain,
        b: &mut chain::Buffers,
        plane: &Plane,
        occupied: &[u8],
        trunk_in: &mut [Array4<f32>],
        heads_in: &mut [Array4<f32>],
        i: usize,
    ) -> Result<()> {
        self.pool.install(|| c.run(plane, occupied, b))?;
        for (buf, input) in trunk_in.iter_mut().zip(&self.plan.trunk_inputs) {
            if let TrunkInput::Chain(t) = input {
                let mut item = buf.index_axis_mut(Axis(0), i);
                let item = item
                    .as_slice_mut()
                    .ok_or_else(|| rejected!("trunk input buffer is not contiguous"))?;
                c.export(b, &t.name, item)?;
            }
        }
        for (buf, input) in heads_in.iter_mut().zip(&self.plan.head_inputs) {
            if let HeadInput::Chain(h) = input {
                let mut item = buf.index_axis_mut(Axis(0), i);
                let item = item
                    .as_slice_mut()
                    .ok_or_else(|| rejected!("head input buffer is not contiguous"))?;
                c.export(b, h, item)?;
            }
        }
        Ok(())
    }

    /// `[Z, X, Y]` of each head's input, in [`NativePlan::head_inputs`] order.
    fn head_dims(&self) -> Vec<[usize; 3]> {
        std::iter::once(self.plan.head.dims())
            .chain(self.plan.fused.iter().map(|f| f.head.dims()))
            .collect()
    }

    /// Labels `[N, X, Y, Z]` and, when `logits`, the logits `[N, C, X, Y, Z]` at the graph's scale;
    /// with `observed`, no voxel the scan hit is labelled empty ([`crate::observed`]).
    pub fn run(
        &self,
        name: &str,
        occupancy: ArrayView4<'_, u8>,
        classes: usize,
        logits: bool,
        observed: bool,
    ) -> Result<(Array4<u8>, Option<Array5<f32>>)> {
        let mut slot = self.slots.acquire(name)?;
        let Slot {
            session,
            scratch,
            chain: chain_bufs,
            decoder: decoder_bufs,
            heads_in,
            fusion: fusion_bufs,
            plane,
            occupied,
            hit,
            fused_hit,
            trunk_in,
        } = &mut *slot;
        let (n, gx, gy, _) = occupancy.dim();
        let plan = &self.plan;
        let started = Instant::now();
        let mut stages = StageTimes::default();
        let outputs = match &plan.stem {
            Some(stem) => {
                let c = stem.channels();
                let plane = match plane {
                    Some(p) if p.dims() == [c, gx, gy] => p,
                    // The margin must stay zero, so a plane is only ever reused at the same size.
                    _ => plane.insert(Plane::zeros(c, gx, gy)?),
                };
                occupied.resize(gx * gy, 0);
                trunk_in.resize_with(plan.trunk_inputs.len(), || Array4::zeros((0, 0, 0, 0)));
                for (buf, input) in trunk_in.iter_mut().zip(&plan.trunk_inputs) {
                    let dims = match input {
                        TrunkInput::Stem(_) => (n, c, gx, gy),
                        TrunkInput::Next(_) | TrunkInput::Pooled(_) => {
                            let conv = plan
                                .next
                                .as_ref()
                                .ok_or_else(|| rejected!("trunk input without its kernel"))?;
                            let div = if matches!(input, TrunkInput::Pooled(_)) {
                                2
                            } else {
                                1
                            };
                            (n, conv.channels(), gx / div, gy / div)
                        }
                        TrunkInput::Chain(t) => (n, t.channels, t.dims[0], t.dims[1]),
                        TrunkInput::Occupancy(_) => {
                            bail!(rejected!("{name}: the trunk reads the grid after a stem"))
                        }
                    };
                    // Every element is overwritten, so a reused buffer needs no clearing.
                    if buf.dim() != dims {
                        *buf = Array4::<f32>::zeros(dims);
                    }
                }
                resize_heads_in(heads_in, n, &self.head_dims());
                let chain = plan.chain.as_ref();
                let mut bufs = match chain {
                    Some(c) if chain_bufs.is_none() => Some(chain_bufs.insert(c.buffers()?)),
                    Some(_) => chain_bufs.as_mut(),
                    None => None,
                };
                for (i, occ) in occupancy.outer_iter().enumerate() {
                    self.pool.install(|| stem.run(occ, plane, occupied))?;
                    let mut outs = Outputs {
                        full: None,
                        pooled: None,
                    };
                    for (buf, input) in trunk_in.iter_mut().zip(&plan.trunk_inputs) {
                        let item = buf
                            .index_axis_mut(Axis(0), i)
                            .into_slice()
                            .ok_or_else(|| rejected!("trunk input buffer is not contiguous"))?;
                        match input {
                            TrunkInput::Stem(_) => plane.to_channel_major(item)?,
                            TrunkInput::Next(_) => outs.full = Some(item),
                            TrunkInput::Pooled(_) => outs.pooled = Some(item),
                            TrunkInput::Occupancy(_) | TrunkInput::Chain(_) => {}
                        }
                    }
                    if outs.full.is_some() || outs.pooled.is_some() {
                        let conv = plan
                            .next
                            .as_ref()
                            .ok_or_else(|| rejected!("trunk input without its kernel"))?;
                        self.pool.install(|| conv.run(plane, occupied, outs))?;
                    }
                    if let (Some(c), Some(b)) = (chain, bufs.as_deref_mut()) {
                        self.run_chain(c, b, plane, occupied, trunk_in, heads_in, i)?;
                        if let Some(d) = &plan.decoder {
                            let db = match decoder_bufs {
                                Some(b) => b,
                                None => decoder_bufs.insert(d.buffers()?),
                            };
                            // The trunk's outputs, in order, are the heads' inputs it produces.
                            let mut items = Vec::with_capacity(d.outputs());
                            for (buf, input) in heads_in.iter_mut().zip(&plan.head_inputs) {
                                if let HeadInput::Trunk(_) = input {
                                    items.push(
                                        buf.index_axis_mut(Axis(0), i).into_slice().ok_or_else(
                                            || rejected!("head input buffer is not contiguous"),
                                        )?,
                                    );
                                }
                            }
                            self.pool.install(|| d.run(c, b, db, &mut items))?;
                        }
                    }
                }
                match session {
                    None => None,
                    Some(session) => {
                        let mut inputs = Vec::with_capacity(trunk_in.len());
                        for (buf, input) in trunk_in.iter().zip(&plan.trunk_inputs) {
                            let t = TensorRef::from_array_view(buf).map_err(|e| {
                                rejected!("cannot pass {} to ONNX Runtime: {e}", input.name())
                            })?;
                            inputs.push((input.name().to_string(), t));
                        }
                        Some(session.run(inputs))
                    }
                }
            }
            None => {
                let input = occupancy.as_standard_layout();
                let t = TensorRef::from_array_view(&input).map_err(|e| {
                    rejected!("cannot pass the occupancy grid to ONNX Runtime: {e}")
                })?;
                let first = plan
                    .trunk_inputs
                    .first()
                    .ok_or_else(|| rejected!("the trunk has no input"))?;
                let session = session
                    .as_mut()
                    .ok_or_else(|| rejected!("the plan has no ONNX Runtime part"))?;
                Some(session.run(ort::inputs![first.name() => t]))
            }
        }
        .transpose()
        .map_err(|e| rejected!("{name}: the ONNX Runtime part failed on a batch of {n}: {e}"))?;
        resize_heads_in(heads_in, n, &self.head_dims());
        if let Some(outputs) = &outputs {
            for (j, (buf, input)) in heads_in.iter_mut().zip(&plan.head_inputs).enumerate() {
                let HeadInput::Trunk(k) = *input else {
                    continue;
                };
                ensure!(
                    k < outputs.len(),
                    rejected!("{name}: the ONNX Runtime part returned {} outputs, head input {j} is its output {k}",
                    outputs.len()));
                let out = outputs[k]
                    .try_extract_array::<f32>()
                    .map_err(|e| rejected!("{name}: head input {j} is not a float tensor: {e}"))?
                    .into_dimensionality::<Ix4>()
                    .map_err(|_| rejected!("{name}: head input {j} is not 4-dimensional"))?;
                ensure!(
                    out.dim() == buf.dim(),
                    rejected!(
                        "{name}: head input {j} has shape {:?}, expected {:?}",
                        out.shape(),
                        buf.shape()
                    )
                );
                buf.assign(&out);
            }
        }
        let [z, x, y] = self.plan.head.dims();
        stages.trunk = started.elapsed();

        let mut labels = Array4::<u8>::zeros((n, x, y, z));
        let mut all_logits = logits.then(|| Array5::<f32>::zeros((n, classes, x, y, z)));
        let scratch = match scratch {
            Some(s) => s,
            None => scratch.insert(self.plan.head.scratch()?),
        };
        for i in 0..n {
            let (main_in, fused_in) = heads_in
                .split_first()
                .ok_or_else(|| rejected!("no head input"))?;
            let m = main_in.index_axis(Axis(0), i);
            let m = m
                .as_slice()
                .ok_or_else(|| rejected!("head input is not contiguous"))?;
            let mut l = labels.index_axis_mut(Axis(0), i);
            let l = l
                .as_slice_mut()
                .ok_or_else(|| rejected!("label buffer is not contiguous"))?;
            let mut lg = all_logits.as_mut().map(|a| a.index_axis_mut(Axis(0), i));
            let lg = match lg.as_mut() {
                Some(v) => Some(
                    v.as_slice_mut()
                        .ok_or_else(|| rejected!("logits buffer is not contiguous"))?,
                ),
                None => None,
            };
            let hit = match observed {
                true => {
                    crate::observed::hit_mask_into(
                        occupancy.index_axis(Axis(0), i),
                        [x, y, z],
                        hit,
                    )
                    .with_context(|| format!("{name}: the observed-voxel rule"))?;
                    Some(hit.as_slice())
                }
                false => None,
            };
            let maps: Vec<ArrayView3<'_, f32>> =
                fused_in.iter().map(|b| b.index_axis(Axis(0), i)).collect();
            let maps: Vec<&[f32]> = maps
                .iter()
                .map(|m| {
                    m.as_slice()
                        .ok_or_else(|| rejected!("fused head input is not contiguous"))
                })
                .collect::<Result<_>>()?;
            let fused = &self.plan.fused;
            let t = Instant::now();
            fused_hit.resize_with(fused.len(), Vec::new);
            for (f, buf) in fused.iter().zip(fused_hit.iter_mut()) {
                if f.head.gate().is_some() {
                    let [fz, fx, fy] = f.head.dims();
                    crate::observed::hit_mask_into(
                        occupancy.index_axis(Axis(0), i),
                        [fx, fy, fz],
                        buf,
                    )
                    .with_context(|| format!("{name}: the fused heads' gate"))?;
                }
            }
            let hits: Vec<Option<&[u8]>> = fused
                .iter()
                .zip(fused_hit.iter())
                .map(|(f, h)| f.head.gate().map(|_| h.as_slice()))
                .collect();
            let prior = self
                .pool
                .install(|| fusion::prior(fused, &maps, &hits, fusion_bufs))
                .with_context(|| format!("{name}: the fused coarse heads"))?;
            stages.coarse += t.elapsed();
            let head = &self.plan.head;
            let t = Instant::now();
            self.pool
                .install(|| head.run(m, scratch, l, lg, hit, prior))?;
            let gate = scratch.last_gate_time();
            stages.gate += gate;
            stages.head += t.elapsed().saturating_sub(gate);
            if let (Some(g), Ok(mut last)) = (scratch.last_gate(), self.last_gate.lock()) {
                *last = Some([g.active_fraction(), g.x0_fraction()]);
            }
        }
        if let Ok(mut last) = self.last_stages.lock() {
            *last = Some(stages);
        }
        Ok((labels, all_logits))
    }
}

/// One `[N, Z, X, Y]` buffer per head input; a reused buffer of the right size is kept (every
/// element is overwritten before a head reads it).
fn resize_heads_in(heads_in: &mut Vec<Array4<f32>>, n: usize, dims: &[[usize; 3]]) {
    heads_in.resize_with(dims.len(), || Array4::zeros((0, 0, 0, 0)));
    for (buf, &[z, x, y]) in heads_in.iter_mut().zip(dims) {
        if buf.dim() != (n, z, x, y) {
            *buf = Array4::zeros((n, z, x, y));
        }
    }
}
