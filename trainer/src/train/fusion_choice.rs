//! Choosing the coarse-head fusion of the shipped 1:1 output ([`crate::model::fusion`]) on the
//! protocol's folds, nested like the logit adjustment it follows.
//!
//! A candidate is a pair of weights of [`PAIRS`], a 1:8 weight of [`W8`] and a 1:1 logit adjustment
//! of [`fine_settings`]: the 1:1 head's setting is chosen again on the fused scores, since the coarse
//! terms bring rare-class boosts and completed space of their own (on the `runs/r18` folds, fused
//! scores wanted a stronger tau and a positive empty shift where the plain 1:1 head wanted neither).
//! The 1:2, 1:4 and 1:8 heads keep the adjustment the previous stage chose for them. Each fold's last
//! checkpoint scores its held-out frames at every candidate; fold `f`'s own figure uses the coarse
//! heads' *nested* adjustment (chosen by the other folds) and the candidate the other folds score best
//! with under it; the shipped candidate is the best over every fold under the shipped adjustment. So
//! no fold's frames choose what it is scored with.

use super::evaluate::{batch_tensors, eval_loader, to_u8};
use super::logit_adjust::{write_report, Adjustment, HeldOut, Scorer, Setting};
use super::protocol::ProtocolReport;
use crate::data::real::RealData;
use crate::model::Fusion;
use anyhow::{ensure, Context, Result};
use lmsc_runtime::grid::{Scale, NUM_CLASSES};
use lmsc_runtime::metrics::Confusion;
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::{Kind, Tensor};

/// The (1:2, 1:4) weight pairs tried, no fusion first (a tie keeps the plain 1:1 head). On the
/// `runs/r18` folds a 1:2 weight of 0.5 beat 1, 1.5 and 2 with every 1:4 weight, and beat 0 at 1:4
/// 0.25 (9.76 against 9.50 nested-free mIoU) and 0.5 (9.93 against 9.84); the 1:4 weight rose to the
/// edge of that grid (0.5). So 1:2 stays at 0.5, with one 1:2-free reference, and 1:4 reaches 1.
pub const PAIRS: [(f32, f32); 6] = [
    (0.0, 0.0),
    (0.0, 0.5),
    (0.5, 0.25),
    (0.5, 0.5),
    (0.5, 0.75),
    (0.5, 1.0),
];

/// The 1:8 weights tried with every pair. Only 0: on the `runs/r22` folds (2026-12-25) 1:8 weights
/// of 0.25 and 0.5 never beat the best pair without one (10.16 against 10.20 mIoU, shipped
/// adjustment), and the three times larger grid lowered the nested figure to 60.6 / 9.97 (60.9 /
/// 10.14 without them): more candidates, more choosing on noise. The fused graph and the runtime
/// take a 1:8 term; the grid can try one again here.
pub const W8: [f32; 1] = [0.0];

/// Every weight triple `(w_1:2, w_1:4, w_1:8)` tried: each pair of [`PAIRS`] with each of [`W8`],
/// the 1:8-free ones first (so a tie keeps the earlier grid's choice).
pub fn grid() -> Vec<(f32, f32, f32)> {
    W8.iter()
        .flat_map(|&w8| PAIRS.iter().map(move |&(w2, w4)| (w2, w4, w8)))
        .collect()
}

/// The 1:1 adjustments tried with each weight pair: tau from the plain head's choice (0.75 on the
/// `runs/r17` folds) up, the floor it chose, empty shifts from 0 up (`runs/r18` chose tau 1 with +0.75,
/// the edge of its grid then, so the shifts reach further now; `runs/r22` and `runs/r24` chose +1.25,
/// the edge again, and one r22 fold tau 1.25, so both grids grew on 2026-12-25: `runs/r24`'s Lovász
/// heads went from 58.9 / 10.16 to 61.2 / 10.64 nested with it; tau from 0.5 and shifts to +3, tried
/// with the 1:8 weights, are not kept). Each (tau, floor) is one ranking of the occupied classes for
/// all its shifts, so taus cost and shifts hardly do.
pub fn fine_settings() -> Vec<Setting> {
    let mut v = Vec::new();
    for tau in [0.75, 1.0, 1.25, 1.5] {
        for empty in [0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0] {
            v.push(Setting {
                tau,
                floor: 3e-2,
                empty,
            });
        }
    }
    v
}

