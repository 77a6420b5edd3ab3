//! Scoring every setting of the grid on a fold's held-out frames in one eval-mode pass.

use super::Setting;
use crate::data::dataset::Dataset;
use crate::model::Net;
use crate::train::evaluate::{batch_tensors, eval_loader, hit_mask, to_u8, trained_scales};
use anyhow::{ensure, Result};
use lmsc_runtime::grid::{Scale, NUM_CLASSES};
use lmsc_runtime::metrics::Confusion;
use tch::Tensor;

/// A grid of settings over one fold's class shares, ready to score logits with.
///
/// Settings that differ only in the empty shift share one ranking of the occupied classes: a voxel
/// the scan missed is occupied when `max_c (l_c + b_c) - l_0` beats the shift, so the grid's empty
/// axis costs a comparison per voxel, not another arg-max over 20 classes.
pub(crate) struct Scorer<'a> {
    settings: &'a [Setting],
    /// Per setting, its index in `shifts`.
    which: Vec<usize>,
    /// The distinct occupied-class shifts, `[1, C, 1, 1, 1]`.
    shifts: Vec<Tensor>,
}

impl<'a> Scorer<'a> {
    pub(crate) fn new(
        settings: &'a [Setting],
        shares: &[f64; NUM_CLASSES],
        device: tch::Device,
    ) -> Self {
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
            .map(|r| r.bias_tensor(shares, device))
            .collect();
        Scorer {
            settings,
            which,
            shifts,
        }
    }

    /// Adds one scale's labels under every setting to `confs` (one per setting): `logits`
    /// `[B, C, X/s, Y/s, Z/s]`, the input `occupancy` `[B, X, Y, Z]`, `gt` the 1:s labels.
    pub(crate) fn score(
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
            let mine: Vec<usize> = (0..self.settings.len())
                .filter(|&v| self.which[v] == r)
                .collect();
            let shifts: Vec<f32> = mine
                .iter()
                .map(|&v| self.settings[v].empty as f32)
                .collect();
            let by_shift = confusions_by_shift(&label, &margin, gt, &shifts)?;
            for (&v, c) in mine.iter().zip(&by_shift) {
                confs[v].merge(c);
            }
        }
        Ok(())
    }
}

/// Per empty shift `e` of `shifts`, the confusion of the labels `l` where `margin > e` and 0
/// elsewhere, against `gt` (255 skipped), in one pass over the voxels: a voxel is labelled exactly
/// for the shifts below its margin, so it counts once, in the bucket of how many shifts that is, and
/// each shift's matrix is a sum over buckets. The fused 1:1 grid's ~50 shifts per ranking cost what
/// one did (2026-12-25: the per-shift passes took ~10 min a fold).
fn confusions_by_shift(
    label: &[u8],
    margin: &[f32],
    gt: &[u8],
    shifts: &[f32],
) -> Result<Vec<Confusion>> {
    ensure!(
        label.len() == gt.len() && margin.len() == gt.len(),
        "{} labels and {} margins for {} voxels",
        label.len(),
        margin.len(),
        gt.len()
    );
    let mut order: Vec<usize> = (0..shifts.len()).collect();
    order.sort_by(|&a, &b| shifts[a].total_cmp(&shifts[b]));
    let sorted: Vec<f32> = order.iter().map(|&i| shifts[i]).collect();
    // bucket[k][l][g]: voxels labelled `l` under exactly the k lowest shifts.
    let mut bucket = vec![[[0u64; NUM_CLASSES]; NUM_CLASSES]; sorted.len() + 1];
    for ((&l, &m), &g) in label.iter().zip(margin).zip(gt) {
        if g == lmsc_runtime::grid::IGNORE_LABEL {
            continue;
        }
        ensure!(
            (l as usize) < NUM_CLASSES && (g as usize) < NUM_CLASSES,
            "label {l}, truth {g}: scored voxels hold classes 0..{}",
            NUM_CLASSES - 1
        );
        // `m > e` for the k lowest shifts; a NaN margin beats none.
        let k = sorted.partition_point(|&e| m > e);
        bucket[k][l as usize][g as usize] += 1;
    }
    let mut out = vec![Confusion::new(); shifts.len()];
    for (j, &i) in order.iter().enumerate() {
        let c = &mut out[i].conf;
        for (k, b) in bucket.iter().enumerate() {
            for (l, row) in b.iter().enumerate() {
                for (g, &n) in row.iter().enumerate() {
                    // Labelled under shift j when it is among the k lowest.
                    c[if j < k { l } else { 0 }][g] += n;
                }
            }
        }
    }
    Ok(out)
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

#[cfg(test)]
mod tests {
    use super::super::{occupied_shares, EMPTIES};
    use super::*;

    /// The bucketed confusions equal one pass per shift, with a margin equal to a shift (not
    /// labelled: `m > e` is strict), a NaN margin, an infinite one (a hit voxel), ignored truth and
    /// shifts given out of order.
    #[test]
    fn confusions_by_shift_equal_one_pass_per_shift() {
        let label = [3u8, 5, 1, 19, 7, 2, 9, 4];
        let margin = [0.5f32, -1.0, 1.0, f32::NAN, f32::INFINITY, 2.5, 0.0, 1.5];
        let gt = [3u8, 0, 1, 19, 255, 2, 0, 4];
        let shifts = [1.0f32, -0.5, 0.0, 2.0, 1.0];
        let got = confusions_by_shift(&label, &margin, &gt, &shifts).unwrap();
        for (e, c) in shifts.iter().zip(&got) {
            let pred: Vec<u8> = label
                .iter()
                .zip(&margin)
                .map(|(&l, &m)| if m > *e { l } else { 0 })
                .collect();
            let mut want = Confusion::new();
            want.add(&pred, &gt, None).unwrap();
            assert_eq!(c, &want, "shift {e}");
        }
        assert_ne!(got[1], got[3], "the shifts must change something");
        assert!(confusions_by_shift(&[20], &[0.0], &[1], &[0.0]).is_err());
    }

    #[test]
    fn the_sweep_labels_every_setting_as_its_bias_added_to_the_logits_would() {
        use crate::train::evaluate::observed_labels;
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
}
