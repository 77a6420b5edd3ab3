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
//! A third knob shifts the empty logit alone, trading completion precision for recall (the r17 folds
//! scored precision 80.5 against recall 72.8 at 1:1): a voxel the scan did not hit is called occupied
//! when its best occupied logit beats the empty one plus the shift. Voxels the scan hit never turn
//! empty (the observed-voxel rule), so the shift moves only the completed space.
//!
//! The setting (`tau`, floor, empty shift) is chosen per scale from the protocol's folds, nested: a
//! fold's figure uses the setting the *other* folds score best with, so no fold's own frames pick what
//! it is scored with.

use super::checkpoint;
use super::evaluate::{batch_tensors, eval_loader, hit_mask, to_u8, trained_scales};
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
pub const FLOORS: [f64; 5] = [1e-4, 1e-3, 1e-2, 3e-2, 1e-1];

/// Shifts of the empty logit tried with every (tau, floor); negative completes more. 0 comes first so
/// that a tie keeps the network's own empty-or-not decision.
pub const EMPTIES: [f64; 5] = [0.0, -0.25, -0.5, -1.0, 0.25];

/// One adjustment: strength, share floor and the empty logit's shift.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub tau: f64,
    pub floor: f64,
    /// Added to the empty logit (adjustments written before it existed read as 0).
    #[serde(default)]
    pub empty: f64,
}

impl Setting {
    /// The network as trained.
    pub const NONE: Setting = Setting {
        tau: 0.0,
        floor: FLOORS[0],
        empty: 0.0,
    };

    /// Every setting the sweep tries: the network as trained, then each tau > 0 of [`TAUS`] with each
    /// of [`FLOORS`] (tau 0 shifts nothing whatever the floor, so it comes once), each of those with
    /// every shift of [`EMPTIES`] (in that order, so settings sharing a (tau, floor) are adjacent).
    pub fn grid() -> Vec<Setting> {
        let mut pairs = vec![(0.0, FLOORS[0])];
        for &tau in TAUS.iter().filter(|&&t| t > 0.0) {
            pairs.extend(FLOORS.iter().map(|&floor| (tau, floor)));
        }
        pairs
            .into_iter()
            .flat_map(|(tau, floor)| {
                EMPTIES
                    .iter()
                    .map(move |&empty| Setting { tau, floor, empty })
            })
            .collect()
    }

    /// The logit shift: `-tau * (ln q_c - sum_k q_k ln q_k)` for the occupied classes, each share
    /// floored at `floor`; `empty` for empty.
    pub fn bias(&self, shares: &[f64; NUM_CLASSES]) -> [f32; NUM_CLASSES] {
        let ln: Vec<f64> = shares.iter().map(|&q| q.max(self.floor).ln()).collect();
        let centre: f64 = (1..NUM_CLASSES).map(|c| shares[c] * ln[c]).sum();
        let mut b = [0.0f32; NUM_CLASSES];
        b[0] = self.empty as f32;
        for c in 1..NUM_CLASSES {
            b[c] = (-self.tau * (ln[c] - centre)) as f32;
        }
        b
    }

    /// The same setting with the empty logit unshifted: what the occupied classes' ranking depends on.
    fn occupied_only(&self) -> Setting {
        Setting {
            empty: 0.0,
            ..*self
        }
    }
}

impl std::fmt::Display for Setting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.tau == 0.0 {
            write!(f, "tau 0")?;
        } else {
            write!(f, "tau {}, floor {:e}", self.tau, self.floor)?;
        }
        if self.empty != 0.0 {
            write!(f, ", empty {:+}", self.empty)?;
        }
        Ok(())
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

/// A grid of settings over one fold's class shares, ready to score logits with.
///
/// Settings that differ only in the empty shift share one ranking of the occupied classes: a voxel
/// the scan missed is occupied when `max_c (l_c + b_c) - l_0` beats the shift, so the grid's empty
/// axis costs a comparison per voxel, not another arg-max over 20 classes.
struct Scorer<'a> {
    settings: &'a [Setting],
    /// Per setting, its index in `shifts`.
    which: Vec<usize>,
    /// The distinct occupied-class shifts, `[1, C, 1, 1, 1]`.
    shifts: Vec<Tensor>,
}

impl<'a> Scorer<'a> {
    fn new(settings: &'a [Setting], shares: &[f64; NUM_CLASSES], device: tch::Device) -> Self {
        let mut ranks: Vec<Setting> = Vec::new();
        let which = settings
            .iter()
            .map(|s| {
                let r = s.occupied_only();
                ranks.iter().position(|x| *x == r).unwrap_or_else(|| {
                    ranks.push(r);
                    ranks.len() - 1
                })
            })
            .collect();
        let shifts = ranks
            .iter()
            .map(|r| {
                Tensor::from_slice(&r.bias(shares))
                    .view([1, NUM_CLASSES as i64, 1, 1, 1])
                    .to_device(device)
            })
            .collect();
        Scorer {
            settings,
            which,
            shifts,
        }
    }