/// What the choice maximizes: the 1:1 mIoU, over every candidate or (with `iou_tolerance`, a
/// fraction) over those whose IoU is within that of the best candidate's IoU. The mIoU alone walks
/// the Lovász heads to the grid's strongest coarse terms, where IoU falls (docs/experiments.md, "A
/// fusion choice that keeps the IoU").
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Objective {
    pub iou_tolerance: Option<f64>,
}

impl std::fmt::Display for Objective {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.iou_tolerance {
            None => write!(f, "the best mIoU"),
            Some(t) => write!(
                f,
                "the best mIoU within {} IoU points of the best IoU",
                100.0 * t
            ),
        }
    }
}

/// One candidate: the fusion weights and the 1:1 head's adjustment.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub w2: f32,
    pub w4: f32,
    /// Candidates chosen before the 1:8 term existed read as 0.
    #[serde(default)]
    pub w8: f32,
    pub fine: Setting,
}

impl Candidate {
    /// The fusion these weights make.
    pub fn fusion(&self) -> Fusion {
        Fusion::new(&[
            (Scale::S1_2, self.w2),
            (Scale::S1_4, self.w4),
            (Scale::S1_8, self.w8),
        ])
    }
}

impl std::fmt::Display for Candidate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "w_1:2 {}, w_1:4 {}, ", self.w2, self.w4)?;
        if self.w8 != 0.0 {
            write!(f, "w_1:8 {}, ", self.w8)?;
        }
        write!(f, "1:1 {}", self.fine)
    }
}

/// The outcome: per fold, the candidate chosen without it and its 1:1 (IoU, mIoU) with it; the
/// shipped candidate; and each weight pair's best 1:1 setting under the shipped adjustment.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FusionChoice {
    pub candidates: Vec<Candidate>,
    /// `[candidate][fold]` 1:1 (IoU, mIoU) under the shipped adjustment of the coarse heads.
    pub shipped_adjustment: Vec<Vec<(f64, f64)>>,
    /// Per fold: the candidate the other folds chose, and its (IoU, mIoU) with it.
    pub nested_choice: Vec<Candidate>,
    pub nested: Vec<(f64, f64)>,
    /// Per fold, the previous stage's nested 1:1 figure (no fusion): what this stage starts from.
    pub unfused: Vec<(f64, f64)>,
    pub chosen: Candidate,
    /// Per fold, the 1:1 per-class IoU of its nested figure (`nested`), classes in label order.
    #[serde(default)]
    pub nested_class_iou: Vec<Vec<f64>>,
    /// The same, every fold's held-out frames in one confusion matrix.
    #[serde(default)]
    pub nested_class_iou_pooled: Vec<f64>,
    /// What chose it (choices written before it existed read as the best mIoU, which they were).
    #[serde(default)]
    pub objective: Objective,
}

/// The LMSCNet paper's 1:1 per-class IoU (%, SemanticKITTI test set, Table 1) for the classes issue
/// 40 compares against; the others are left out rather than quoted from memory.
pub const PAPER_CLASS_IOU: [(&str, f64); 10] = [
    ("road", 64.0),
    ("sidewalk", 33.1),
    ("parking", 24.9),
    ("building", 38.7),
    ("car", 29.5),
    ("vegetation", 40.5),
    ("trunk", 19.0),
    ("terrain", 30.8),
    ("fence", 20.5),
    ("pole", 15.7),
];

fn mean(v: &[(f64, f64)]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    (
        v.iter().map(|x| x.0).sum::<f64>() / n,
        v.iter().map(|x| x.1).sum::<f64>() / n,
    )
}

impl FusionChoice {
    pub fn fusion(&self) -> Fusion {
        self.chosen.fusion()
    }

    pub fn nested_mean(&self) -> (f64, f64) {
        mean(&self.nested)
    }

