//! The tch module: creates the graph's parameters in a `VarStore` under their reference names and
//! interprets the graph with libtorch ops.

use super::fusion::Fusion;
use super::graph::{Graph, Init, Op, ValueId, BN_EPS, BN_MOMENTUM};
use super::lmscnet::{build, ModelConfig};
use anyhow::{ensure, Context, Result};
use lmsc_runtime::grid::Scale;
use std::collections::HashMap;
use tch::{nn, Device, Kind, Tensor};

pub struct Net {
    pub config: ModelConfig,
    pub graph: Graph,
    pub vs: nn::VarStore,
    /// Every parameter and buffer by state-dict key (shallow clones sharing storage with `vs`).
    params: HashMap<String, Tensor>,
    /// The node that turns the 1:1 decoder map into the 1:1 head's volume, where a
    /// [`HeadWindow`] cuts in (`None` for a network without a 1:1 head).
    fine_head_entry: Option<ValueId>,
    /// The coarse heads fused into the 1:1 output ([`Net::set_fusion`]); none while training.
    fusion: Fusion,
}

/// An `side` x `side` window of the 1:1 decoder map, at `(x, y)`, that the 1:1 head alone runs on
/// in training: its 3D head is most of a step's cost, and it is fully convolutional, so a window
/// trains the same weights for a fraction of the price (the rest of the network sees the whole crop).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HeadWindow {
    pub x: usize,
    pub y: usize,
    pub side: usize,
}

impl Net {
    /// A freshly initialized network (lmscnet.md 2.5). Seed with `tch::manual_seed` for repeatability.
    pub fn new(config: ModelConfig, device: Device) -> Result<Net> {
        let graph = build(&config)?;
        let fine_head_entry = match graph.output(Scale::S1_1) {
            Ok(_) => {
                let need = graph.needed(&[Scale::S1_1])?;
                let entries: Vec<ValueId> = (0..graph.nodes.len())
                    .filter(|&i| need[i] && graph.nodes[i].op == Op::ChannelsToHeight)
                    .collect();
                ensure!(
                    entries.len() == 1,
                    "the 1:1 output should need exactly one 2D-to-volume node, found {}",
                    entries.len()
                );
                Some(entries[0])
            }
            Err(_) => None,
        };
        let vs = nn::VarStore::new(device);
        let mut params = HashMap::new();
        for spec in graph.all_params() {
            let mut path = vs.root();
            let mut parts: Vec<&str> = spec.name.split('.').collect();
            let leaf = parts.pop().context("empty parameter name")?;
            for p in parts {
                path = path.sub(p);
            }
            let dims: Vec<i64> = spec.shape.iter().map(|&d| d as i64).collect();
            let t = if spec.trainable {
                let init = match spec.init {
                    Init::KaimingRelu { fan_in } => {
                        let b = (6.0 / fan_in as f64).sqrt();
                        nn::Init::Uniform { lo: -b, up: b }
                    }
                    Init::Uniform { bound } => nn::Init::Uniform {
                        lo: -bound,
                        up: bound,
                    },
                    Init::Zeros => nn::Init::Const(0.0),
                    Init::Ones => nn::Init::Const(1.0),
                };
                path.f_var(leaf, &dims, init)?
            } else if spec.init == Init::Ones {
                path.ones_no_train(leaf, &dims)
            } else {
                path.zeros_no_train(leaf, &dims)
            };
            params.insert(spec.name.clone(), t);
        }
        Ok(Net {
            config,
            graph,
            vs,
            params,
            fine_head_entry,
            fusion: Fusion::default(),
        })
    }

    /// The coarse heads fused into the 1:1 output.
    pub fn fusion(&self) -> &Fusion {
        &self.fusion
    }

