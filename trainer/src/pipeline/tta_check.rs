//! `trainer tta-check`: the runtime's flip average (`lmsc-runtime --tta`, issue 40) on the real-data
//! protocol. Each fold's 1:1 graph, exported with the job's nested choices for it
//! ([`super::fold_graphs`]), labels that fold's held-out frames in one pass and averaged with the y
//! mirror. So the gain is the held-out one, with the adjustment and fusion as shipped (not chosen
//! again for the averaged logits). Exact path: the gate is off for both. Not a stage of the default
//! job: ~2 min per fold on 2 cores.

use super::fold_graphs::{delta, mean, pct, FoldGraphs};
use crate::train::fusion_choice::PAPER_CLASS_IOU;
use crate::train::logit_adjust;
use anyhow::{Context, Result};
use clap::Args;
use lmsc_runtime::engine::{Engine, EngineOptions, Gate, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::labels::CLASS_NAMES;
use lmsc_runtime::metrics::Confusion;
use ndarray::ArrayView3;
use serde::Serialize;
use std::time::Instant;

#[derive(Args, Debug, Clone)]
pub struct TtaCheckArgs {
    /// The job whose folds are checked: its `--out`, `--data`, `--real` and `--folds`, as it ran.
    #[command(flatten)]
    pub job: crate::pipeline::PipelineArgs,
    /// Intra-op threads of the engine.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

/// One fold's figures, fractions: (IoU, mIoU) from tch (the job's nested figure), and the runtime
/// with one pass and with the flip average.
#[derive(Clone, Debug, Serialize)]
pub struct FoldTta {
    pub fold: usize,
    pub frames: usize,
    pub tch: (f64, f64),
    pub plain: (f64, f64),
    pub averaged: (f64, f64),
    /// Mean seconds per frame, one pass and averaged (a side figure: not alternated, not a benchmark).
    pub seconds: (f64, f64),
}

/// The check's outcome: per fold, and per class over every fold's frames pooled.
#[derive(Clone, Debug, Serialize)]
pub struct TtaCheck {
    pub folds: Vec<FoldTta>,
    /// Pooled per-class IoU, classes in label order: one pass, averaged.
    pub class_iou: (Vec<f64>, Vec<f64>),
    /// The pooled one-pass confusion, `[predicted][true]` voxel counts: where each class's voxels go.
    pub confusion: Vec<Vec<u64>>,
}

/// Runs the check; writes `RUN/real/tta.{md,json}` and each fold's graph under `RUN/real/tta/`.
pub fn run(t: &TtaCheckArgs) -> Result<TtaCheck> {
    let job = FoldGraphs::load(&t.job)?;
    let dims = GridDims::SEMANTIC_KITTI;
    let mut folds = Vec::new();
    let mut pooled = [Confusion::new(), Confusion::new()];
    for (k, f) in job.folds.iter().enumerate() {
        let out = job.dir.join("tta").join(format!("fold_{}", f.index));
        job.export(k, &out)?;
        let engine = Engine::open_with(
            &out,
            &EngineOptions {
                threads: Some(t.threads),
                scales: Some(vec![Scale::S1_1]),
                gate: Gate::Off,
                ..EngineOptions::default()
            },
        )
        .with_context(|| format!("opening {}", out.display()))?;
        let frames = job.frames(k)?;
        let mut confs = [Confusion::new(), Confusion::new()];
        let mut secs = [0f64; 2];
        for fr in &frames {
            let view = ArrayView3::from_shape((dims.x, dims.y, dims.z), &fr.grid)?;
            for (i, conf) in confs.iter_mut().enumerate() {
                let started = Instant::now();
                let c = match i {
                    0 => engine.complete_one(view, Scale::S1_1, Want::LABELS)?,
                    _ => engine.complete_flip_averaged(view, Scale::S1_1, Want::LABELS)?,
                };
                secs[i] += started.elapsed().as_secs_f64();
                let labels: Vec<u8> = c.labels.iter().copied().collect();
                conf.add(&labels, &fr.gt, None)?;
            }
        }
        let n = frames.len() as f64;
        let fig = |c: &Confusion| (c.completion().0, c.miou());
        let row = FoldTta {
            fold: f.index,
            frames: frames.len(),
            tch: job.fc.nested[k],
            plain: fig(&confs[0]),
            averaged: fig(&confs[1]),
            seconds: (secs[0] / n, secs[1] / n),
        };
        eprintln!("{}", fold_table(std::slice::from_ref(&row)));
        folds.push(row);
        for (p, c) in pooled.iter_mut().zip(&confs) {
            p.merge(c);
        }
    }
    let check = TtaCheck {
        folds,
        class_iou: (
            pooled[0].class_iou().to_vec(),
            pooled[1].class_iou().to_vec(),
        ),
        confusion: pooled[0].conf.iter().map(|r| r.to_vec()).collect(),
    };
    let md = check.markdown();
    logit_adjust::write_report(&job.dir, "tta", &md, &check)?;
    print!("{md}");
    Ok(check)
}

impl TtaCheck {
    /// The fold table, then the pooled per-class IoU of the classes the paper's row scores.
    pub fn markdown(&self) -> String {
        let mut s = fold_table(&self.folds);
        s += "\nPooled over the folds' held-out frames, 1:1 IoU %, the classes of the LMSCNet paper's row:\n\n\
              | class | one pass | flip-averaged | change | paper |\n|---|---|---|---|---|\n";
        for (c, &name) in CLASS_NAMES.iter().enumerate().skip(1) {
            let Some(&(_, paper)) = PAPER_CLASS_IOU.iter().find(|p| p.0 == name) else {
                continue;
            };
            let (a, b) = (
                self.class_iou.0.get(c).copied().unwrap_or(0.0),
                self.class_iou.1.get(c).copied().unwrap_or(0.0),
            );
            s += &format!(
                "| {name} | {:.1} | {:.1} | {:+.1} | {paper:.1} |\n",
                100.0 * a,
                100.0 * b,
                100.0 * (b - a)
            );
        }
        s
    }
}

/// One row per fold and their mean (the protocol's figure), IoU / mIoU in percent.
fn fold_table(rows: &[FoldTta]) -> String {
    let mut s = String::from(
        "| fold | frames | tch (the job's) | runtime, one pass | runtime, flip-averaged | averaged - one pass | s/frame one pass / averaged |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {:.2} / {:.2} |\n",
            r.fold,
            r.frames,
            pct(r.tch),
            pct(r.plain),
            pct(r.averaged),
            delta(r.averaged, r.plain),
            r.seconds.0,
            r.seconds.1
        );
    }
    if rows.len() > 1 {
        let (t, p, a) = (
            mean(rows, |r| r.tch),
            mean(rows, |r| r.plain),
            mean(rows, |r| r.averaged),
        );
        s += &format!(
            "| mean | {} | {} | {} | {} | {} | |\n",
            rows.iter().map(|r| r.frames).sum::<usize>(),
            pct(t),
            pct(p),
            pct(a),
            delta(a, p)
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::grid::NUM_CLASSES;

    #[test]
    fn the_tables_give_each_fold_the_mean_and_the_papers_classes() {
        let row = |fold, averaged| FoldTta {
            fold,
            frames: 4,
            tch: (0.61, 0.10),
            plain: (0.61, 0.10),
            averaged,
            seconds: (1.0, 2.1),
        };
        let mut plain = vec![0.0; NUM_CLASSES];
        let mut averaged = vec![0.0; NUM_CLASSES];
        let road = CLASS_NAMES.iter().position(|&n| n == "road").unwrap();
        plain[road] = 0.5;
        averaged[road] = 0.525;
        let check = TtaCheck {
            folds: vec![row(1, (0.62, 0.11)), row(2, (0.60, 0.10))],
            class_iou: (plain, averaged),
            confusion: vec![],
        };
        let t = check.markdown();
        let lines: Vec<&str> = t.lines().collect();
        assert!(lines[2].contains("| +1.00 / +1.00 |"), "{t}");
        assert!(lines[3].contains("| -1.00 / +0.00 |"), "{t}");
        assert!(
            lines[4].starts_with("| mean | 8 |") && lines[4].contains("| +0.00 / +0.50 |"),
            "{t}"
        );
        assert!(t.contains("| road | 50.0 | 52.5 | +2.5 | 64.0 |"), "{t}");
        // Only the paper's ten classes get a row.
        // Headers, two folds and the mean; a header and ten classes.
        assert_eq!(
            t.lines().filter(|l| l.starts_with("| ")).count(),
            4 + 11,
            "{t}"
        );
        assert!(!t.contains("| bicycle |"), "{t}");
    }
}
