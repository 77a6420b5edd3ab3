//! The int8 agreement of the exported graphs: `lmsc-runtime --kernels native-int8` against the float
//! `native` path on the same frames, voxel by voxel and in IoU / mIoU, at every scale (what
//! `scripts/compare_kernels.py` measures, done in-process so the card carries it).

use anyhow::{Context, Result};
use lmsc_cli::run::{run, ModelSource, RunConfig};
use lmsc_runtime::engine::{Engine, EngineOptions, Kernels};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::metrics::Report;
use std::path::{Path, PathBuf};

pub struct Agreement {
    pub scale: Scale,
    pub frames: usize,
    /// Share of all voxels with the same label, and of those either path calls occupied.
    pub same: f64,
    pub same_occupied: f64,
    pub float: Option<Report>,
    pub int8: Option<Report>,
    /// The layers the graph's int8 trunk keeps in float (measured at export).
    pub float_layers: Vec<String>,
}

fn label_files(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let p = e?.path();
        if p.is_dir() {
            label_files(&p, out)?;
        } else if p.extension().is_some_and(|x| x == "label") {
            out.push(p);
        }
    }
    Ok(())
}

/// Runs both kernels over `input` (a SemanticKITTI tree with ground truth) into `work/`.
pub fn measure(models: &Path, input: &Path, work: &Path) -> Result<Vec<Agreement>> {
    let engine = Engine::open_with(
        models,
        &EngineOptions {
            kernels: Kernels::NativeInt8,
            threads: Some(1),
            ..Default::default()
        },
    )
    .with_context(|| format!("opening {} with the int8 trunk", models.display()))?;
    let mut rows = Vec::new();
    for scale in Scale::ALL {
        let mut reports = Vec::new();
        let mut dirs = Vec::new();
        for (name, kernels) in [
            ("native", Kernels::Native),
            ("native-int8", Kernels::NativeInt8),
        ] {
            let out = work.join(format!("{name}_{}", scale.name()));
            let mut cfg = RunConfig::new(ModelSource::Directory(models.to_path_buf()), input, &out);
            cfg.scale = Some(scale);
            cfg.engine.kernels = kernels;
            cfg.eval = true;
            cfg.overwrite = true;
            cfg.progress = false;
            let s = run(&cfg).with_context(|| format!("--kernels {name} at {}", scale.name()))?;
            reports.push(s.report);
            dirs.push(out);
        }
        let mut files = Vec::new();
        label_files(&dirs[0], &mut files)?;
        let (mut same, mut total, mut occ, mut occ_same) = (0u64, 0u64, 0u64, 0u64);
        for f in &files {
            let other = dirs[1].join(f.strip_prefix(&dirs[0])?);
            let (a, b) = (std::fs::read(f)?, std::fs::read(&other)?);
            for (x, y) in a.chunks_exact(2).zip(b.chunks_exact(2)) {
                let either = x != [0, 0] || y != [0, 0];
                same += (x == y) as u64;
                total += 1;
                occ += either as u64;
                occ_same += (either && x == y) as u64;
            }
        }
        let int8 = reports.pop().flatten();
        rows.push(Agreement {
            scale,
            frames: files.len(),
            same: same as f64 / total.max(1) as f64,
            same_occupied: occ_same as f64 / occ.max(1) as f64,
            float: reports.pop().flatten(),
            int8,
            float_layers: engine
                .info(scale)
                .ok()
                .and_then(|i| i.int8_float.clone())
                .unwrap_or_default(),
        });
    }
    Ok(rows)
}

pub fn table(rows: &[Agreement]) -> String {
    let pair = |r: &Option<Report>| {
        r.as_ref().map_or("-".into(), |r| {
            format!("{:.2} / {:.2}", 100.0 * r.iou_completion, 100.0 * r.miou)
        })
    };
    let mut s = String::from(
        "| scale | frames | voxels agreeing (occupied) | IoU / mIoU % float | int8 | kept in float |\n|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {:.3}% ({:.2}%) | {} | {} | {} |\n",
            r.scale.name(),
            r.frames,
            100.0 * r.same,
            100.0 * r.same_occupied,
            pair(&r.float),
            pair(&r.int8),
            match &r.float_layers[..] {
                [] => "-".to_string(),
                l => l.join(", "),
            }
        );
    }
    s
}
