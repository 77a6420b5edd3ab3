//! Held-out figures under choices made elsewhere: each fold scored with the logit adjustment and the
//! fusion its job chose for it on the 64-layer inputs, whatever inputs it is scored on now.
//!
//! The shipped graphs carry one adjustment and one fusion for every sensor, so a thinner scan gets the
//! 64-layer choices. `trainer beams` reports these figures beside the ones chosen again at each layer
//! count, which a sensor-specific adjustment would give but the graphs do not (issue 42).

use super::fusion_choice::{self, Candidate, FusionChoice, HeldOutBatch};
use super::logit_adjust::{Adjustment, Scorer, Setting};
use anyhow::{ensure, Context, Result};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::metrics::Confusion;
use tch::{Kind, Tensor};

/// A scale's name and each fold's (IoU, mIoU), fractions.
pub type ScaleFigures = (String, Vec<(f64, f64)>);

/// Per coarse scale (as in `now`), each fold's (IoU, mIoU) at the setting `job` chose for that fold.
/// `now` is a sweep of the same grid on other inputs (its own nested choice is ignored), so every
/// setting `job` picked has its figures there; a setting it lacks means the grids differ.
pub fn coarse_figures(job: &Adjustment, now: &Adjustment) -> Result<Vec<ScaleFigures>> {
    now.scales
        .iter()
        .filter(|c| c.scale != Scale::S1_1.name())
        .map(|c| {
            let theirs = job
                .scales
                .iter()
                .find(|j| j.scale == c.scale)
                .with_context(|| format!("the job's adjustment has no {} head", c.scale))?;
            ensure!(
                theirs.nested_setting.len() == c.iou.first().map_or(0, Vec::len),
                "the job's adjustment has {} folds, these scores {}: score the job's own folds",
                theirs.nested_setting.len(),
                c.iou.first().map_or(0, Vec::len)
            );
            let figures = theirs
                .nested_setting
                .iter()
                .enumerate()
                .map(|(f, s)| {
                    let t = index_of(&now.settings, s)?;
                    Ok((c.iou[t][f], c.miou[t][f]))
                })
                .collect::<Result<_>>()?;
            Ok((c.scale.clone(), figures))
        })
        .collect()
}

fn index_of(settings: &[Setting], s: &Setting) -> Result<usize> {
    settings.iter().position(|x| x == s).with_context(|| {
        format!(
            "the job chose {s}, which this sweep's grid lacks: the job's choices were made by another \
             build; run the job's choices again with this one (`trainer pipeline` with the same --out)"
        )
    })
}

/// One fold's fusion as its job chose it: the weights and 1:1 adjustment, and the coarse heads'
/// settings their terms are adjusted with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FixedPick {
    pub candidate: Candidate,
    /// The 1:2, 1:4 and 1:8 settings.
    pub coarse: [Setting; 3],
}

/// Per fold, the pick `job` / `fusion` made for it; `folds` is how many the new scores have.
pub fn fixed_picks(
    job: &Adjustment,
    fusion: &FusionChoice,
    folds: usize,
) -> Result<Vec<FixedPick>> {
    ensure!(
        fusion.nested_choice.len() == folds,
        "the job's fusion has {} folds, these scores {folds}: score the job's own folds",
        fusion.nested_choice.len(),
    );
    fusion
        .nested_choice
        .iter()
        .enumerate()
        .map(|(g, &candidate)| {
            let coarse = |s| fusion_choice::setting(job, s, Some(g)).map(|x| x.0);
            Ok(FixedPick {
                candidate,
                coarse: [
                    coarse(Scale::S1_2)?,
                    coarse(Scale::S1_4)?,
                    coarse(Scale::S1_8)?,
                ],
            })
        })
        .collect()
}

