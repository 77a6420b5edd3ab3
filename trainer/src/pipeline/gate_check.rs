//! `trainer gate-check`: the coarse-to-fine gate (issue 41) on the real-data protocol. Each fold's
//! model is exported with what the job chose for it *nested* (the coarse heads' logit adjustment and
//! the fusion candidate the other folds picked), and the runtime labels that fold's held-out frames
//! with the gated and the ungated native 1:1 head. The job's own nested figure comes from tch on the
//! same weights, so the ungated column checks the export, and gated against ungated is the gate's
//! cost in the protocol's terms. Not a stage of the default job: ~1 min per fold on 2 cores.

use crate::data::real::{self, RealOptions};
use crate::export::{export_net, ExportOptions, Provenance};
use crate::train::checkpoint;
use crate::train::fusion_choice::FusionChoice;
use crate::train::logit_adjust::{self, Adjustment};
use crate::train::protocol;
use crate::train::run_log::RunPaths;
use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use lmsc_runtime::engine::{Engine, EngineOptions, Gate, Want};
use lmsc_runtime::eval::{list_frames, load_ground_truth};
use lmsc_runtime::formats::voxel::{read_packed, Release};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::kitti::Sequence;
use lmsc_runtime::metrics::Confusion;
use ndarray::ArrayView3;
use serde::Serialize;
use std::path::Path;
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
    let a = &g.job;
    let Some(src) = super::real_source(a) else {
        bail!("no real labelled scans: pass --real ROOT (the job's), or put ../shared beside the project");
    };
    let dir = a.run.join("real");
    let adj: Adjustment = read_json(&dir.join("adjust.json"), a)?;
    let fc: FusionChoice = read_json(&dir.join("fusion.json"), a)?;
    let work = a.data.with_file_name("real");
    let data = real::prepare(&src, &work, &RealOptions::default(), true)?;
    let folds = protocol::folds(&data.sequences, a.folds)?;
    ensure!(
        fc.nested_choice.len() == folds.len() && fc.nested.len() == folds.len(),
        "{} holds {} folds but --folds {} makes {}: pass the job's --folds (or rerun its fusion stage)",
        dir.join("fusion.json").display(),
        fc.nested_choice.len(),
        a.folds,
        folds.len()
    );
    let dims = GridDims::SEMANTIC_KITTI;
    let mut rows = Vec::new();
    for (k, f) in folds.iter().enumerate() {
        let ckpt = RunPaths::new(&protocol::fold_dir(&dir, f.index)).last;
        ensure!(
            ckpt.is_file(),
            "{} is missing: run the job first (`trainer pipeline` with the same --out {})",
            ckpt.display(),
            a.run.display()
        );
        let (mut net, meta) = checkpoint::load(&ckpt, tch::Device::Cpu)
            .with_context(|| format!("loading {}", ckpt.display()))?;
        let cand = fc.nested_choice[k];
        let fusion = cand.fusion();
        ensure!(
            !fusion.is_identity(),
            "fold {}'s nested choice fuses nothing, so its 1:1 graph is never gated",
            f.index
        );
        net.set_fusion(fusion)?;
        let q = logit_adjust::occupied_shares(&logit_adjust::training_counts(&data, &f.train)?);
        for scale in [Scale::S1_2, Scale::S1_4, Scale::S1_8] {
            let s = adj
                .scales
                .iter()
                .find(|c| c.scale == scale.name())
                .and_then(|c| c.nested_setting.get(k))
                .with_context(|| {
                    format!(
                        "adjust.json has no nested {scale} setting for fold {}",
                        f.index
                    )
                })?;
            logit_adjust::apply(&net, scale, &s.bias(&q))?;
        }
        logit_adjust::apply(&net, Scale::S1_1, &cand.fine.bias(&q))?;
        let out = dir.join("gate").join(format!("fold_{}", f.index));
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        let opts = ExportOptions {
            scales: Some(vec![Scale::S1_1]),
            ..ExportOptions::default()
        };
        export_net(&net, &Provenance::of_checkpoint(&ckpt, &meta), &out, &opts)?;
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
        let (mut same, mut total, mut frames) = (0u64, 0u64, 0usize);
        for seq in &f.test {
            let s = Sequence::in_root(&data.eval_root, seq);
            for id in list_frames(&s.voxels())? {
                let grid = read_packed(&s.voxel_file(&id, "bin"), dims)?;
                let view = ArrayView3::from_shape((dims.x, dims.y, dims.z), &grid)?;
                let (gt, _) =
                    load_ground_truth(&s.voxels(), &id, Scale::S1_1, Release::V1_1, dims)?;
                let mut labels = Vec::with_capacity(2);
                for (i, e) in engines.iter().enumerate() {
                    let t = Instant::now();
                    let c = e.complete_one(view, Scale::S1_1, Want::LABELS)?;
                    secs[i] += t.elapsed().as_secs_f64();
                    let l: Vec<u8> = c.labels.iter().copied().collect();
                    confs[i].add(&l, &gt, None)?;
                    labels.push(l);
                }
                same += labels[0]
                    .iter()
                    .zip(&labels[1])
                    .filter(|(a, b)| a == b)
                    .count() as u64;
                total += labels[0].len() as u64;
                frames += 1;
            }
        }
        ensure!(frames > 0, "fold {} has no held-out frames", f.index);
        let fig = |c: &Confusion| (c.completion().0, c.miou());
        let row = FoldGate {
            fold: f.index,
            frames,
            tch: fc.nested[k],
            ungated: fig(&confs[0]),
            gated: fig(&confs[1]),
            agreement: same as f64 / total as f64,
            seconds: (secs[0] / frames as f64, secs[1] / frames as f64),
        };
        eprintln!("{}", markdown(std::slice::from_ref(&row)));
        rows.push(row);
    }
    let table = markdown(&rows);
    logit_adjust::write_report(&dir, "gate", &table, &rows)?;
    print!("{table}");
    Ok(rows)
}

fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    a: &crate::pipeline::PipelineArgs,
) -> Result<T> {
    let bytes = std::fs::read(path).with_context(|| {
        format!(
            "reading {}: run the job first (`trainer pipeline` with --out {} and its real stages)",
            path.display(),
            a.run.display()
        )
    })?;
    serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))
}

fn mean(rows: &[FoldGate], f: impl Fn(&FoldGate) -> (f64, f64)) -> (f64, f64) {
    let n = rows.len().max(1) as f64;
    (
        rows.iter().map(|r| f(r).0).sum::<f64>() / n,
        rows.iter().map(|r| f(r).1).sum::<f64>() / n,
    )
}

/// One row per fold and their mean (the protocol's figure), IoU / mIoU in percent.
pub fn markdown(rows: &[FoldGate]) -> String {
    let mut s = String::from(
        "| fold | frames | tch (the job's) | runtime ungated | runtime gated | gated - ungated | labels agree | s/frame ungated / gated |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    let pct = |(u, m): (f64, f64)| format!("{:.2} / {:.2}", 100.0 * u, 100.0 * m);
    let delta = |a: (f64, f64), b: (f64, f64)| {
        format!("{:+.2} / {:+.2}", 100.0 * (a.0 - b.0), 100.0 * (a.1 - b.1))
    };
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
