//! Post-hoc logit adjustment (Menon et al., "Long-tail learning via logit adjustment", ICLR 2021).
//!
//! The reference's class weights are nearly flat, so a network learns the training prior and a rare
//! class loses every close call to a frequent one (on the real folds no car voxel is ever predicted as
//! car). Adding `-tau * ln q_c` to each occupied class's logit, `q_c` its share of the training frames'
//! labelled voxels, trades frequent-class precision for rare-class recall without retraining. The shift
//! is centred (its `q`-weighted mean over the occupied classes is 0) and empty keeps 0, so the
//! empty-or-not decision, and with it completion IoU, moves little. It folds into each head's
//! `conv_classes.bias`, so the graphs, the native kernels and int8 carry it with nothing new.
//!
//! `tau` is chosen per scale from the protocol's folds, nested: a fold's figure uses the `tau` the
//! *other* folds score best with, so no fold's own frames pick what it is scored with.

use super::checkpoint;
use super::evaluate::{batch_tensors, eval_loader, observed_labels, to_u8, trained_scales};
use super::protocol::{self, ProtocolReport};
use super::run_log::RunPaths;
use crate::data::dataset::Dataset;
use crate::data::real::RealData;
use crate::model::Net;
use anyhow::{ensure, Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, Scale, NUM_CLASSES};
use lmsc_runtime::metrics::Confusion;
use serde::Serialize;
use std::path::Path;
use tch::Tensor;

/// The strengths tried (0 = the network as trained; 1 = the prior fully divided out).
pub const TAUS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

/// Floor on a class share: a class absent from the training frames gets the boost of one this rare,
/// not an infinite one.
pub const MIN_SHARE: f64 = 1e-4;

/// Each occupied class's share of the labelled (occupied, valid) voxels; index 0 (empty) is 0.
pub fn occupied_shares(counts: &[u64; NUM_CLASSES]) -> [f64; NUM_CLASSES] {
    let occupied: u64 = counts[1..].iter().sum();
    let mut q = [0.0; NUM_CLASSES];
    for c in 1..NUM_CLASSES {
        q[c] = counts[c] as f64 / occupied.max(1) as f64;
    }
    q
}

/// The logit shift for strength `tau`: `-tau * (ln q_c - sum_k q_k ln q_k)` for the occupied classes
/// (shares floored at [`MIN_SHARE`]), 0 for empty.
pub fn bias(shares: &[f64; NUM_CLASSES], tau: f64) -> [f32; NUM_CLASSES] {
    let ln: Vec<f64> = shares.iter().map(|&q| q.max(MIN_SHARE).ln()).collect();
    let centre: f64 = (1..NUM_CLASSES).map(|c| shares[c] * ln[c]).sum();
    let mut b = [0.0f32; NUM_CLASSES];
    for c in 1..NUM_CLASSES {
        b[c] = (-tau * (ln[c] - centre)) as f32;
    }
    b
}

/// Adds `bias` to the class logits of `scale`'s head, in place (its `conv_classes.bias`).
pub fn apply(net: &Net, scale: Scale, bias: &[f32; NUM_CLASSES]) -> Result<()> {
    let name = format!("seg_head_{}.conv_classes.bias", scale.name());
    let mut p = net.param(&name)?.shallow_clone();
    ensure!(
        p.size() == [NUM_CLASSES as i64],
        "{name} has shape {:?}, expected [{NUM_CLASSES}]",
        p.size()
    );
    let b = Tensor::from_slice(bias).to_device(p.device());
    // In place: the returned handle is the same storage.
    let _same = tch::no_grad(|| p.f_add_(&b))
        .with_context(|| format!("adding the logit shift to {name}"))?;
    Ok(())
}