    /// Adds one scale's labels under every setting to `confs` (one per setting): `logits`
    /// `[B, C, X/s, Y/s, Z/s]`, the input `occupancy` `[B, X, Y, Z]`, `gt` the 1:s labels.
    fn score(
        &self,
        logits: &Tensor,
        occupancy: &Tensor,
        scale: Scale,
        gt: &[u8],
        confs: &mut [Confusion],
    ) -> Result<()> {
        ensure!(
            confs.len() == self.settings.len(),
            "{} confusions for {} settings",
            confs.len(),
            self.settings.len()
        );
        let hit = hit_mask(occupancy, scale)?;
        let c = logits.size()[1];
        ensure!(
            c == NUM_CLASSES as i64,
            "logits have {c} classes, expected {NUM_CLASSES}"
        );
        for (r, shift) in self.shifts.iter().enumerate() {
            let (label, margin) = tch::no_grad(|| {
                let shifted = logits + shift;
                let (top, arg) = shifted.narrow(1, 1, c - 1).max_dim(1, false);
                let margin = (top - shifted.select(1, 0)).masked_fill(&hit, f64::INFINITY);
                (arg + 1, margin)
            });
            let label = to_u8(&label)?;
            let margin = Vec::<f32>::try_from(
                margin
                    .to_kind(tch::Kind::Float)
                    .flatten(0, -1)
                    .to_device(tch::Device::Cpu),
            )?;
            let mut pred = vec![0u8; label.len()];
            for (v, s) in self.settings.iter().enumerate() {
                if self.which[v] != r {
                    continue;
                }
                let e = s.empty as f32;
                for ((p, &l), &m) in pred.iter_mut().zip(&label).zip(&margin) {
                    *p = if m > e { l } else { 0 };
                }
                confs[v].add(&pred, gt, None)?;
            }
        }
        Ok(())
    }
}