    pub fn unfused_mean(&self) -> (f64, f64) {
        mean(&self.unfused)
    }

    /// Markdown: per weight pair, its best 1:1 setting's mean IoU / mIoU over folds (shipped
    /// adjustment), then the nested figure against the unfused one, and the shipped candidate.
    pub fn markdown(&self) -> String {
        let mut s = String::from(
            "1:1 IoU / mIoU (%), mean over folds, coarse heads with the shipped adjustment; per weight \
             triple its best 1:1 adjustment\n\n| w_1:2 | w_1:4 | w_1:8 | best 1:1 adjustment | IoU / mIoU |\n|---|---|---|---|---|\n",
        );
        for (w2, w4, w8) in grid() {
            let best = self
                .candidates
                .iter()
                .enumerate()
                .filter(|(_, c)| c.w2 == w2 && c.w4 == w4 && c.w8 == w8)
                .map(|(i, c)| (c, mean(&self.shipped_adjustment[i])))
                .fold(None::<(&Candidate, (f64, f64))>, |b, x| match b {
                    Some(b) if b.1 .1 >= x.1 .1 => Some(b),
                    _ => Some(x),
                });
            if let Some((c, (u, m))) = best {
                s += &format!(
                    "| {w2} | {w4} | {w8} | {} | {:.1} / {:.2} |\n",
                    c.fine,
                    100.0 * u,
                    100.0 * m
                );
            }
        }
        let (nu, nm) = self.nested_mean();
        let (uu, um) = self.unfused_mean();
        s += &format!(
            "\nnested (each fold scored with the candidate the other folds chose, by {}): 1:1 {:.1} / {:.2}, \
             against {:.1} / {:.2} unfused (the adjustment stage's nested figure); per fold: {}\n\n\
             shipped: {}\n",
            self.objective,
            100.0 * nu,
            100.0 * nm,
            100.0 * uu,
            100.0 * um,
            self.nested_choice
                .iter()
                .map(|c| format!("({c})"))
                .collect::<Vec<_>>()
                .join(", "),
            self.chosen
        );
        s += &self.class_markdown();
        s
    }

    /// The nested figure per class beside the paper's (empty for a choice written before it was kept).
    pub fn class_markdown(&self) -> String {
        if self.nested_class_iou.is_empty() || self.nested_class_iou_pooled.len() != NUM_CLASSES {
            return String::new();
        }
        let mut s = String::from(
            "\n1:1 per-class IoU of the nested figure, % (mean ± sd over folds, and pooled over their \
             held-out frames), beside the LMSCNet paper's 1:1 row (SemanticKITTI test set, Table 1: other \
             frames, the same classes and metric) and half of it:\n\n\
             | class | nested, folds | nested, pooled | paper | half the paper |\n|---|---|---|---|---|\n",
        );
        for c in 1..NUM_CLASSES {
            let name = lmsc_runtime::labels::CLASS_NAMES[c];
            let v: Vec<f64> = self
                .nested_class_iou
                .iter()
                .filter_map(|f| f.get(c).map(|x| 100.0 * x))
                .collect();
            let (m, sd) = super::protocol::mean_sd(&v);
            let paper = PAPER_CLASS_IOU.iter().find(|p| p.0 == name).map(|p| p.1);
            s += &format!(
                "| {name} | {m:.1} ± {sd:.1} | {:.1} | {} | {} |\n",
                100.0 * self.nested_class_iou_pooled[c],
                paper.map_or("-".into(), |p| format!("{p:.1}")),
                paper.map_or("-".into(), |p| format!("{:.1}", p / 2.0)),
            );
        }
        s
    }
}

/// `a + nearest_upsample(b, f)` on `[B, C, X, Y, Z]`, by broadcasting (no upsampled copy of `b`).
fn add_up(a: &Tensor, b: &Tensor, f: i64) -> Result<Tensor> {
    crate::model::net::add_upsampled(a, b, f)
}