/// One eval-mode pass over `ds`: for each of `biases` (outer) and each trained scale (inner, finest
/// first), the confusion matrix of the labels of `logits + bias` under the observed-voxel rule (as
/// the runtime labels them).
pub fn sweep(
    net: &Net,
    ds: &Dataset,
    biases: &[[f32; NUM_CLASSES]],
) -> Result<Vec<Vec<Confusion>>> {
    let scales = trained_scales(net.config.variant);
    let mut confs = vec![vec![Confusion::new(); scales.len()]; biases.len()];
    let shifts: Vec<Tensor> = biases
        .iter()
        .map(|b| {
            Tensor::from_slice(b)
                .view([1, NUM_CLASSES as i64, 1, 1, 1])
                .to_device(net.device())
        })
        .collect();
    let mut n = 0usize;
    for b in eval_loader(ds, None, 1) {
        let b = b?;
        let (x, targets) = batch_tensors(&b, &scales, net.device())?;
        let outs = tch::no_grad(|| net.forward(&x, &scales, false))?;
        for (i, (logits, target)) in outs.iter().zip(&targets).enumerate() {
            let gt = to_u8(target)?;
            for (v, shift) in shifts.iter().enumerate() {
                let shifted = tch::no_grad(|| logits + shift);
                let pred = to_u8(&observed_labels(&shifted, &x, scales[i])?)?;
                confs[v][i].add(&pred, &gt, None)?;
            }
        }
        n += b.len();
    }
    ensure!(n > 0, "no evaluation frames");
    Ok(confs)
}

/// Per fold, per tau, per scale: the held-out frames' confusion.
#[derive(Clone, Debug)]
pub struct FoldSweep {
    pub fold: usize,
    pub confusions: Vec<Vec<Confusion>>,
}

/// The outcome for one scale: every fold's mIoU at every tau, and the nested choice.
#[derive(Clone, Debug, Serialize)]
pub struct ScaleChoice {
    pub scale: String,
    /// `[tau][fold]` 1:s mIoU and completion IoU, fractions.
    pub miou: Vec<Vec<f64>>,
    pub iou: Vec<Vec<f64>>,
    /// Per fold, the tau the other folds chose, and that fold's (IoU, mIoU) with it.
    pub nested_tau: Vec<f64>,
    pub nested: Vec<(f64, f64)>,
    /// The tau all folds together score best with: what the shipped model gets.
    pub chosen_tau: f64,
    /// Per-class IoU (classes 1..19) pooled over every fold's frames, unadjusted and at `chosen_tau`.
    pub class_iou_before: Vec<f64>,
    pub class_iou_chosen: Vec<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f64
}

/// The index of the best mean over `folds` (first wins a tie, so smaller tau).
fn best(miou: &[Vec<f64>], folds: impl Fn(usize) -> bool + Copy) -> usize {
    let mut best = (0, f64::NEG_INFINITY);
    for (t, row) in miou.iter().enumerate() {
        let m = mean(
            row.iter()
                .enumerate()
                .filter(|(f, _)| folds(*f))
                .map(|(_, x)| *x),
        );
        if m > best.1 + 1e-12 {
            best = (t, m);
        }
    }
    best.0
}

/// Nested choice of tau for every scale from the folds' sweeps (`taus` as swept).
pub fn choose(sweeps: &[FoldSweep], taus: &[f64], scales: &[Scale]) -> Result<Vec<ScaleChoice>> {
    ensure!(
        sweeps.len() >= 2,
        "a nested choice needs at least two folds"
    );
    let k = sweeps.len();
    scales
        .iter()
        .enumerate()
        .map(|(si, scale)| {
            let stat = |f: fn(&Confusion) -> f64| -> Vec<Vec<f64>> {
                (0..taus.len())
                    .map(|t| sweeps.iter().map(|s| f(&s.confusions[t][si])).collect())
                    .collect()
            };
            let miou = stat(Confusion::miou);
            let iou = stat(|c| c.completion().0);
            let (mut nested_tau, mut nested) = (Vec::new(), Vec::new());
            for f in 0..k {
                let t = best(&miou, |g| g != f);
                nested_tau.push(taus[t]);
                nested.push((iou[t][f], miou[t][f]));
            }
            let chosen = best(&miou, |_| true);
            let pooled = |t: usize| {
                let mut c = Confusion::new();
                for s in sweeps {
                    c.merge(&s.confusions[t][si]);
                }
                c.class_iou()[1..].to_vec()
            };
            let none = taus.iter().position(|&t| t == 0.0).unwrap_or(0);
            Ok(ScaleChoice {
                scale: scale.name().to_string(),
                chosen_tau: taus[chosen],
                class_iou_before: pooled(none),
                class_iou_chosen: pooled(chosen),
                miou,
                iou,
                nested_tau,
                nested,
            })
        })
        .collect()
}

