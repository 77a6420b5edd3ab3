//! `trainer beams`: the LMSCNet paper's fewer-layer ablation on the real-data protocol (issue 42). A
//! finished job's fold models score their held-out frames with the inputs cut to 32, 16 and 8 layers
//! ([`crate::data::layers`]; ground truth unchanged), and the logit adjustment and the fusion are
//! chosen nested over the folds on those inputs as the job chose them on the full ones, so each row
//! is the job's own nested figure at that layer count (64 reproduces the job's). The shipped graphs
//! carry the 64-layer choices for every sensor, so each count is also scored with those
//! ([`crate::train::fixed_choice`]): what a thinner sensor gets from the graphs as shipped. Not a
//! stage of the default job: ~6 min per layer count on 2 cores with the grids of 2026-12-24; 23 min
//! for one count on 2026-12-25 (the wider coarse grid and the second scoring, beside builds).

use super::fold_graphs::read_stage;
use super::PipelineArgs;
use crate::data::layers::{self, LAYER_COUNTS};
use crate::data::real::{self, RealData, RealOptions};
use crate::train::logit_adjust::Adjustment;
use crate::train::protocol::{self, ProtocolReport};
use crate::train::run_log::RunPaths;
use crate::train::{fixed_choice, fusion_choice, logit_adjust};
use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use lmsc_runtime::formats::voxel::read_packed;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti::Sequence;
use lmsc_runtime::metrics::Confusion;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Args, Debug, Clone)]
pub struct BeamsArgs {
    /// The job whose folds are scored: its `--out`, `--data`, `--real` and `--folds`, as it ran.
    #[command(flatten)]
    pub job: PipelineArgs,
    /// Layer counts to score (64: the scans as they are).
    #[arg(long, value_delimiter = ',', default_value = "64,32,16,8")]
    pub layers: Vec<usize>,
}

/// One layer count's nested figures, fractions.
#[derive(Clone, Debug, Serialize)]
pub struct LayerRow {
    pub layers: usize,
    pub frames: usize,
    /// Mean occupied share of the input grids.
    pub input_occupied: f64,
    /// (scale, nested IoU, nested mIoU): 1:1 with the fusion, the coarser scales adjusted, both
    /// chosen again on this count's inputs.
    pub scales: Vec<(String, f64, f64)>,
    /// The same with each fold's adjustment and fusion as the job chose them (on 64 layers).
    pub job_choices: Vec<(String, f64, f64)>,
}