/// `fine + up(w_2 lp_2 + up(w_4 lp_4 + ...))` over `terms` (finest first, each half the next's
/// resolution), summed coarsest first as the fused graph sums; zero-weight terms are left out, as
/// [`Fusion::active`] leaves them out of the graph.
pub(crate) fn fused_sum(fine: &Tensor, terms: &[(&Tensor, f32)]) -> Result<Tensor> {
    let mut acc: Option<(Tensor, i64)> = None;
    for (i, &(lp, w)) in terms.iter().enumerate().rev() {
        if w == 0.0 {
            continue;
        }
        let term = lp * f64::from(w);
        let f = 2i64 << i;
        acc = Some(match acc {
            None => (term, f),
            Some((a, fa)) => (add_up(&term, &a, fa / f)?, f),
        });
    }
    match acc {
        None => Ok(fine.shallow_clone()),
        Some((prior, f)) => add_up(fine, &prior, f),
    }
}

/// The setting an adjustment gives `scale` (nested for `fold`, or the shipped one).
pub(crate) fn setting(
    adj: &Adjustment,
    scale: Scale,
    fold: Option<usize>,
) -> Result<(Setting, (f64, f64))> {
    let c = adj
        .scales
        .iter()
        .find(|c| c.scale == scale.name())
        .with_context(|| format!("the logit adjustment has no {scale} head"))?;
    Ok(match fold {
        Some(f) => (
            *c.nested_setting
                .get(f)
                .with_context(|| format!("the logit adjustment has no fold {f}"))?,
            c.nested.get(f).copied().unwrap_or_default(),
        ),
        None => (c.chosen, (0.0, 0.0)),
    })
}

/// Scores every candidate on every fold and makes the nested choice; writes `fusion.md` and
/// `fusion.json` into `dir`.
pub fn run(
    real: &RealData,
    report: &ProtocolReport,
    adj: &Adjustment,
    objective: Objective,
    dir: &Path,
) -> Result<FusionChoice> {
    run_observed(real, report, adj, objective, dir, |_, _| Ok(()))
}

/// One held-out batch as the fusion stage sees it, for a caller that scores more in the same pass.
pub struct HeldOutBatch<'a> {
    /// The logits at 1:1, 1:2, 1:4 and 1:8.
    pub outs: &'a [Tensor],
    /// The input occupancy.
    pub x: &'a Tensor,
    /// The 1:1 labels.
    pub gt: &'a [u8],
    /// The fold's class shares, which the adjustments are made of.
    pub shares: &'a [f64; NUM_CLASSES],
}

