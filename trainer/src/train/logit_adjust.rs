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
//! The shares are floored: a class rarer than the floor gets the floor's boost. The network has seen
//! too few voxels of a very rare class to rank it, so an unbounded boost hands that class the voxels
//! of a neighbour it does know (on the `runs/r16` folds, tau 0.5 moved pooled 1:1 car 3.7 -> 0.8 IoU,
//! towards the rarer truck and other-vehicle).
//!
//! The setting (`tau`, floor) is chosen per scale from the protocol's folds, nested: a fold's figure
//! uses the setting the *other* folds score best with, so no fold's own frames pick what it is scored
//! with.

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
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::Tensor;

/// The strengths tried (0 = the network as trained; 1 = the prior fully divided out).
pub const TAUS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

/// Share floors tried with every tau > 0; the first also keeps an absent class's boost finite.
pub const FLOORS: [f64; 4] = [1e-4, 1e-3, 1e-2, 3e-2];

/// One adjustment: strength and share floor.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub tau: f64,
    pub floor: f64,
}

impl Setting {
    /// The network as trained.
    pub const NONE: Setting = Setting {
        tau: 0.0,
        floor: FLOORS[0],
    };

    /// Every setting the sweep tries: the network as trained, then each tau > 0 of [`TAUS`] with each
    /// of [`FLOORS`] (tau 0 shifts nothing whatever the floor, so it comes once).
    pub fn grid() -> Vec<Setting> {
        let mut v = vec![Setting::NONE];
        for &tau in TAUS.iter().filter(|&&t| t > 0.0) {
            v.extend(FLOORS.iter().map(|&floor| Setting { tau, floor }));
        }
        v
    }

    /// The logit shift: `-tau * (ln q_c - sum_k q_k ln q_k)` for the occupied classes, each share
    /// floored at `floor`; 0 for empty.
    pub fn bias(&self, shares: &[f64; NUM_CLASSES]) -> [f32; NUM_CLASSES] {
        let ln: Vec<f64> = shares.iter().map(|&q| q.max(self.floor).ln()).collect();
        let centre: f64 = (1..NUM_CLASSES).map(|c| shares[c] * ln[c]).sum();
        let mut b = [0.0f32; NUM_CLASSES];
        for c in 1..NUM_CLASSES {
            b[c] = (-self.tau * (ln[c] - centre)) as f32;
        }
        b
    }
}

impl std::fmt::Display for Setting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.tau == 0.0 {
            write!(f, "tau 0")
        } else {
            write!(f, "tau {}, floor {:e}", self.tau, self.floor)
        }
    }
}

/// Each occupied class's share of the labelled (occupied, valid) voxels; index 0 (empty) is 0.
pub fn occupied_shares(counts: &[u64; NUM_CLASSES]) -> [f64; NUM_CLASSES] {
    let occupied: u64 = counts[1..].iter().sum();
    let mut q = [0.0; NUM_CLASSES];
    for c in 1..NUM_CLASSES {
        q[c] = counts[c] as f64 / occupied.max(1) as f64;
    }
    q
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

/// Per fold, per setting, per scale: the held-out frames' confusion.
#[derive(Clone, Debug)]
pub struct FoldSweep {
    pub fold: usize,
    pub confusions: Vec<Vec<Confusion>>,
}

/// The outcome for one scale: every fold's mIoU at every setting, and the nested choice.
#[derive(Clone, Debug, Serialize)]
pub struct ScaleChoice {
    pub scale: String,
    /// `[setting][fold]` 1:s mIoU and completion IoU, fractions.
    pub miou: Vec<Vec<f64>>,
    pub iou: Vec<Vec<f64>>,
    /// Per fold, the setting the other folds chose, and that fold's (IoU, mIoU) with it.
    pub nested_setting: Vec<Setting>,
    pub nested: Vec<(f64, f64)>,
    /// The setting all folds together score best with: what the shipped model gets.
    pub chosen: Setting,
    /// Per-class IoU (classes 1..19) pooled over every fold's frames, unadjusted and at `chosen`.
    pub class_iou_before: Vec<f64>,
    pub class_iou_chosen: Vec<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f64
}

/// The index of the best mean over `folds` (first wins a tie: smaller tau, then smaller floor).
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

/// Nested choice of a setting for every scale from the folds' sweeps (`settings` as swept).
pub fn choose(
    sweeps: &[FoldSweep],
    settings: &[Setting],
    scales: &[Scale],
) -> Result<Vec<ScaleChoice>> {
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
                (0..settings.len())
                    .map(|t| sweeps.iter().map(|s| f(&s.confusions[t][si])).collect())
                    .collect()
            };
            let miou = stat(Confusion::miou);
            let iou = stat(|c| c.completion().0);
            let (mut nested_setting, mut nested) = (Vec::new(), Vec::new());
            for f in 0..k {
                let t = best(&miou, |g| g != f);
                nested_setting.push(settings[t]);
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
            let none = settings.iter().position(|s| s.tau == 0.0).unwrap_or(0);
            Ok(ScaleChoice {
                scale: scale.name().to_string(),
                chosen: settings[chosen],
                class_iou_before: pooled(none),
                class_iou_chosen: pooled(chosen),
                miou,
                iou,
                nested_setting,
                nested,
            })
        })
        .collect()
}

