//! Choosing the coarse-head fusion of the shipped 1:1 output ([`crate::model::fusion`]) on the
//! protocol's folds, nested like the logit adjustment it follows.
//!
//! Each fold's last checkpoint scores its held-out frames at every pair of weights of [`W2`] x
//! [`W4`], with the logit adjustment the fold would ship with: for fold `f`'s own figure the
//! adjustment the *other* folds chose (its nested one), and the weights are then those the other
//! folds score best with under that same adjustment; the shipped weights are the best over every
//! fold under the shipped adjustment. So no fold's frames choose what it is scored with.

use super::checkpoint;
use super::evaluate::{batch_tensors, eval_loader, observed_labels, to_u8};
use super::logit_adjust::{occupied_shares, training_counts, Adjustment, Setting};
use super::protocol::{self, ProtocolReport};
use super::run_log::RunPaths;
use crate::data::dataset::Dataset;
use crate::data::real::RealData;
use crate::model::Fusion;
use anyhow::{ensure, Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, Scale, NUM_CLASSES};
use lmsc_runtime::metrics::Confusion;
use serde::Serialize;
use std::path::Path;
use tch::{Kind, Tensor};

/// Weights of the 1:2 head's log-probabilities tried (0 first: a tie keeps the plain 1:1 head).
pub const W2: [f32; 5] = [0.0, 0.5, 1.0, 1.5, 2.0];
/// Weights of the 1:4 head's.
pub const W4: [f32; 4] = [0.0, 0.25, 0.5, 1.0];

/// Every weight pair, `W2`-major.
pub fn grid() -> Vec<(f32, f32)> {
    W2.iter()
        .flat_map(|&a| W4.iter().map(move |&b| (a, b)))
        .collect()
}

/// The outcome: per fold, the weights chosen without it and its 1:1 (IoU, mIoU) with them; the
/// shipped weights; and every weight pair's mean over folds under the shipped adjustment.
#[derive(Clone, Debug, Serialize)]
pub struct FusionChoice {
    pub grid: Vec<(f32, f32)>,
    /// `[pair][fold]` 1:1 (IoU, mIoU) under the shipped adjustment, fractions.
    pub shipped_adjustment: Vec<Vec<(f64, f64)>>,
    /// Per fold: the weights the other folds chose, and its (IoU, mIoU) with them (and its nested
    /// adjustment).
    pub nested_weights: Vec<(f32, f32)>,
    pub nested: Vec<(f64, f64)>,
    /// Per fold, with its nested adjustment and no fusion: the figure this stage starts from.
    pub unfused: Vec<(f64, f64)>,
    pub chosen: (f32, f32),
}

impl FusionChoice {
    pub fn fusion(&self) -> Fusion {
        Fusion::new(&[(Scale::S1_2, self.chosen.0), (Scale::S1_4, self.chosen.1)])
    }

    /// Mean over folds of a list of (IoU, mIoU).
    fn mean(v: &[(f64, f64)]) -> (f64, f64) {
        let n = v.len().max(1) as f64;
        (
            v.iter().map(|x| x.0).sum::<f64>() / n,
            v.iter().map(|x| x.1).sum::<f64>() / n,
        )
    }

    pub fn nested_mean(&self) -> (f64, f64) {
        Self::mean(&self.nested)
    }

    pub fn unfused_mean(&self) -> (f64, f64) {
        Self::mean(&self.unfused)
    }

    /// Markdown: the grid's mean 1:1 IoU / mIoU over folds under the shipped adjustment, then the
    /// nested figure against the unfused one, and the shipped weights.
    pub fn markdown(&self) -> String {
        let mut s = String::from(
            "1:1 IoU / mIoU (%), mean over folds, shipped logit adjustment; rows: 1:2 weight, \
             columns: 1:4 weight\n\n| w_1:2 |",
        );
        for w4 in W4 {
            s += &format!(" {w4} |");
        }
        s += "\n|---|";
        s += &"---|".repeat(W4.len());
        s += "\n";
        for (i, w2) in W2.iter().enumerate() {
            s += &format!("| {w2} |");
            for j in 0..W4.len() {
                let (u, m) = Self::mean(&self.shipped_adjustment[i * W4.len() + j]);
                s += &format!(" {:.1} / {:.2} |", 100.0 * u, 100.0 * m);
            }
            s += "\n";
        }
        let (nu, nm) = self.nested_mean();
        let (uu, um) = self.unfused_mean();
        s += &format!(
            "\nnested (each fold's weights chosen by the others, its nested adjustment): 1:1 {:.1} / \
             {:.2}, against {:.1} / {:.2} unfused; weights per fold {}\n\nshipped: w_1:2 {}, w_1:4 {}\n",
            100.0 * nu,
            100.0 * nm,
            100.0 * uu,
            100.0 * um,
            self.nested_weights
                .iter()
                .map(|(a, b)| format!("({a}, {b})"))
                .collect::<Vec<_>>()
                .join(", "),
            self.chosen.0,
            self.chosen.1
        );
        s
    }
}