/// Scores every requested layer count; writes `RUN/real/layers.{md,json}` and the stages' reports in
/// `RUN/real/layers_N/`.
pub fn run(b: &BeamsArgs) -> Result<Vec<LayerRow>> {
    let a = &b.job;
    for &n in &b.layers {
        ensure!(
            n == 64 || LAYER_COUNTS.contains(&n),
            "--layers {n}: the study has 64 and {LAYER_COUNTS:?}"
        );
    }
    let Some(src) = super::real_source(a) else {
        bail!("no real labelled scans: pass --real ROOT (the job's), or put ../shared beside the project");
    };
    ensure!(
        a.folds >= 2,
        "--folds {}: the nested choices need at least two folds",
        a.folds
    );
    let work = a.data.with_file_name("real");
    let data = real::prepare(&src, &work, &RealOptions::default(), true)?;
    let dir = a.run.join("real");
    let folds = protocol::folds(&data.sequences, a.folds)?;
    for f in &folds {
        let last = RunPaths::new(&protocol::fold_dir(&dir, f.index)).last;
        ensure!(
            last.is_file(),
            "{} is missing: run the job first (`trainer pipeline` with the same --out {}), then this",
            last.display(),
            a.run.display()
        );
    }
    let job_adj: Adjustment = read_stage(&dir, "adjust")?;
    let job_fusion: fusion_choice::FusionChoice = read_stage(&dir, "fusion")?;
    // Each fold's 64-layer choices, the same at every count.
    let picks = fixed_choice::fixed_picks(&job_adj, &job_fusion, folds.len())?;
    let schedule = super::real::schedule(a, Path::new(super::COMMITTED_PRETRAINED));
    let mut rows = Vec::new();
    for &n in &b.layers {
        eprintln!("\n== {n} layers");
        let eval_root = match n {
            64 => data.eval_root.clone(),
            _ => layers::eval_tree(
                &data.eval_root,
                &data.sequences,
                n,
                &work.join(format!("eval_l{n}")),
            )?,
        };
        let real_n = RealData {
            eval_root,
            ..data.clone()
        };
        let out = dir.join(format!("layers_{n}"));
        link_folds(&dir, &out, &folds)?;
        let report = ProtocolReport {
            folds: folds
                .iter()
                .map(|f| {
                    let ckpt = RunPaths::new(&protocol::fold_dir(&dir, f.index)).last;
                    let scores = out.join("scores").join(format!("fold_{}", f.index));
                    protocol::score_fold(&real_n, f.clone(), &ckpt, &scores)
                })
                .collect::<Result<_>>()?,
            schedule: schedule.clone(),
        };
        report.write(&out)?;
        let adj = logit_adjust::run(&real_n, &report, &out)?;
        let mut fused = vec![Confusion::new(); picks.len()];
        let fc = fusion_choice::run_observed(
            &real_n,
            &report,
            &adj,
            a.fusion_objective(),
            &out,
            |g, b| picks[g].score(b, &mut fused[g]),
        )?;
        let mut scales = vec![("1:1".to_string(), fc.nested_mean().0, fc.nested_mean().1)];
        for c in adj
            .scales
            .iter()
            .filter(|c| c.scale != "1:1" && c.scale != "1_1")
        {
            let k = c.nested.len().max(1) as f64;
            scales.push((
                c.scale.clone(),
                c.nested.iter().map(|x| x.0).sum::<f64>() / k,
                c.nested.iter().map(|x| x.1).sum::<f64>() / k,
            ));
        }
        let mut job_choices = vec![(
            "1:1".to_string(),
            mean(fused.iter().map(|c| c.completion().0)),
            mean(fused.iter().map(|c| c.miou())),
        )];
        for (scale, figures) in fixed_choice::coarse_figures(&job_adj, &adj)? {
            job_choices.push((
                scale,
                mean(figures.iter().map(|x| x.0)),
                mean(figures.iter().map(|x| x.1)),
            ));
        }
        if n == 64 {
            // The same folds, inputs and choices as the job's: its nested figure again, or the
            // folds or their reports changed since the job ran.
            let (u, m) = job_fusion.nested_mean();
            eprintln!(
                "64 layers with the job's choices: 1:1 {:.2} / {:.2}; the job's nested figure: {:.2} / {:.2}{}",
                100.0 * job_choices[0].1,
                100.0 * job_choices[0].2,
                100.0 * u,
                100.0 * m,
                if (u - job_choices[0].1).abs() + (m - job_choices[0].2).abs() > 1e-9 {
                    " (they differ: were the folds trained or chosen again after the job?)"
                } else {
                    ""
                }
            );
        }
        let (frames, input_occupied) = occupancy(&real_n.eval_root, &data.sequences)?;
        let row = LayerRow {
            layers: n,
            frames,
            input_occupied,
            scales,
            job_choices,
        };
        eprintln!("{}", markdown(std::slice::from_ref(&row)));
        rows.push(row);
    }
    let table = markdown(&rows);
    logit_adjust::write_report(&dir, "layers", &table, &rows)?;
    print!("{table}");
    Ok(rows)
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f64
}

/// `out/fold_K` -> `dir/fold_K`: the stages find each fold's checkpoint where they look, and write
/// their reports into `out`, not over the job's.
fn link_folds(dir: &Path, out: &Path, folds: &[protocol::Fold]) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    for f in folds {
        let link = protocol::fold_dir(out, f.index);
        if link.symlink_metadata().is_ok() {
            continue;
        }
        let target: PathBuf = std::fs::canonicalize(protocol::fold_dir(dir, f.index))
            .with_context(|| format!("resolving fold {} of {}", f.index, dir.display()))?;
        std::os::unix::fs::symlink(&target, &link)
            .with_context(|| format!("linking {}", link.display()))?;
    }
    Ok(())
}