/// Markdown: mean IoU / mIoU over folds at each tau and the nested figure, per scale.
pub fn markdown(choices: &[ScaleChoice], taus: &[f64]) -> String {
    let pct = |v: &[f64]| 100.0 * mean(v.iter().copied());
    let mut s = String::from("| scale |");
    for t in taus {
        s += &format!(" tau {t} |");
    }
    s += " nested (tau per fold) | shipped tau |\n|---|";
    s += &"---|".repeat(taus.len() + 2);
    s += "\n";
    for c in choices {
        s += &format!("| 1:{} |", c.scale.trim_start_matches("1_"));
        for t in 0..taus.len() {
            s += &format!(" {:.1} / {:.1} |", pct(&c.iou[t]), pct(&c.miou[t]));
        }
        let ni: Vec<f64> = c.nested.iter().map(|x| x.0).collect();
        let nm: Vec<f64> = c.nested.iter().map(|x| x.1).collect();
        let taus: Vec<String> = c.nested_tau.iter().map(|t| t.to_string()).collect();
        s += &format!(
            " **{:.1} / {:.1}** ({}) | {} |\n",
            pct(&ni),
            pct(&nm),
            taus.join(", "),
            c.chosen_tau
        );
    }
    if let Some(c) = choices.first() {
        s += &format!(
            "\n1:{} per-class IoU, %, pooled over the folds' frames, without and with the shipped tau {} \
             (classes at 0 in both left out):\n\n| class | tau 0 | tau {} |\n|---|---|---|\n",
            c.scale.trim_start_matches("1_"),
            c.chosen_tau,
            c.chosen_tau
        );
        for (k, (b, a)) in c
            .class_iou_before
            .iter()
            .zip(&c.class_iou_chosen)
            .enumerate()
        {
            if *b > 0.0 || *a > 0.0 {
                s += &format!(
                    "| {} | {:.1} | {:.1} |\n",
                    lmsc_runtime::labels::CLASS_NAMES[k + 1],
                    100.0 * b,
                    100.0 * a
                );
            }
        }
    }
    s
}

/// The protocol's outcome with the adjustment: the choice per scale and the shipped shift.
#[derive(Clone, Debug, Serialize)]
pub struct Adjustment {
    pub taus: Vec<f64>,
    pub scales: Vec<ScaleChoice>,
}

impl Adjustment {
    /// The shift each scale's head of the shipped model gets: its chosen tau over `counts`, the class
    /// counts of every real training frame.
    pub fn shipped_biases(
        &self,
        counts: &[u64; NUM_CLASSES],
    ) -> Result<Vec<(Scale, [f32; NUM_CLASSES])>> {
        let q = occupied_shares(counts);
        self.scales
            .iter()
            .map(|c| Ok((c.scale.parse::<Scale>()?, bias(&q, c.chosen_tau))))
            .collect()
    }

    pub fn markdown(&self) -> String {
        markdown(&self.scales, &self.taus)
    }
}

/// Class counts of the real training frames of `sequences`.
pub fn training_counts(real: &RealData, sequences: &[String]) -> Result<[u64; NUM_CLASSES]> {
    let ds = Dataset::open(
        &real.train_root,
        sequences,
        GridDims::SEMANTIC_KITTI,
        "v1.1".parse()?,
    )?;
    ds.class_counts(&ds.frames)
}