/// The biases of the 1:1, 1:2 and 1:4 heads for one adjustment (one setting per scale).
type Biases = [Tensor; 3];

fn biases(settings: [Setting; 3], shares: &[f64; NUM_CLASSES]) -> Biases {
    settings.map(|s| Tensor::from_slice(&s.bias(shares)).view([1, NUM_CLASSES as i64, 1, 1, 1]))
}

/// `a + nearest_upsample(b, f)` on `[B, C, X, Y, Z]`.
fn add_up(a: &Tensor, b: &Tensor, f: i64) -> Tensor {
    let mut up = b.shallow_clone();
    for d in 2..5 {
        up = up.repeat_interleave_self_int(f, Some(d), None);
    }
    a + up
}

/// The setting an adjustment gives `scale` (nested for `fold`, or the shipped one).
fn setting(adj: &Adjustment, scale: Scale, fold: Option<usize>) -> Result<Setting> {
    let c = adj
        .scales
        .iter()
        .find(|c| c.scale == scale.name())
        .with_context(|| format!("the logit adjustment has no {scale} head"))?;
    Ok(match fold {
        Some(f) => *c
            .nested_setting
            .get(f)
            .with_context(|| format!("the logit adjustment has no fold {f}"))?,
        None => c.chosen,
    })
}

