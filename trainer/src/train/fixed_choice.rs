//! Held-out figures under choices made elsewhere: each fold scored with the logit adjustment and the
//! fusion its job chose for it on the 64-layer inputs, whatever inputs it is scored on now.
//!
//! The shipped graphs carry one adjustment and one fusion for every sensor, so a thinner scan gets the
//! 64-layer choices. `trainer beams` reports these figures beside the ones chosen again at each layer
//! count, which a sensor-specific adjustment would give but the graphs do not (issue 42).

use super::evaluate::{batch_tensors, eval_loader, to_u8};
use super::fusion_choice::{self, Candidate, FusionChoice};
use super::logit_adjust::{Adjustment, HeldOut, Scorer, Setting};
use super::protocol::ProtocolReport;
use crate::data::real::RealData;
use anyhow::{ensure, Context, Result};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::metrics::Confusion;
use std::path::Path;
use tch::Kind;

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

/// Each fold's fused 1:1 confusion on `report`'s scores, with the fusion candidate and the coarse
/// heads' adjustment `job` / `fusion` chose for that fold.
pub fn fused_confusions(
    real: &RealData,
    report: &ProtocolReport,
    job: &Adjustment,
    fusion: &FusionChoice,
    dir: &Path,
) -> Result<Vec<Confusion>> {
    ensure!(
        fusion.nested_choice.len() == report.folds.len(),
        "the job's fusion has {} folds, these scores {}: score the job's own folds",
        fusion.nested_choice.len(),
        report.folds.len()
    );
    let scales = [Scale::S1_1, Scale::S1_2, Scale::S1_4, Scale::S1_8];
    report
        .folds
        .iter()
        .zip(&fusion.nested_choice)
        .enumerate()
        .map(|(g, (f, cand))| {
            let coarse = |s| fusion_choice::setting(job, s, Some(g)).map(|x| x.0);
            let (s12, s14, s18) = (
                coarse(Scale::S1_2)?,
                coarse(Scale::S1_4)?,
                coarse(Scale::S1_8)?,
            );
            let held = HeldOut::load(real, &f.fold, dir)?;
            let device = held.net.device();
            let bias = |s: &Setting| s.bias_tensor(&held.shares, device);
            let fine = [cand.fine];
            let scorer = Scorer::new(&fine, &held.shares, device);
            let mut conf = [Confusion::new()];
            for b in eval_loader(&held.frames, None, 1) {
                let b = b?;
                let (x, targets) = batch_tensors(&b, &scales, device)?;
                let gt = to_u8(&targets[0])?;
                tch::no_grad(|| -> Result<()> {
                    let outs = held.net.forward(&x, &scales, false)?;
                    let lp =
                        |i: usize, s: &Setting| (&outs[i] + bias(s)).f_log_softmax(1, Kind::Float);
                    let Candidate { w2, w4, w8, .. } = *cand;
                    let scores = fusion_choice::fused_sum(
                        &outs[0],
                        &[
                            (&lp(1, &s12)?, w2),
                            (&lp(2, &s14)?, w4),
                            (&lp(3, &s18)?, w8),
                        ],
                    )?;
                    scorer.score(&scores, &x, Scale::S1_1, &gt, &mut conf)?;
                    Ok(())
                })?;
            }
            let [c] = conf;
            Ok(c)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::logit_adjust::ScaleChoice;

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
