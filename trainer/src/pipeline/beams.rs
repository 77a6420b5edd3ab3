//! `trainer beams`: the LMSCNet paper's fewer-layer ablation on the real-data protocol (issue 42). A
//! finished job's fold models score their held-out frames with the inputs cut to 32, 16 and 8 layers
//! ([`crate::data::layers`]; ground truth unchanged), and the logit adjustment and the fusion are
//! chosen nested over the folds on those inputs as the job chose them on the full ones, so each row
//! is the job's own nested figure at that layer count (64 reproduces the job's). Not a stage of the
//! default job: ~6 min per layer count on 2 cores.

use super::PipelineArgs;
use crate::data::layers::{self, LAYER_COUNTS};
use crate::data::real::{self, RealData, RealOptions};
use crate::train::protocol::{self, ProtocolReport};
use crate::train::run_log::RunPaths;
use crate::train::{fusion_choice, logit_adjust};
use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use lmsc_runtime::formats::voxel::read_packed;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti::Sequence;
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
    /// (scale, nested IoU, nested mIoU): 1:1 with the fusion, the coarser scales adjusted.
    pub scales: Vec<(String, f64, f64)>,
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
        let fc = fusion_choice::run(&real_n, &report, &adj, &out)?;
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
        let (frames, input_occupied) = occupancy(&real_n.eval_root, &data.sequences)?;
        let row = LayerRow {
            layers: n,
            frames,
            input_occupied,
            scales,
        };
        eprintln!("{}", markdown(std::slice::from_ref(&row)));
        rows.push(row);
    }
    let table = markdown(&rows);
    logit_adjust::write_report(&dir, "layers", &table, &rows)?;
    print!("{table}");
    Ok(rows)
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

/// The study's table: one row per layer count, IoU / mIoU per scale (percent).
pub fn markdown(rows: &[LayerRow]) -> String {
    let Some(first) = rows.first() else {
        return String::new();
    };
    let mut s = String::from("| layers | frames | input occupied |");
    for (scale, _, _) in &first.scales {
        s += &format!(" {scale} IoU / mIoU |");
    }
    s += "\n|---|---|---|";
    s += &"---|".repeat(first.scales.len());
    s += "\n";
    for r in rows {
        s += &format!(
            "| {} | {} | {:.2}% |",
            r.layers,
            r.frames,
            100.0 * r.input_occupied
        );
        for (_, iou, miou) in &r.scales {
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
    fn the_table_has_a_row_per_count_and_a_column_per_scale() {
        let row = |layers, iou| LayerRow {
            layers,
            frames: 20,
            input_occupied: 0.0061,
            scales: vec![("1:1".into(), iou, 0.101), ("1:2".into(), 0.67, 0.1)],
        };
        let t = markdown(&[row(64, 0.612), row(8, 0.3)]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 4, "{t}");
        assert!(lines[0].contains("1:1 IoU / mIoU") && lines[0].contains("1:2 IoU / mIoU"));
        assert!(
            lines[2].starts_with("| 64 | 20 | 0.61% | 61.2 / 10.10 |"),
            "{t}"
        );
        assert!(lines[3].starts_with("| 8 |"), "{t}");
        assert_eq!(markdown(&[]), "");
    }
}