/// One eval-mode pass over `ds`: for each of `settings` (outer, over the class `shares`) and each
/// trained scale (inner, finest first), the confusion matrix of the labels of `logits + bias` under
/// the observed-voxel rule (as the runtime labels them).
pub fn sweep(
    net: &Net,
    ds: &Dataset,
    settings: &[Setting],
    shares: &[f64; NUM_CLASSES],
) -> Result<Vec<Vec<Confusion>>> {
    let scales = trained_scales(net.config.variant);
    let scorer = Scorer::new(settings, shares, net.device());
    // [scale][setting] while scoring; transposed at the end.
    let mut confs = vec![vec![Confusion::new(); settings.len()]; scales.len()];
    let mut n = 0usize;
    for b in eval_loader(ds, None, 1) {
        let b = b?;
        let (x, targets) = batch_tensors(&b, &scales, net.device())?;
        let outs = tch::no_grad(|| net.forward(&x, &scales, false))?;
        for (i, (logits, target)) in outs.iter().zip(&targets).enumerate() {
            scorer.score(logits, &x, scales[i], &to_u8(target)?, &mut confs[i])?;
        }
        n += b.len();
    }
    ensure!(n > 0, "no evaluation frames");
    Ok((0..settings.len())
        .map(|v| confs.iter().map(|per| per[v].clone()).collect())
        .collect())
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

/// The index of the best mean over `folds` among the settings `among` keeps (first wins a tie:
/// smaller tau, then smaller floor, then the empty shift in [`EMPTIES`]' order).
fn best(
    miou: &[Vec<f64>],
    folds: impl Fn(usize) -> bool + Copy,
    among: impl Fn(usize) -> bool,
) -> usize {
    let mut best = (0, f64::NEG_INFINITY);
    for (t, row) in miou.iter().enumerate().filter(|(t, _)| among(*t)) {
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
                let t = best(&miou, |g| g != f, |_| true);
                nested_setting.push(settings[t]);
                nested.push((iou[t][f], miou[t][f]));
            }
            let chosen = best(&miou, |_| true, |_| true);
            let pooled = |t: usize| {
                let mut c = Confusion::new();
                for s in sweeps {
                    c.merge(&s.confusions[t][si]);
                }
                c.class_iou()[1..].to_vec()
            };
            let none = settings
                .iter()
                .position(|s| *s == Setting::NONE)
                .unwrap_or(0);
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
    let cell = |c: &ScaleChoice, t: usize| {
        let mark = if c.chosen == settings[t] { "*" } else { "" };
        format!("{mark}{:.1} / {:.1}{mark}", pct(&c.iou[t]), pct(&c.miou[t]))
    };
    for (t, setting) in settings.iter().enumerate() {
        if setting.empty != 0.0 {
            continue;
        }
        s += &format!("| {setting} |");
        for c in choices {
            s += &format!(" {} |", cell(c, t));
        }
        s += "\n";
    }
    // The empty shift's axis: per shift, the best (tau, floor) with it.
    let mut empties: Vec<f64> = Vec::new();
    for e in settings.iter().map(|x| x.empty) {
        if !empties.contains(&e) {
            empties.push(e);
        }
    }
    if empties.len() > 1 {
        s += "| *each empty shift with its best tau and floor:* |";
        s += &" |".repeat(choices.len());
        s += "\n";
        for e in empties {
            s += &format!("| empty {e:+} |");
            for c in choices {
                let t = best(&c.miou, |_| true, |t| settings[t].empty == e);
                let o = settings[t].occupied_only();
                s += &format!(" {} ({o}) |", cell(c, t));
            }
            s += "\n";
        }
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
        let ds = Dataset::open(
            &real.eval_root,
            &f.fold.test,
            GridDims::SEMANTIC_KITTI,
            "v1.1".parse()?,
        )?;
        sweeps.push(FoldSweep {
            fold: f.fold.index,
            confusions: sweep(&net, &ds, &settings, &q)?,
        });
        scales = trained_scales(net.config.variant);
        eprintln!(
            "fold {}: swept {} settings (tau {:?} x floor {:?} x empty shift {:?})",
            f.fold.index,
            settings.len(),
            TAUS,
            FLOORS,
            EMPTIES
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
            empty: 0.0,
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
            empty: 0.0,
        }
        .bias(&q);
        assert!((b[4] - b[18]).abs() < 1e-6, "both under the floor: {b:?}");
        assert!(b[4] > b[1] && b[1] > b[9], "{b:?}");
        // Car to truck: the floor's gap, 0.5 * ln(3% / 1%), not 0.5 * ln(3% / 0.2%).
        assert!((b[4] - b[1] - 0.5 * 3f32.ln()).abs() < 1e-4, "{b:?}");
        let unfloored = Setting {
            tau: 0.5,
            floor: 1e-4,
            empty: 0.0,
        }
        .bias(&q);
        assert!(unfloored[4] - unfloored[1] > b[4] - b[1] + 0.5);
        let grid = Setting::grid();
        assert_eq!(
            grid.len(),
            (1 + (TAUS.len() - 1) * FLOORS.len()) * EMPTIES.len()
        );
        assert_eq!(grid[0], Setting::NONE);
        assert_eq!(grid.iter().filter(|s| s.tau == 0.0).count(), EMPTIES.len());
        let shifted = Setting {
            empty: -0.5,
            ..Setting::NONE
        };
        assert_eq!(shifted.bias(&q)[0], -0.5);
        assert_eq!(shifted.bias(&q)[1..], Setting::NONE.bias(&q)[1..]);
        assert_eq!(shifted.to_string(), "tau 0, empty -0.5");
    }

    #[test]
    fn the_sweep_labels_every_setting_as_its_bias_added_to_the_logits_would() {
        use super::super::evaluate::observed_labels;
        use tch::{Device, Kind};
        let mut counts = [0u64; NUM_CLASSES];
        for (c, n) in counts.iter_mut().enumerate().skip(1) {
            *n = (c * c * 37) as u64;
        }
        let q = occupied_shares(&counts);
        let settings = Setting::grid();
        let scorer = Scorer::new(&settings, &q, Device::Cpu);
        assert_eq!(
            scorer.shifts.len(),
            settings.len() / EMPTIES.len(),
            "one ranking per (tau, floor)"
        );
        // Deterministic pseudo-random values (the global RNG is shared with tests running beside),
        // small enough that the empty shifts flip some voxels.
        let noise = |n: usize, k: f64| -> Vec<f32> {
            (0..n)
                .map(|i| ((i as f64 * k).sin() * 43758.55).fract() as f32)
                .collect()
        };
        let occupancy = Tensor::from_slice(&noise(256, 12.9898))
            .view([1, 8, 8, 4])
            .abs()
            .ge(0.8)
            .to_kind(Kind::Float);
        let scale = Scale::S1_2;
        let logits = Tensor::from_slice(&noise(NUM_CLASSES * 32, 78.233)).view([
            1,
            NUM_CLASSES as i64,
            4,
            4,
            2,
        ]);
        let gt: Vec<u8> = (0..32u8).map(|i| (i * 7) % NUM_CLASSES as u8).collect();
        let mut confs = vec![Confusion::new(); settings.len()];
        scorer
            .score(&logits, &occupancy, scale, &gt, &mut confs)
            .unwrap();
        let mut empty_shift_mattered = false;
        for (s, conf) in settings.iter().zip(&confs) {
            let b = Tensor::from_slice(&s.bias(&q)).view([1, NUM_CLASSES as i64, 1, 1, 1]);
            let pred = to_u8(&observed_labels(&(&logits + b), &occupancy, scale).unwrap()).unwrap();
            let mut want = Confusion::new();
            want.add(&pred, &gt, None).unwrap();
            assert_eq!(conf.class_iou(), want.class_iou(), "{s}");
            assert_eq!(conf.completion(), want.completion(), "{s}");
            if s.empty != 0.0 && conf.completion() != confs[0].completion() {
                empty_shift_mattered = true;
            }
        }
        assert!(
            empty_shift_mattered,
            "some empty shift changes the completion"
        );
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
                empty: 0.0,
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