/// Sweeps [`TAUS`] over every fold of a finished protocol (each fold's last checkpoint on its held-out
/// frames, the shift from its own training frames) and makes the nested choice; writes
/// `adjust.md` and `adjust.json` into `dir`.
pub fn run(real: &RealData, report: &ProtocolReport, dir: &Path) -> Result<Adjustment> {
    let mut sweeps = Vec::new();
    let mut scales = Vec::new();
    for f in &report.folds {
        let ckpt = RunPaths::new(&protocol::fold_dir(dir, f.fold.index)).last;
        let (net, _) = checkpoint::load(&ckpt, tch::Device::cuda_if_available())
            .with_context(|| format!("loading {}", ckpt.display()))?;
        let q = occupied_shares(&training_counts(real, &f.fold.train)?);
        let biases: Vec<_> = TAUS.iter().map(|&t| bias(&q, t)).collect();
        let ds = Dataset::open(
            &real.eval_root,
            &f.fold.test,
            GridDims::SEMANTIC_KITTI,
            "v1.1".parse()?,
        )?;
        sweeps.push(FoldSweep {
            fold: f.fold.index,
            confusions: sweep(&net, &ds, &biases)?,
        });
        scales = trained_scales(net.config.variant);
        eprintln!("fold {}: swept tau {:?}", f.fold.index, TAUS);
    }
    let adj = Adjustment {
        taus: TAUS.to_vec(),
        scales: choose(&sweeps, &TAUS, &scales)?,
    };
    write_atomic(&dir.join("adjust.md"), adj.markdown().as_bytes())?;
    write_atomic(
        &dir.join("adjust.json"),
        &serde_json::to_vec_pretty(&adj).context("serializing the adjustment")?,
    )?;
    Ok(adj)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shift_favours_rare_classes_is_centred_and_leaves_empty() {
        let mut counts = [0u64; NUM_CLASSES];
        counts[0] = 1_000_000;
        counts[1] = 10; // car: rare
        counts[9] = 900; // road: common
        counts[15] = 90;
        let q = occupied_shares(&counts);
        assert!((q[1..].iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let b = bias(&q, 1.0);
        assert_eq!(b[0], 0.0);
        assert!(b[1] > b[15] && b[15] > b[9], "{b:?}");
        let centred: f64 = (1..NUM_CLASSES).map(|c| q[c] * b[c] as f64).sum();
        assert!(centred.abs() < 1e-5, "{centred}");
        // An absent class gets the floor's boost, finite.
        assert!(b[2].is_finite() && b[2] > b[1]);
        assert_eq!(bias(&q, 0.0), [0.0; NUM_CLASSES]);
    }

    #[test]
    fn apply_shifts_each_heads_logits_by_the_bias_and_only_that_head() {
        use crate::model::{ModelConfig, Variant};
        use lmsc_runtime::grid::GridDims;
        use tch::{Device, Kind};
        tch::manual_seed(0);
        let cfg = ModelConfig {
            grid: GridDims::new(32, 16, 8),
            num_classes: NUM_CLASSES,
            variant: Variant::Multiscale,
        };
        let net = Net::new(cfg, Device::Cpu).unwrap();
        let x = Tensor::rand([1, 32, 16, 8], (Kind::Float, Device::Cpu))
            .ge(0.9)
            .to_kind(Kind::Float);
        let before = net.forward(&x, &Scale::ALL, false).unwrap();
        let mut b = [0.0f32; NUM_CLASSES];
        for (c, v) in b.iter_mut().enumerate() {
            *v = c as f32 * 0.5 - 3.0;
        }
        apply(&net, Scale::S1_4, &b).unwrap();
        let after = net.forward(&x, &Scale::ALL, false).unwrap();
        for (i, s) in Scale::ALL.iter().enumerate() {
            let d = &after[i] - &before[i];
            let want = match s {
                Scale::S1_4 => Tensor::from_slice(&b).view([1, NUM_CLASSES as i64, 1, 1, 1]),
                _ => Tensor::zeros([1, NUM_CLASSES as i64, 1, 1, 1], (Kind::Float, Device::Cpu)),
            };
            let err = (d - want).abs().max().double_value(&[]);
            assert!(err < 1e-4, "scale {s}: {err}");
        }
    }

    #[test]
    fn nested_choice_never_uses_the_folds_own_score() {
        // Fold 0 alone prefers tau index 1; folds 1 and 2 prefer index 0.
        let conf = |miou_class1: bool| {
            let mut c = Confusion::new();
            let (p, g): (Vec<u8>, Vec<u8>) = if miou_class1 {
                (vec![1, 1], vec![1, 1])
            } else {
                (vec![0, 1], vec![1, 1])
            };
            c.add(&p, &g, None).unwrap();
            c
        };
        let sweeps: Vec<FoldSweep> = (0..3)
            .map(|f| FoldSweep {
                fold: f + 1,
                confusions: vec![vec![conf(f != 0)], vec![conf(f == 0)]],
            })
            .collect();
        let ch = choose(&sweeps, &[0.0, 0.5], &[Scale::S1_1]).unwrap();
        assert_eq!(ch[0].nested_tau, vec![0.0, 0.0, 0.0]);
        assert_eq!(ch[0].chosen_tau, 0.0);
        // Fold 0 is scored with tau 0, where it is worse than with its own favourite.
        assert!(ch[0].nested[0].1 < ch[0].miou[1][0]);
        let md = markdown(&ch, &[0.0, 0.5]);
        assert!(md.contains("| 1:1 |") && md.contains("| car |"), "{md}");
        assert!(
            !md.contains("| road |"),
            "classes at 0 both ways are left out: {md}"
        );
    }
}