    /// Fuses coarse heads into the 1:1 output ([`super::fusion`]) from now on: the deployed network.
    /// The weights stay as they are; an empty fusion gives back the trained network.
    pub fn set_fusion(&mut self, fusion: Fusion) -> Result<()> {
        let mut graph = build(&self.config)?;
        super::fusion::apply(&mut graph, &fusion)?;
        self.graph = graph;
        self.fusion = fusion;
        Ok(())
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    pub fn param(&self, name: &str) -> Result<&Tensor> {
        self.params
            .get(name)
            .with_context(|| format!("the network has no parameter {name:?}"))
    }

    /// Logits `[B, K, X/s, Y/s, Z/s]` (file layout) for each requested scale, computing only the nodes
    /// they need. `train` selects batch statistics in BatchNorm (and updates the running ones).
    pub fn forward(
        &self,
        occupancy: &Tensor,
        scales: &[Scale],
        train: bool,
    ) -> Result<Vec<Tensor>> {
        self.evaluate(occupancy, scales, train, None, |_, _| Ok(()))
    }

    /// [`Net::forward`] with the 1:1 head on `window` of the 1:1 map only: its logits come out
    /// `[B, K, side, side, Z]`, to be scored against the same window of the 1:1 target.
    pub fn forward_windowed(
        &self,
        occupancy: &Tensor,
        scales: &[Scale],
        train: bool,
        window: HeadWindow,
    ) -> Result<Vec<Tensor>> {
        self.evaluate(occupancy, scales, train, Some(window), |_, _| Ok(()))
    }

    /// Eval-mode `(min, max)` of every value the given scales compute, over a batch of grids: the
    /// activation ranges an int8 runtime quantizes with. `None` for values not computed.
    pub fn value_ranges(
        &self,
        occupancy: &Tensor,
        scales: &[Scale],
    ) -> Result<Vec<Option<(f32, f32)>>> {
        let mut ranges = vec![None; self.graph.nodes.len()];
        tch::no_grad(|| {
            self.evaluate(occupancy, scales, false, None, |id, t| {
                let lo = t.f_min()?.f_double_value(&[])? as f32;
                let hi = t.f_max()?.f_double_value(&[])? as f32;
                ranges[id] = Some((lo, hi));
                Ok(())
            })
        })?;
        Ok(ranges)
    }

    /// [`Net::forward`], calling `observe` with each value as it is computed.
    fn evaluate(
        &self,
        occupancy: &Tensor,
        scales: &[Scale],
        train: bool,
        window: Option<HeadWindow>,
        mut observe: impl FnMut(ValueId, &Tensor) -> Result<()>,
    ) -> Result<Vec<Tensor>> {
        let g = &self.config.grid;
        let size = occupancy.size();
        ensure!(
            size.len() == 4 && size[3] == g.z as i64 && size[1] % 8 == 0 && size[2] % 8 == 0,
            "input of shape {size:?}: expected [B, X, Y, {}] with X and Y divisible by 8",
            g.z
        );
        if let Some(w) = window {
            ensure!(
                self.fine_head_entry.is_some(),
                "a head window needs a 1:1 head, and this network has none"
            );
            ensure!(
                w.side > 0 && w.x + w.side <= size[1] as usize && w.y + w.side <= size[2] as usize,
                "head window {w:?} does not fit the input's {} x {} cells",
                size[1],
                size[2]
            );
        }
        let need = self.graph.needed(scales)?;
        // Free each value after its last consumer so eval at full size keeps few volumes alive.
        let mut last_use = vec![0usize; self.graph.nodes.len()];
        for (i, n) in self.graph.nodes.iter().enumerate() {
            if need[i] {
                for &j in &n.inputs {
                    last_use[j] = i;
                }
            }
        }
        let outputs: Vec<ValueId> = scales
            .iter()
            .map(|s| self.graph.output(*s))
            .collect::<Result<_>>()?;
        let mut values: Vec<Option<Tensor>> = (0..self.graph.nodes.len()).map(|_| None).collect();
        for (i, node) in self.graph.nodes.iter().enumerate() {
            if !need[i] {
                continue;
            }
            let ins: Vec<&Tensor> = node
                .inputs
                .iter()
                .map(|&j| {
                    values[j]
                        .as_ref()
                        .context("graph value used before it was computed")
                })
                .collect::<Result<_>>()?;
            let p = |leaf: &str| self.param(&format!("{}.{leaf}", node.name));
            let y = match node.op {
                Op::Input => occupancy.to_kind(Kind::Float),
                Op::HeightToChannels => ins[0].permute([0, 3, 1, 2]),
                Op::Conv2d { pad, .. } => ins[0].f_conv2d(
                    p("weight")?,
                    Some(p("bias")?),
                    [1, 1],
                    [pad as i64; 2],
                    [1, 1],
                    1,
                )?,
                Op::ConvTranspose2d { stride, pad, .. } => ins[0].f_conv_transpose2d(
                    p("weight")?,
                    Some(p("bias")?),
                    [stride as i64; 2],
                    [pad as i64; 2],
                    [0, 0],
                    1,
                    [1, 1],
                )?,
                Op::MaxPool2d { k } => {
                    ins[0].f_max_pool2d([k as i64; 2], [k as i64; 2], [0, 0], [1, 1], false)?
                }
                Op::Relu => ins[0].relu(),
                Op::Concat => Tensor::f_cat(&ins, 1)?,
                Op::Add => ins[0] + ins[1],
                Op::ChannelsToHeight => match window {
                    Some(w) if Some(i) == self.fine_head_entry => ins[0]
                        .narrow(2, w.x as i64, w.side as i64)
                        .narrow(3, w.y as i64, w.side as i64)
                        .unsqueeze(1),
                    _ => ins[0].unsqueeze(1),
                },
                Op::Conv3d {
                    pad,
                    dilation,
                    bias,
                    ..
                } => {
                    let b = if bias { Some(p("bias")?) } else { None };
                    // Channels-last (NDHWC strides) on CPU: oneDNN then runs its direct kernels instead
                    // of im2col + GEMM, which took ~10% of a training step (README, "Training speed").
                    let (x, w) = match ins[0].device() {
                        Device::Cpu => (channels_last_3d(ins[0]), channels_last_3d(p("weight")?)),
                        _ => (ins[0].shallow_clone(), p("weight")?.shallow_clone()),
                    };
                    x.f_conv3d(&w, b, [1, 1, 1], [pad as i64; 3], [dilation as i64; 3], 1)?
                }
                Op::BatchNorm3d { .. } => ins[0].f_batch_norm(
                    Some(p("weight")?),
                    Some(p("bias")?),
                    Some(p("running_mean")?),
                    Some(p("running_var")?),
                    train,
                    BN_MOMENTUM,
                    BN_EPS,
                    false,
                )?,
                Op::VolumeToFileLayout => ins[0].permute([0, 1, 3, 4, 2]),
                Op::LogSoftmax => ins[0].f_log_softmax(1, Kind::Float)?,
                Op::Scale { by } => ins[0] * f64::from(by),
                Op::AddUpsampled { factor } => add_upsampled(ins[0], ins[1], factor as i64)?,
            };
            drop(ins);
            observe(i, &y)?;
            for &j in &node.inputs {
                if last_use[j] == i && !outputs.contains(&j) {
                    values[j] = None;
                }
            }
            values[i] = Some(y);
        }
        outputs
            .iter()
            .map(|&v| values[v].take().context("output not computed"))
            .collect()
    }

    /// Trainable tensors by state-dict key (what the optimizer updates).
    pub fn trainable_named(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self
            .graph
            .all_params()
            .into_iter()
            .filter(|p| p.trainable)
            .filter_map(|p| {
                self.params
                    .get(&p.name)
                    .map(|t| (p.name.clone(), t.shallow_clone()))
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Trainable parameter count of the subgraph that produces `scales`.
    pub fn trainable_params(&self, scales: &[Scale]) -> Result<usize> {
        Ok(self
            .graph
            .params(scales)?
            .iter()
            .filter(|p| p.trainable)
            .map(|p| p.numel())
            .sum())
    }
}

/// `a + nearest_upsample(b, f)` on `[B, C, X, Y, Z]` (`b` is `[B, C, X/f, Y/f, Z/f]`): each axis of
/// `a` split into (coarse, f), `b` broadcast over the f's, so no upsampled copy of `b` is made.
pub fn add_upsampled(a: &Tensor, b: &Tensor, f: i64) -> Result<Tensor> {
    let (s, t) = (a.size(), b.size());
    ensure!(
        s.len() == 5 && t.len() == 5 && s[..2] == t[..2] && (2..5).all(|d| t[d] * f == s[d]),
        "cannot add {t:?} upsampled {f}x to {s:?}"
    );
    let fine = a
        .contiguous()
        .f_view(&[s[0], s[1], t[2], f, t[3], f, t[4], f][..])?;
    let coarse = b
        .contiguous()
        .f_view(&[t[0], t[1], t[2], 1, t[3], 1, t[4], 1][..])?;
    Ok((fine + coarse).f_view([s[0], s[1], s[2], s[3], s[4]])?)
}

/// The same `[N, C, D, H, W]` tensor with channels-last strides (`permute` + `contiguous`; autograd
/// passes through).
fn channels_last_3d(t: &Tensor) -> Tensor {
    t.permute([0, 2, 3, 4, 1])
        .contiguous()
        .permute([0, 4, 1, 2, 3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Variant;
    use lmsc_runtime::grid::GridDims;

    #[test]
    fn channels_last_conv3d_equals_the_plain_one_and_keeps_gradients() {
        tch::manual_seed(1);
        let x = Tensor::randn([2, 3, 4, 6, 5], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let w = Tensor::randn([8, 3, 3, 3, 3], (Kind::Float, Device::Cpu));
        let cl = channels_last_3d(&x);
        assert_eq!(cl.size(), x.size());
        assert_eq!(cl.stride(), [360, 1, 90, 15, 3], "NDHWC strides");
        let conv = |x: &Tensor, w: &Tensor| x.conv3d(w, None::<Tensor>, [1; 3], [1; 3], [1; 3], 1);
        let (a, b) = (conv(&x, &w), conv(&cl, &channels_last_3d(&w)));
        assert!(a.allclose(&b, 1e-4, 1e-5, false));
        b.sum(Kind::Float).backward();
        let g = x.grad();
        assert!(g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }

    fn tiny(variant: Variant) -> Net {
        tch::manual_seed(0);
        let cfg = ModelConfig {
            grid: GridDims::new(32, 16, 8),
            num_classes: 20,
            variant,
        };
        Net::new(cfg, Device::Cpu).unwrap()
    }

    #[test]
    fn every_output_has_its_scale_shape() {
        let net = tiny(Variant::Multiscale);
        let x = Tensor::rand([2, 32, 16, 8], (Kind::Float, Device::Cpu))
            .ge(0.9)
            .to_kind(Kind::Float);
        let outs = net.forward(&x, &Scale::ALL, true).unwrap();
        for (s, y) in Scale::ALL.iter().zip(&outs) {
            let f = s.factor() as i64;
            assert_eq!(y.size(), vec![2, 20, 32 / f, 16 / f, 8 / f], "{s}");
        }
        // An early-exit forward gives the same coarse logits as the full one (eval mode).
        let full = net.forward(&x, &Scale::ALL, false).unwrap();
        let only8 = net.forward(&x, &[Scale::S1_8], false).unwrap();
        assert!(full[3].allclose(&only8[0], 1e-6, 1e-6, false));
    }

    #[test]
    fn a_windowed_fine_head_equals_the_full_one_away_from_the_window_edge() {
        tch::manual_seed(0);
        let cfg = ModelConfig {
            grid: GridDims::new(48, 40, 8),
            num_classes: 20,
            variant: Variant::Multiscale,
        };
        let net = Net::new(cfg, Device::Cpu).unwrap();
        let x = Tensor::rand([1, 48, 40, 8], (Kind::Float, Device::Cpu))
            .ge(0.8)
            .to_kind(Kind::Float);
        let full = net.forward(&x, &Scale::ALL, false).unwrap();
        let w = HeadWindow {
            x: 16,
            y: 8,
            side: 24,
        };
        let win = net.forward_windowed(&x, &Scale::ALL, false, w).unwrap();
        assert_eq!(win[0].size(), vec![1, 20, 24, 24, 8]);
        for s in 1..4 {
            assert!(win[s].allclose(&full[s], 1e-6, 1e-6, false), "coarse {s}");
        }
        // The head sees 8 cells either side of a voxel (conv0, two dilation-3 convs, conv_classes);
        // inside that margin the window's zero padding changes nothing.
        let inner = |t: &Tensor, x0: i64, y0: i64| t.narrow(2, x0, 8).narrow(3, y0, 8);
        let a = inner(&win[0], 8, 8);
        let b = inner(&full[0], 16 + 8, 8 + 8);
        assert!(a.allclose(&b, 1e-4, 1e-5, false));
        // At the window's edge the padding does change the logits, so the test above can fail.
        let edge = inner(&win[0], 0, 0);
        assert!(!edge.allclose(&inner(&full[0], 16, 8), 1e-4, 1e-5, false));
        let too_big = HeadWindow {
            x: 30,
            y: 0,
            side: 24,
        };
        let err = net
            .forward_windowed(&x, &Scale::ALL, false, too_big)
            .unwrap_err();
        assert!(err.to_string().contains("does not fit"), "{err}");
        let ss = tiny(Variant::SingleScale);
        assert!(ss.fine_head_entry.is_some());
    }

    #[test]
    fn parameter_names_follow_the_reference_state_dict() {
        let net = tiny(Variant::Multiscale);
        let vars = net.vs.variables();
        for key in [
            "Encoder_block1.0.weight",
            "Encoder_block2.1.bias",
            "Encoder_block4.3.weight",
            "conv_out_scale_1_8.weight",
            "deconv_1_8__1_1.weight",
            "seg_head_1_1.conv1.0.weight",
            "seg_head_1_1.bn1.0.running_mean",
            "seg_head_1_8.conv_classes.bias",
        ] {
            assert!(vars.contains_key(key), "missing {key}");
        }
        assert_eq!(vars.len(), net.graph.all_params().len());
        let ss = tiny(Variant::SingleScale);
        assert!(!ss.vs.variables().contains_key("seg_head_1_2.conv0.weight"));
        assert!(ss
            .forward(
                &Tensor::zeros([1, 32, 16, 8], (Kind::Float, Device::Cpu)),
                &[Scale::S1_2],
                false
            )
            .is_err());
    }
}
