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

mod choice;
mod sweep;

pub use choice::{choose, markdown, ScaleChoice};
pub(crate) use sweep::Scorer;
pub use sweep::{sweep, FoldSweep};

use super::checkpoint;
use super::evaluate::trained_scales;
use super::protocol::{self, ProtocolReport};
use super::run_log::RunPaths;
use crate::data::dataset::Dataset;
use crate::data::real::RealData;
use crate::model::Net;
use anyhow::{ensure, Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, Scale, NUM_CLASSES};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::Tensor;

/// The strengths tried (0 = the network as trained; 1 = the prior fully divided out).
pub const TAUS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

/// Share floors tried with every tau > 0; the first also keeps an absent class's boost finite.
pub const FLOORS: [f64; 5] = [1e-4, 1e-3, 1e-2, 3e-2, 1e-1];

/// Shifts of the empty logit tried with every (tau, floor); negative completes more. 0 comes first so
/// that a tie keeps the network's own empty-or-not decision. `runs/r22` and `runs/r24` chose +0.25,
/// the edge of the grid then, at 1:4 and 1:8 on every fold, and `runs/r24` then +0.75 at every scale
/// on a grid that stopped there, so it reaches +2 now.
pub const EMPTIES: [f64; 10] = [0.0, -0.25, -0.5, -1.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0];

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

    /// [`Setting::bias`] as a `[1, C, 1, 1, 1]` tensor on `device`, to add to a head's logits.
    pub(crate) fn bias_tensor(&self, shares: &[f64; NUM_CLASSES], device: tch::Device) -> Tensor {
        Tensor::from_slice(&self.bias(shares))
            .view([1, NUM_CLASSES as i64, 1, 1, 1])
            .to_device(device)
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

/// The protocol's outcome with the adjustment: the choice per scale and the shipped shift.
#[derive(Clone, Debug, Serialize, Deserialize)]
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

/// A trained fold ready to score: its last checkpoint, its training frames' occupied-class shares
/// (what the shifts are made of) and its held-out evaluation frames. The adjustment and the fusion
/// stages both start each fold from this.
pub(crate) struct HeldOut {
    pub net: Net,
    pub shares: [f64; NUM_CLASSES],
    pub frames: Dataset,
}

impl HeldOut {
    pub(crate) fn load(real: &RealData, fold: &protocol::Fold, dir: &Path) -> Result<HeldOut> {
        let ckpt = RunPaths::new(&protocol::fold_dir(dir, fold.index)).last;
        let (net, _) = checkpoint::load(&ckpt, tch::Device::cuda_if_available())
            .with_context(|| format!("loading {}", ckpt.display()))?;
        let frames = Dataset::open(
            &real.eval_root,
            &fold.test,
            GridDims::SEMANTIC_KITTI,
            "v1.1".parse()?,
        )?;
        Ok(HeldOut {
            net,
            shares: occupied_shares(&training_counts(real, &fold.train)?),
            frames,
        })
    }
}

/// Writes a stage's `NAME.md` and `NAME.json` into `dir`.
pub(crate) fn write_report(
    dir: &Path,
    name: &str,
    md: &str,
    value: &impl serde::Serialize,
) -> Result<()> {
    write_atomic(&dir.join(format!("{name}.md")), md.as_bytes())?;
    Ok(write_atomic(
        &dir.join(format!("{name}.json")),
        &serde_json::to_vec_pretty(value).with_context(|| format!("serializing {name}.json"))?,
    )?)
}

/// Sweeps [`Setting::grid`] over every fold of a finished protocol (each fold's last checkpoint on its held-out
/// frames, the shift from its own training frames) and makes the nested choice; writes
/// `adjust.md` and `adjust.json` into `dir`.
pub fn run(real: &RealData, report: &ProtocolReport, dir: &Path) -> Result<Adjustment> {
    let settings = Setting::grid();
    let mut sweeps = Vec::new();
    let mut scales = Vec::new();
    for f in &report.folds {
        let h = HeldOut::load(real, &f.fold, dir)?;
        sweeps.push(FoldSweep {
            fold: f.fold.index,
            confusions: sweep(&h.net, &h.frames, &settings, &h.shares)?,
        });
        scales = trained_scales(h.net.config.variant);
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
    write_report(dir, "adjust", &adj.markdown(), &adj)?;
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
}