/// [`run`], handing each fold's batches to `also(fold, batch)` after their forward pass, so a caller
/// scoring other choices on the same folds (`trainer beams`) does not run the folds again.
pub fn run_observed(
    real: &RealData,
    report: &ProtocolReport,
    adj: &Adjustment,
    objective: Objective,
    dir: &Path,
    mut also: impl FnMut(usize, &HeldOutBatch) -> Result<()>,
) -> Result<FusionChoice> {
    let k = report.folds.len();
    ensure!(k >= 2, "a nested choice needs at least two folds");
    let triples = grid();
    let fine = fine_settings();
    let candidates: Vec<Candidate> = triples
        .iter()
        .flat_map(|&(w2, w4, w8)| {
            fine.iter().map(move |&s| Candidate {
                w2,
                w4,
                w8,
                fine: s,
            })
        })
        .collect();
    let scales = [Scale::S1_1, Scale::S1_2, Scale::S1_4, Scale::S1_8];
    // The coarse heads' adjustments: each fold's nested one, then the shipped one; alike ones once.
    let adjustments: Vec<Option<usize>> = (0..k).map(Some).chain([None]).collect();
    let mut distinct: Vec<[Setting; 3]> = Vec::new();
    let mut which = Vec::with_capacity(adjustments.len());
    let mut unfused = Vec::with_capacity(k);
    for a in &adjustments {
        if a.is_some() {
            unfused.push(setting(adj, Scale::S1_1, *a)?.1);
        }
        let s = [
            setting(adj, Scale::S1_2, *a)?.0,
            setting(adj, Scale::S1_4, *a)?.0,
            setting(adj, Scale::S1_8, *a)?.0,
        ];
        which.push(match distinct.iter().position(|d| *d == s) {
            Some(i) => i,
            None => {
                distinct.push(s);
                distinct.len() - 1
            }
        });
    }
    // conf[distinct adjustment][fold][candidate], the candidates triple-major as `candidates`.
    let mut conf = vec![vec![vec![Confusion::new(); candidates.len()]; k]; distinct.len()];
    for (g, f) in report.folds.iter().enumerate() {
        let HeldOut {
            net,
            shares: q,
            frames: ds,
        } = HeldOut::load(real, &f.fold, dir)?;
        let device = net.device();
        let bias = |s: &Setting| s.bias_tensor(&q, device);
        let scorer = Scorer::new(&fine, &q, device);
        for b in eval_loader(&ds, None, 1) {
            let b = b?;
            let (x, targets) = batch_tensors(&b, &scales, device)?;
            let gt = to_u8(&targets[0])?;
            let outs = tch::no_grad(|| net.forward(&x, &scales, false))?;
            let batch = HeldOutBatch {
                outs: &outs,
                x: &x,
                gt: &gt,
                shares: &q,
            };
            tch::no_grad(|| also(g, &batch))?;
            for (ai, [s12, s14, s18]) in distinct.iter().enumerate() {
                tch::no_grad(|| -> Result<()> {
                    let lp2 = (&outs[1] + bias(s12)).f_log_softmax(1, Kind::Float)?;
                    let lp4 = (&outs[2] + bias(s14)).f_log_softmax(1, Kind::Float)?;
                    let lp8 = (&outs[3] + bias(s18)).f_log_softmax(1, Kind::Float)?;
                    for (pi, &(w2, w4, w8)) in triples.iter().enumerate() {
                        // As the fused graph sums: l_1:1 + up(w2 lp2 + up(w4 lp4 + up(w8 lp8)));
                        // the scorer adds each 1:1 setting's bias.
                        let scores = fused_sum(&outs[0], &[(&lp2, w2), (&lp4, w4), (&lp8, w8)])?;
                        let at = pi * fine.len();
                        let confs = &mut conf[ai][g][at..at + fine.len()];
                        scorer.score(&scores, &x, Scale::S1_1, &gt, confs)?;
                    }
                    Ok(())
                })?;
            }
        }
        eprintln!(
            "fold {}: scored {} candidates ({} weight triples x {} 1:1 adjustments) under {} coarse adjustments",
            f.fold.index,
            candidates.len(),
            triples.len(),
            fine.len(),
            distinct.len()
        );
    }
    let figure = |c: &Confusion| (c.completion().0, c.miou());
    let (picks, ship) = nested_choice(
        k,
        candidates.len(),
        |a, g, c| figure(&conf[which[a]][g][c]),
        objective.iou_tolerance,
    );
    let nested_choice = picks.iter().map(|&c| candidates[c]).collect();
    let nested = picks
        .iter()
        .enumerate()
        .map(|(f, &c)| figure(&conf[which[f]][f][c]))
        .collect();
    let mut pooled = Confusion::new();
    let nested_class_iou = picks
        .iter()
        .enumerate()
        .map(|(f, &c)| {
            let m = &conf[which[f]][f][c];
            pooled.merge(m);
            m.class_iou().to_vec()
        })
        .collect();
    let shipped = adjustments.len() - 1;
    let chosen = candidates[ship];
    let choice = FusionChoice {
        shipped_adjustment: (0..candidates.len())
            .map(|ci| {
                (0..k)
                    .map(|g| figure(&conf[which[shipped]][g][ci]))
                    .collect()
            })
            .collect(),
        candidates,
        nested_choice,
        nested,
        unfused,
        chosen,
        nested_class_iou,
        nested_class_iou_pooled: pooled.class_iou().to_vec(),
        objective,
    };
    write_report(dir, "fusion", &choice.markdown(), &choice)?;
    Ok(choice)
}

