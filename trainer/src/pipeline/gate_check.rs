//! `trainer gate-check`: the coarse-to-fine gate (issue 41) on the real-data protocol. Each fold's
//! model is exported with what the job chose for it *nested* (the coarse heads' logit adjustment and
//! the fusion candidate the other folds picked), and the runtime labels that fold's held-out frames
//! with the gated and the ungated native 1:1 head. The job's own nested figure comes from tch on the
//! same weights, so the ungated column checks the export, and gated against ungated is the gate's
//! cost in the protocol's terms. Not a stage of the default job: ~1 min per fold on 2 cores.

use super::fold_graphs::{delta, mean, pct, FoldGraphs};
use crate::train::logit_adjust;
use anyhow::{ensure, Context, Result};
use clap::Args;
use lmsc_runtime::engine::{Engine, EngineOptions, Gate, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::metrics::Confusion;
use ndarray::ArrayView3;
use serde::Serialize;
use std::time::Instant;

#[derive(Args, Debug, Clone)]
pub struct GateCheckArgs {
    /// The job whose folds are checked: its `--out`, `--data`, `--real` and `--folds`, as it ran.
    #[command(flatten)]
    pub job: crate::pipeline::PipelineArgs,
    /// Intra-op threads of each engine.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

/// One fold's figures, fractions: (IoU, mIoU) from tch (the job's), and the runtime ungated and gated.
#[derive(Clone, Debug, Serialize)]
pub struct FoldGate {
    pub fold: usize,
    pub frames: usize,
    pub tch: (f64, f64),
    pub ungated: (f64, f64),
    pub gated: (f64, f64),
    /// Share of 1:1 voxels whose gated label equals the ungated one.
    pub agreement: f64,
    /// Mean seconds per frame, ungated and gated (a side figure: not alternated, not a benchmark).
    pub seconds: (f64, f64),
}

/// Runs the check; writes `RUN/real/gate.{md,json}` and each fold's graph under `RUN/real/gate/`.
pub fn run(g: &GateCheckArgs) -> Result<Vec<FoldGate>> {
    let job = FoldGraphs::load(&g.job)?;
    let mut rows = Vec::new();
    for (k, f) in job.folds.iter().enumerate() {
        ensure!(
            !job.fc.nested_choice[k].fusion().is_identity(),
            "fold {}'s nested choice fuses nothing, so its 1:1 graph is never gated",
            f.index
        );
        let out = job.dir.join("gate").join(format!("fold_{}", f.index));
        job.export(k, &out)?;
        let open = |gate| {
            Engine::open_with(
                &out,
                &EngineOptions {
                    threads: Some(g.threads),
                    scales: Some(vec![Scale::S1_1]),
                    gate,
                    ..EngineOptions::default()
                },
            )
            .with_context(|| format!("opening {}", out.display()))
        };
        let engines = [open(Gate::Off)?, open(Gate::On)?];
        let mut confs = [Confusion::new(), Confusion::new()];
        let mut secs = [0f64; 2];
        let (mut same, mut total) = (0u64, 0u64);
        let frames = job.frames(k)?;
        for fr in &frames {
            let dims = GridDims::SEMANTIC_KITTI;
            let view = ArrayView3::from_shape((dims.x, dims.y, dims.z), &fr.grid)?;
            let mut labels = Vec::with_capacity(2);
            for (i, e) in engines.iter().enumerate() {
                let t = Instant::now();
                let c = e.complete_one(view, Scale::S1_1, Want::LABELS)?;
                secs[i] += t.elapsed().as_secs_f64();
                let l: Vec<u8> = c.labels.iter().copied().collect();
                confs[i].add(&l, &fr.gt, None)?;
                labels.push(l);
            }
            same += labels[0]
                .iter()
                .zip(&labels[1])
                .filter(|(a, b)| a == b)
                .count() as u64;
            total += labels[0].len() as u64;
        }
        let n = frames.len();
        let fig = |c: &Confusion| (c.completion().0, c.miou());
        let row = FoldGate {
            fold: f.index,
            frames: n,
            tch: job.fc.nested[k],
            ungated: fig(&confs[0]),
            gated: fig(&confs[1]),
            agreement: same as f64 / total as f64,
            seconds: (secs[0] / n as f64, secs[1] / n as f64),
        };
        eprintln!("{}", markdown(std::slice::from_ref(&row)));
        rows.push(row);
    }
    let table = markdown(&rows);
    logit_adjust::write_report(&job.dir, "gate", &table, &rows)?;
    print!("{table}");
    Ok(rows)
}

/// One row per fold and their mean (the protocol's figure), IoU / mIoU in percent.
pub fn markdown(rows: &[FoldGate]) -> String {
    let mut s = String::from(
        "| fold | frames | tch (the job's) | runtime ungated | runtime gated | gated - ungated | labels agree | s/frame ungated / gated |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {:.3}% | {:.2} / {:.2} |\n",
            r.fold,
            r.frames,
            pct(r.tch),
            pct(r.ungated),
            pct(r.gated),
            delta(r.gated, r.ungated),
            100.0 * r.agreement,
            r.seconds.0,
            r.seconds.1
        );
    }
    if rows.len() > 1 {
        let (t, u, g) = (
            mean(rows, |r| r.tch),
            mean(rows, |r| r.ungated),
            mean(rows, |r| r.gated),
        );
        let agree = rows.iter().map(|r| r.agreement).sum::<f64>() / rows.len() as f64;
        s += &format!(
            "| mean | {} | {} | {} | {} | {} | {:.3}% | |\n",
            rows.iter().map(|r| r.frames).sum::<usize>(),
            pct(t),
            pct(u),
            pct(g),
            delta(g, u),
            100.0 * agree
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_gives_each_fold_and_the_mean_with_the_gates_delta() {
        let row = |fold, gated| FoldGate {
            fold,
            frames: 4,
            tch: (0.62, 0.10),
            ungated: (0.62, 0.10),
            gated,
            agreement: 0.9999,
            seconds: (1.2, 0.4),
        };
        let t = markdown(&[row(1, (0.62, 0.10)), row(2, (0.60, 0.09))]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 5, "{t}");
        assert!(lines[2].contains("| +0.00 / +0.00 |"), "{t}");
        assert!(lines[3].contains("| -2.00 / -1.00 |"), "{t}");
        assert!(
            lines[4].starts_with("| mean | 8 |") && lines[4].contains("| -1.00 / -0.50 |"),
            "{t}"
        );
    }
}