/// Markdown: mean IoU / mIoU over folds at each setting (rows) per scale (columns), the nested figure
/// and the shipped setting; then 1:1's per-class IoU without and with its shipped setting.
pub fn markdown(choices: &[ScaleChoice], settings: &[Setting]) -> String {
    let pct = |v: &[f64]| 100.0 * mean(v.iter().copied());
    let scale = |c: &ScaleChoice| format!("1:{}", c.scale.trim_start_matches("1_"));
    let mut s = String::from("| setting |");
    for c in choices {
        s += &format!(" {} |", scale(c));
    }
    s += "\n|---|";
    s += &"---|".repeat(choices.len());
    s += "\n";
    for (t, setting) in settings.iter().enumerate() {
        s += &format!("| {setting} |");
        for c in choices {
            let mark = if c.chosen == *setting { "*" } else { "" };
            s += &format!(
                " {mark}{:.1} / {:.1}{mark} |",
                pct(&c.iou[t]),
                pct(&c.miou[t])
            );
        }
        s += "\n";
    }
    s += "| **nested** (each fold with the others' choice) |";
    for c in choices {
        let ni: Vec<f64> = c.nested.iter().map(|x| x.0).collect();
        let nm: Vec<f64> = c.nested.iter().map(|x| x.1).collect();
        s += &format!(" **{:.1} / {:.1}** |", pct(&ni), pct(&nm));
    }
    s += "\n\n*: the setting all folds chose, which the shipped heads carry. Per fold, the others chose:\n\n";
    for c in choices {
        let per: Vec<String> = c.nested_setting.iter().map(|t| format!("({t})")).collect();
        s += &format!("- {}: {}\n", scale(c), per.join(", "));
    }
    if let Some(c) = choices.first() {
        s += &format!(
            "\n{} per-class IoU, %, pooled over the folds' frames, without and with the shipped {} \
             (classes at 0 in both left out):\n\n| class | tau 0 | {} |\n|---|---|---|\n",
            scale(c),
            c.chosen,
            c.chosen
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
    pub settings: Vec<Setting>,
    pub scales: Vec<ScaleChoice>,
}

impl Adjustment {
    /// The shift each scale's head of the shipped model gets: its chosen setting over `counts`, the
    /// class counts of every real training frame.
    pub fn shipped_biases(
        &self,
        counts: &[u64; NUM_CLASSES],
    ) -> Result<Vec<(Scale, [f32; NUM_CLASSES])>> {
        let q = occupied_shares(counts);
        self.scales
            .iter()
            .map(|c| Ok((c.scale.parse::<Scale>()?, c.chosen.bias(&q))))
            .collect()
    }

    pub fn markdown(&self) -> String {
        markdown(&self.scales, &self.settings)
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

/// Sweeps [`Setting::grid`] over every fold of a finished protocol (each fold's last checkpoint on its held-out
/// frames, the shift from its own training frames) and makes the nested choice; writes
/// `adjust.md` and `adjust.json` into `dir`.
pub fn run(real: &RealData, report: &ProtocolReport, dir: &Path) -> Result<Adjustment> {
    let settings = Setting::grid();
    let mut sweeps = Vec::new();
    let mut scales = Vec::new();
    for f in &report.folds {
        let ckpt = RunPaths::new(&protocol::fold_dir(dir, f.fold.index)).last;
        let (net, _) = checkpoint::load(&ckpt, tch::Device::cuda_if_available())
            .with_context(|| format!("loading {}", ckpt.display()))?;
        let q = occupied_shares(&training_counts(real, &f.fold.train)?);
        let biases: Vec<_> = settings.iter().map(|s| s.bias(&q)).collect();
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
        eprintln!(
            "fold {}: swept {} settings (tau {:?} x floor {:?})",
            f.fold.index,
            settings.len(),
            TAUS,
            FLOORS
        );
    }
    let adj = Adjustment {
        scales: choose(&sweeps, &settings, &scales)?,
        settings,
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
        let full = |tau| Setting {
            tau,
            floor: FLOORS[0],
        };
        let b = full(1.0).bias(&q);
        assert_eq!(b[0], 0.0);
        assert!(b[1] > b[15] && b[15] > b[9], "{b:?}");
        let centred: f64 = (1..NUM_CLASSES).map(|c| q[c] * b[c] as f64).sum();
        assert!(centred.abs() < 1e-5, "{centred}");
        // An absent class gets the floor's boost, finite.
        assert!(b[2].is_finite() && b[2] > b[1]);
        assert_eq!(full(0.0).bias(&q), [0.0; NUM_CLASSES]);
    }

    #[test]
    fn a_floor_gives_every_rarer_class_the_floors_boost_and_leaves_the_common_ones_ranked() {
        let mut counts = [0u64; NUM_CLASSES];
        counts[1] = 300; // car: 3%
        counts[4] = 20; // truck: 0.2%
        counts[18] = 5; // pole: 0.05%
        counts[9] = 9_675; // road
        let q = occupied_shares(&counts);
        let b = Setting {
            tau: 0.5,
            floor: 1e-2,
        }
        .bias(&q);
        assert!((b[4] - b[18]).abs() < 1e-6, "both under the floor: {b:?}");
        assert!(b[4] > b[1] && b[1] > b[9], "{b:?}");
        // Car to truck: the floor's gap, 0.5 * ln(3% / 1%), not 0.5 * ln(3% / 0.2%).
        assert!((b[4] - b[1] - 0.5 * 3f32.ln()).abs() < 1e-4, "{b:?}");
        let unfloored = Setting {
            tau: 0.5,
            floor: 1e-4,
        }
        .bias(&q);
        assert!(unfloored[4] - unfloored[1] > b[4] - b[1] + 0.5);
        let grid = Setting::grid();
        assert_eq!(grid.len(), 1 + (TAUS.len() - 1) * FLOORS.len());
        assert_eq!(grid[0], Setting::NONE);
        assert_eq!(grid.iter().filter(|s| s.tau == 0.0).count(), 1);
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
        let settings = [
            Setting::NONE,
            Setting {
                tau: 0.5,
                floor: 1e-3,
            },
        ];
        let ch = choose(&sweeps, &settings, &[Scale::S1_1]).unwrap();
        assert_eq!(ch[0].nested_setting, vec![Setting::NONE; 3]);
        assert_eq!(ch[0].chosen, Setting::NONE);
        // Fold 0 is scored with tau 0, where it is worse than with its own favourite.
        assert!(ch[0].nested[0].1 < ch[0].miou[1][0]);
        let md = markdown(&ch, &settings);
        assert!(md.contains("| 1:1 |") && md.contains("| car |"), "{md}");
        assert!(md.contains("| tau 0.5, floor 1e-3 |"), "{md}");
        assert!(
            !md.contains("| road |"),
            "classes at 0 both ways are left out: {md}"
        );
    }
}