impl FixedPick {
    /// Adds this pick's fused 1:1 labels of one held-out batch to `conf`.
    pub fn score(&self, b: &HeldOutBatch, conf: &mut Confusion) -> Result<()> {
        let HeldOutBatch {
            outs,
            x,
            gt,
            shares,
        } = *b;
        ensure!(outs.len() == 4, "a fused 1:1 needs the four heads' logits");
        let device = outs[0].device();
        let Candidate { w2, w4, w8, fine } = self.candidate;
        // A zero-weight term is left out of the sum, so its log-softmax is not worth computing.
        let lp = |i: usize, w: f32| -> Result<Tensor> {
            if w == 0.0 {
                return Ok(outs[i].shallow_clone());
            }
            let bias = self.coarse[i - 1].bias_tensor(shares, device);
            Ok((&outs[i] + bias).f_log_softmax(1, Kind::Float)?)
        };
        let scores = fusion_choice::fused_sum(
            &outs[0],
            &[(&lp(1, w2)?, w2), (&lp(2, w4)?, w4), (&lp(3, w8)?, w8)],
        )?;
        let fine = [fine];
        let scorer = Scorer::new(&fine, shares, device);
        scorer.score(&scores, x, Scale::S1_1, gt, std::slice::from_mut(conf))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::logit_adjust::ScaleChoice;
    use lmsc_runtime::grid::NUM_CLASSES;

    fn choice(scale: &str, nested: Vec<Setting>, iou: Vec<Vec<f64>>) -> ScaleChoice {
        let miou = iou
            .iter()
            .map(|r| r.iter().map(|x| x / 2.0).collect())
            .collect();
        ScaleChoice {
            scale: scale.into(),
            miou,
            iou,
            nested: vec![(0.0, 0.0); nested.len()],
            chosen: nested[0],
            nested_setting: nested,
            class_iou_before: vec![],
            class_iou_chosen: vec![],
        }
    }

    /// A pick's fused 1:1 labels, written out term by term: each coarse head's log-softmax under its
    /// own setting, weighted and upsampled by repetition, the 1:1 setting's shift, and the
    /// observed-voxel rule. Distinct settings per scale, so a head adjusted with another's setting
    /// shows; the zero 1:2 weight checks that a left-out term is left out.
    #[test]
    fn a_pick_scores_the_fused_labels_its_settings_and_weights_make() {
        use crate::train::evaluate::{hit_mask, to_u8};
        use tch::{Device, Tensor};
        tch::manual_seed(7);
        let (c, d) = (NUM_CLASSES as i64, [16i64, 16, 8]);
        let at = |f: i64| [1, c, d[0] / f, d[1] / f, d[2] / f];
        let outs: Vec<Tensor> = [1, 2, 4, 8]
            .iter()
            .map(|&f| Tensor::randn(at(f), (Kind::Float, Device::Cpu)) * 3.0)
            .collect();
        let x = Tensor::rand([1, d[0], d[1], d[2]], (Kind::Float, Device::Cpu)).gt(0.9);
        let gt = to_u8(&Tensor::randint(
            c,
            [1, d[0], d[1], d[2]],
            (Kind::Int64, Device::Cpu),
        ))
        .unwrap();
        let mut shares = [0.0; NUM_CLASSES];
        for (k, q) in shares.iter_mut().enumerate() {
            *q = (k as f64 + 1.0) / 210.0;
        }
        let set = |tau, empty| Setting {
            tau,
            floor: 1e-2,
            empty,
        };
        let pick = FixedPick {
            candidate: Candidate {
                w2: 0.0,
                w4: 0.75,
                w8: 0.25,
                fine: set(1.0, 0.5),
            },
            coarse: [set(0.25, 2.0), set(0.5, -1.0), set(0.75, 1.5)],
        };
        let batch = HeldOutBatch {
            outs: &outs,
            x: &x,
            gt: &gt,
            shares: &shares,
        };
        let mut got = Confusion::new();
        pick.score(&batch, &mut got).unwrap();

        let up = |t: Tensor, f: i64| {
            t.repeat_interleave_self_int(f, 2, None)
                .repeat_interleave_self_int(f, 3, None)
                .repeat_interleave_self_int(f, 4, None)
        };
        let term = |i: usize, w: f64| {
            let lp = (&outs[i] + pick.coarse[i - 1].bias_tensor(&shares, Device::Cpu))
                .log_softmax(1, Kind::Float);
            up(lp * w, 1 << i)
        };
        let fused = &outs[0]
            + term(2, 0.75)
            + term(3, 0.25)
            + pick.candidate.fine.bias_tensor(&shares, Device::Cpu);
        let (top, arg) = fused.narrow(1, 1, c - 1).max_dim(1, false);
        let keep = top
            .gt_tensor(&fused.select(1, 0))
            .logical_or(&hit_mask(&x, Scale::S1_1).unwrap());
        let labels = (arg + 1) * keep.to_kind(Kind::Int64);
        let mut want = Confusion::new();
        want.add(&to_u8(&labels).unwrap(), &gt, None).unwrap();
        assert_eq!(got, want);
        assert!(
            want.conf[0].iter().sum::<u64>() > 0 && want.miou() > 0.0,
            "the frame should have both empty and occupied labels"
        );
    }

    /// Each fold takes the job's setting for it, looked up in the new sweep, whatever the new sweep's
    /// own nested choice was; 1:1 is left to the fusion.
    #[test]
    fn each_fold_is_scored_at_the_setting_the_job_chose_for_it() {
        let grid = Setting::grid();
        let (a, b) = (grid[0], grid[3]);
        let sweep = vec![
            vec![0.1, 0.2],
            vec![0.3, 0.4],
            vec![0.5, 0.6],
            vec![0.7, 0.8],
        ];
        let mut rows = vec![vec![0.0; 2]; grid.len()];
        rows[..4].clone_from_slice(&sweep);
        let now = Adjustment {
            settings: grid.clone(),
            scales: vec![
                choice("1_1", vec![a, a], rows.clone()),
                choice("1_2", vec![a, a], rows.clone()),
            ],
        };
        let job = Adjustment {
            settings: grid.clone(),
            scales: vec![
                choice("1_1", vec![b, b], vec![]),
                choice("1_2", vec![b, a], vec![]),
            ],
        };
        let got = coarse_figures(&job, &now).unwrap();
        assert_eq!(got.len(), 1, "{got:?}");
        assert_eq!(got[0].0, "1_2");
        // Fold 0 at setting 3 (the job's b), fold 1 at setting 0 (a).
        assert_eq!(got[0].1, vec![(0.7, 0.35), (0.2, 0.1)]);
    }

    #[test]
    fn a_setting_the_new_grid_lacks_is_refused_with_the_fix() {
        let grid = Setting::grid();
        let now = Adjustment {
            settings: grid[1..].to_vec(),
            scales: vec![choice(
                "1_2",
                vec![grid[1]],
                vec![vec![0.5]; grid.len() - 1],
            )],
        };
        let job = Adjustment {
            settings: grid.clone(),
            scales: vec![choice("1_2", vec![grid[0]], vec![])],
        };
        let e = coarse_figures(&job, &now).unwrap_err().to_string();
        assert!(
            e.contains("grid lacks") && e.contains("trainer pipeline"),
            "{e}"
        );
        let fewer = Adjustment {
            settings: grid.clone(),
            scales: vec![choice("1_2", vec![grid[0], grid[0]], vec![])],
        };
        let e = coarse_figures(
            &fewer,
            &Adjustment {
                settings: grid.clone(),
                ..now
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("2 folds"), "{e}");
    }
}