/// Scores [`grid`] on every fold and makes the nested choice; writes `fusion.md` and `fusion.json`
/// into `dir`.
pub fn run(
    real: &RealData,
    report: &ProtocolReport,
    adj: &Adjustment,
    dir: &Path,
) -> Result<FusionChoice> {
    let k = report.folds.len();
    ensure!(k >= 2, "a nested choice needs at least two folds");
    let pairs = grid();
    let scales = [Scale::S1_1, Scale::S1_2, Scale::S1_4];
    // The adjustments scored: each fold's nested one, then the shipped one; those that set every
    // head alike are scored once.
    let adjustments: Vec<Option<usize>> = (0..k).map(Some).chain([None]).collect();
    let mut distinct: Vec<[Setting; 3]> = Vec::new();
    let mut which = Vec::with_capacity(adjustments.len());
    for a in &adjustments {
        let s = [
            setting(adj, Scale::S1_1, *a)?,
            setting(adj, Scale::S1_2, *a)?,
            setting(adj, Scale::S1_4, *a)?,
        ];
        which.push(match distinct.iter().position(|d| *d == s) {
            Some(i) => i,
            None => {
                distinct.push(s);
                distinct.len() - 1
            }
        });
    }
    // conf[distinct adjustment][pair][fold]
    let mut conf = vec![vec![vec![Confusion::new(); k]; pairs.len()]; distinct.len()];
    for (g, f) in report.folds.iter().enumerate() {
        let ckpt = RunPaths::new(&protocol::fold_dir(dir, f.fold.index)).last;
        let (net, _) = checkpoint::load(&ckpt, tch::Device::cuda_if_available())
            .with_context(|| format!("loading {}", ckpt.display()))?;
        let q = occupied_shares(&training_counts(real, &f.fold.train)?);
        let per_adj: Vec<Biases> = distinct.iter().map(|s| biases(*s, &q)).collect();
        let ds = Dataset::open(
            &real.eval_root,
            &f.fold.test,
            GridDims::SEMANTIC_KITTI,
            "v1.1".parse()?,
        )?;
        for b in eval_loader(&ds, None, 1) {
            let b = b?;
            let (x, targets) = batch_tensors(&b, &scales, net.device())?;
            let gt = to_u8(&targets[0])?;
            let outs = tch::no_grad(|| net.forward(&x, &scales, false))?;
            for (ai, bias) in per_adj.iter().enumerate() {
                let dev = |t: &Tensor| t.to_device(net.device());
                tch::no_grad(|| -> Result<()> {
                    let fine = &outs[0] + dev(&bias[0]);
                    let lp2 = (&outs[1] + dev(&bias[1])).f_log_softmax(1, Kind::Float)?;
                    let lp4 = (&outs[2] + dev(&bias[2])).f_log_softmax(1, Kind::Float)?;
                    for (pi, &(w2, w4)) in pairs.iter().enumerate() {
                        // As the fused graph sums: l_1:1 + up(w2 lp2 + up(w4 lp4)).
                        let prior = add_up(&(&lp2 * f64::from(w2)), &(&lp4 * f64::from(w4)), 2);
                        let scores = add_up(&fine, &prior, 2);
                        let pred = to_u8(&observed_labels(&scores, &x, Scale::S1_1)?)?;
                        conf[ai][pi][g].add(&pred, &gt, None)?;
                    }
                    Ok(())
                })?;
            }
        }
        eprintln!(
            "fold {}: scored {} fusion weight pairs under {} distinct adjustments",
            f.fold.index,
            pairs.len(),
            distinct.len()
        );
    }
    let figure = |c: &Confusion| (c.completion().0, c.miou());
    // Indexed by adjustment (fold, or k for the shipped one).
    let mean_miou = |ai: usize, pi: usize, folds: &dyn Fn(usize) -> bool| {
        let v: Vec<f64> = (0..k)
            .filter(|&g| folds(g))
            .map(|g| conf[which[ai]][pi][g].miou())
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    // First best wins a tie: the grid starts from no fusion.
    let best = |ai: usize, folds: &dyn Fn(usize) -> bool| {
        let mut b = (0, f64::NEG_INFINITY);
        for pi in 0..pairs.len() {
            let m = mean_miou(ai, pi, folds);
            if m > b.1 + 1e-12 {
                b = (pi, m);
            }
        }
        b.0
    };
    let none = 0;
    let (mut nested_weights, mut nested, mut unfused) = (Vec::new(), Vec::new(), Vec::new());
    for f in 0..k {
        let p = best(f, &|g| g != f);
        nested_weights.push(pairs[p]);
        nested.push(figure(&conf[which[f]][p][f]));
        unfused.push(figure(&conf[which[f]][none][f]));
    }
    let shipped = adjustments.len() - 1;
    let chosen = pairs[best(shipped, &|_| true)];
    let choice = FusionChoice {
        shipped_adjustment: (0..pairs.len())
            .map(|pi| {
                (0..k)
                    .map(|g| figure(&conf[which[shipped]][pi][g]))
                    .collect()
            })
            .collect(),
        grid: pairs,
        nested_weights,
        nested,
        unfused,
        chosen,
    };
    write_atomic(&dir.join("fusion.md"), choice.markdown().as_bytes())?;
    write_atomic(
        &dir.join("fusion.json"),
        &serde_json::to_vec_pretty(&choice).context("serializing the fusion choice")?,
    )?;
    Ok(choice)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_starts_from_no_fusion_and_covers_every_pair() {
        let g = grid();
        assert_eq!(g[0], (0.0, 0.0));
        assert_eq!(g.len(), W2.len() * W4.len());
        assert!(g.contains(&(1.5, 0.5)));
    }

    #[test]
    fn the_stage_sums_as_the_fused_graph_does() {
        use crate::model::{ModelConfig, Net, Variant};
        tch::manual_seed(3);
        let cfg = ModelConfig {
            grid: GridDims::new(32, 16, 8),
            num_classes: NUM_CLASSES,
            variant: Variant::Multiscale,
        };
        let mut net = Net::new(cfg, tch::Device::Cpu).unwrap();
        let x = Tensor::rand([1, 32, 16, 8], (Kind::Float, tch::Device::Cpu))
            .ge(0.9)
            .to_kind(Kind::Float);
        let outs = net
            .forward(&x, &[Scale::S1_1, Scale::S1_2, Scale::S1_4], false)
            .unwrap();
        let (w2, w4) = (1.5f32, 0.5f32);
        let lp2 = outs[1].log_softmax(1, Kind::Float);
        let lp4 = outs[2].log_softmax(1, Kind::Float);
        let prior = add_up(&(&lp2 * f64::from(w2)), &(&lp4 * f64::from(w4)), 2);
        let here = add_up(&outs[0], &prior, 2);
        net.set_fusion(Fusion::new(&[(Scale::S1_2, w2), (Scale::S1_4, w4)]))
            .unwrap();
        let graph = &net.forward(&x, &[Scale::S1_1], false).unwrap()[0];
        let err = (&here - graph).abs().max().double_value(&[]);
        assert!(err < 1e-5, "{err}");
        let moved = (&here - &outs[0]).abs().max().double_value(&[]);
        assert!(moved > 0.1, "the fusion moved nothing: {moved}");
    }
}