/// Frames and mean input occupancy of an evaluation tree.
fn occupancy(root: &Path, sequences: &[String]) -> Result<(usize, f64)> {
    let dims = GridDims::SEMANTIC_KITTI;
    let (mut frames, mut sum) = (0usize, 0f64);
    for seq in sequences {
        let s = Sequence::in_root(root, seq);
        for id in lmsc_runtime::eval::list_frames(&s.voxels())? {
            let g = read_packed(&s.voxel_file(&id, "bin"), dims)?;
            sum += g.iter().filter(|&&v| v != 0).count() as f64 / g.len() as f64;
            frames += 1;
        }
    }
    Ok((frames, sum / frames.max(1) as f64))
}

/// The study's tables, one row per layer count, IoU / mIoU per scale (percent): first with the job's
/// choices (the graphs as shipped), then with the choices made again at each count.
pub fn markdown(rows: &[LayerRow]) -> String {
    if rows.is_empty() {
        return String::new();
    }
    format!(
        "Each fold with the adjustment and fusion the job chose for it on 64 layers (the shipped graphs):\n\n{}\n\
         The adjustment and fusion chosen again, nested, on each count's inputs (a per-sensor choice the \
         graphs do not carry):\n\n{}",
        table(rows, |r| &r.job_choices),
        table(rows, |r| &r.scales)
    )
}

fn table(rows: &[LayerRow], figures: impl Fn(&LayerRow) -> &[(String, f64, f64)]) -> String {
    let Some(first) = rows.first() else {
        return String::new();
    };
    let mut s = String::from("| layers | frames | input occupied |");
    for (scale, _, _) in figures(first) {
        s += &format!(" {} IoU / mIoU |", scale.replace('_', ":"));
    }
    s += "\n|---|---|---|";
    s += &"---|".repeat(figures(first).len());
    s += "\n";
    for r in rows {
        s += &format!(
            "| {} | {} | {:.2}% |",
            r.layers,
            r.frames,
            100.0 * r.input_occupied
        );
        for (_, iou, miou) in figures(r) {
            s += &format!(" {:.1} / {:.2} |", 100.0 * iou, 100.0 * miou);
        }
        s += "\n";
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tables_have_a_row_per_count_and_a_column_per_scale() {
        let row = |layers, iou| LayerRow {
            layers,
            frames: 20,
            input_occupied: 0.0061,
            scales: vec![("1:1".into(), iou, 0.101), ("1_2".into(), 0.67, 0.1)],
            job_choices: vec![("1:1".into(), iou - 0.1, 0.09), ("1_2".into(), 0.6, 0.1)],
        };
        let t = markdown(&[row(64, 0.612), row(8, 0.3)]);
        let lines: Vec<&str> = t.lines().filter(|l| l.starts_with('|')).collect();
        assert_eq!(lines.len(), 8, "{t}");
        assert!(
            lines[0].contains("1:1 IoU / mIoU") && lines[0].contains("1:2 IoU / mIoU"),
            "{t}"
        );
        // The job's choices first, then the choices made again.
        assert!(
            lines[2].starts_with("| 64 | 20 | 0.61% | 51.2 / 9.00 | 60.0 / 10.00 |"),
            "{t}"
        );
        assert!(lines[3].starts_with("| 8 |"), "{t}");
        assert!(
            lines[6].starts_with("| 64 | 20 | 0.61% | 61.2 / 10.10 |"),
            "{t}"
        );
        assert!(
            t.find("on 64 layers").unwrap() < t.find("chosen again").unwrap(),
            "{t}"
        );
        assert_eq!(markdown(&[]), "");
    }
}