/// Which candidate each fold is scored with, and which one ships, from `figure(adjustment, fold,
/// candidate)` = (IoU, mIoU) over `k` folds and `n` candidates (adjustment `f < k`: fold f's nested
/// one of the coarse heads; `k`: the shipped one). Fold f gets the best mean over the *other* folds
/// under its own nested adjustment; the shipped candidate is the best mean over every fold under the
/// shipped adjustment. Best is the highest mIoU, among the candidates whose mean IoU is within
/// `iou_tolerance` of the highest when one is given. The first best wins a tie, so candidate 0 (no
/// fusion) stays unless another beats it.
fn nested_choice(
    k: usize,
    n: usize,
    figure: impl Fn(usize, usize, usize) -> (f64, f64),
    iou_tolerance: Option<f64>,
) -> (Vec<usize>, usize) {
    let best = |a: usize, use_fold: &dyn Fn(usize) -> bool| {
        let means: Vec<(f64, f64)> = (0..n)
            .map(|c| {
                let v: Vec<(f64, f64)> = (0..k)
                    .filter(|&g| use_fold(g))
                    .map(|g| figure(a, g, c))
                    .collect();
                mean(&v)
            })
            .collect();
        let floor = iou_tolerance.map_or(f64::NEG_INFINITY, |t| {
            means.iter().map(|m| m.0).fold(f64::NEG_INFINITY, f64::max) - t - 1e-12
        });
        let mut b = (0, f64::NEG_INFINITY);
        for (c, &(iou, miou)) in means.iter().enumerate() {
            if iou >= floor && miou > b.1 + 1e-12 {
                b = (c, miou);
            }
        }
        b.0
    };
    let picks = (0..k).map(|f| best(f, &|g| g != f)).collect();
    (picks, best(k, &|_| true))
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::grid::GridDims;

    /// A fold's own frames never pick its candidate: fold 0's frames favour candidate 1 strongly, the
    /// others favour candidate 0 a little. Under adjustment 2 (fold 2's nested one) candidate 2 leads
    /// everywhere, so fold 2 must be scored with it: the choice reads the fold's own adjustment.
    #[test]
    fn each_fold_gets_the_candidate_the_other_folds_chose_under_its_adjustment() {
        let miou = |a: usize, g: usize, c: usize| match (a, g, c) {
            (2, _, 2) => 0.95,
            (_, _, 2) => 0.0,
            (_, 0, 1) => 0.9,
            (_, 0, 0) => 0.1,
            (_, _, 0) => 0.5,
            (_, _, _) => 0.4,
        };
        let (picks, shipped) = nested_choice(3, 3, |a, g, c| (0.0, miou(a, g, c)), None);
        // Fold 0 (others 1, 2): 0.5 > 0.4 -> 0. Fold 1 (others 0, 2): (0.1+0.5)/2 < (0.9+0.4)/2 -> 1.
        assert_eq!(picks, vec![0, 1, 2]);
        // Shipped (adjustment 3), every fold: (0.1+0.5+0.5)/3 < (0.9+0.4+0.4)/3 -> 1.
        assert_eq!(shipped, 1);
        // A tie keeps the first candidate (no fusion).
        assert_eq!(
            nested_choice(2, 3, |_, _, _| (0.0, 0.3), None),
            (vec![0, 0], 0)
        );
    }

    /// With a tolerance the mIoU is maximized only among candidates near the best IoU: candidate 2
    /// has the most mIoU (fold 2's frames above all) but 1.5 points less IoU than candidate 0, so 0.5
    /// points leave it out and 2 points let it in.
    #[test]
    fn an_iou_tolerance_keeps_the_choice_near_the_best_iou() {
        let fig = |_a: usize, g: usize, c: usize| match (g, c) {
            (2, 2) => (0.605, 0.90),
            (_, 0) => (0.620, 0.100),
            (_, 1) => (0.617, 0.103),
            (_, _) => (0.605, 0.110),
        };
        assert_eq!(nested_choice(3, 3, fig, None), (vec![2, 2, 2], 2));
        assert_eq!(nested_choice(3, 3, fig, Some(0.005)), (vec![1, 1, 1], 1));
        assert_eq!(nested_choice(3, 3, fig, Some(0.02)), (vec![2, 2, 2], 2));
        // Zero tolerance: the best IoU alone.
        assert_eq!(nested_choice(3, 3, fig, Some(0.0)), (vec![0, 0, 0], 0));
    }

    /// The per-class table puts each class's nested figure beside the paper's and half of it, and a
    /// choice written before the per-class figures were kept renders none.
    #[test]
    fn the_class_table_sets_the_nested_figure_beside_the_paper() {
        let c = Candidate {
            w2: 0.5,
            w4: 0.5,
            w8: 0.0,
            fine: Setting::NONE,
        };
        let mut fc = FusionChoice {
            candidates: vec![c],
            shipped_adjustment: vec![vec![(0.6, 0.1); 2]],
            nested_choice: vec![c; 2],
            nested: vec![(0.6, 0.1); 2],
            unfused: vec![(0.6, 0.1); 2],
            chosen: c,
            nested_class_iou: Vec::new(),
            nested_class_iou_pooled: Vec::new(),
            objective: Objective::default(),
        };
        assert!(fc.class_markdown().is_empty());
        let road = lmsc_runtime::labels::CLASS_NAMES
            .iter()
            .position(|n| *n == "road")
            .unwrap();
        let mut a = vec![0.0; NUM_CLASSES];
        let mut b = vec![0.0; NUM_CLASSES];
        (a[road], b[road]) = (0.40, 0.50);
        fc.nested_class_iou = vec![a, b];
        fc.nested_class_iou_pooled = vec![0.0; NUM_CLASSES];
        fc.nested_class_iou_pooled[road] = 0.46;
        let md = fc.class_markdown();
        assert!(
            md.contains("| road | 45.0 ± 5.0 | 46.0 | 64.0 | 32.0 |"),
            "{md}"
        );
        assert!(md.contains("| bicycle | 0.0 ± 0.0 | 0.0 | - | - |"), "{md}");
        assert!(!md.contains("| empty |") && fc.markdown().ends_with(&md));
    }

    #[test]
    fn the_grid_starts_from_no_fusion_and_tries_each_triple_once() {
        let g = grid();
        assert_eq!(g[0], (0.0, 0.0, 0.0));
        assert!(g.contains(&(0.5, 0.5, 0.0)) && g.contains(&(0.0, 0.5, 0.0)));
        assert!(g.contains(&(0.5, 0.75, 0.0)) && g.len() == PAIRS.len() * W8.len());
        // The earlier grid's pairs come first, so a tie keeps its choice.
        assert!(g[..PAIRS.len()].iter().all(|t| t.2 == 0.0));
        for (i, p) in g.iter().enumerate() {
            assert!(!g[..i].contains(p), "{p:?} twice");
        }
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
            .forward(
                &x,
                &[Scale::S1_1, Scale::S1_2, Scale::S1_4, Scale::S1_8],
                false,
            )
            .unwrap();
        let lp: Vec<Tensor> = outs[1..]
            .iter()
            .map(|o| o.log_softmax(1, Kind::Float))
            .collect();
        // Every term, a gap in the middle, and the 1:8 term alone.
        for (w2, w4, w8) in [(1.5f32, 0.5f32, 0.25f32), (0.5, 0.0, 0.5), (0.0, 0.0, 1.0)] {
            let here = fused_sum(&outs[0], &[(&lp[0], w2), (&lp[1], w4), (&lp[2], w8)]).unwrap();
            let c = Candidate {
                w2,
                w4,
                w8,
                fine: Setting::NONE,
            };
            net.set_fusion(c.fusion()).unwrap();
            let graph = &net.forward(&x, &[Scale::S1_1], false).unwrap()[0];
            let err = (&here - graph).abs().max().double_value(&[]);
            assert!(err < 1e-5, "{c}: {err}");
            let moved = (&here - &outs[0]).abs().max().double_value(&[]);
            assert!(moved > 0.1, "{c}: the fusion moved nothing: {moved}");
        }
    }
}
