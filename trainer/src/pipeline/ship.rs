//! The shipped model: its checkpoint (the final fine-tuning's, or the pre-training's without real
//! scans) with the chosen head shifts and fusion, exported to `RUN/models` with calibration ranges,
//! rescored on the simulated validation frames when those changed it, and `--install` copying it.

use super::real::RealOutcome;
use super::sim::score_on_sim_val;
use super::{PipelineArgs, Stages};
use crate::export::manifest::Manifest;
use crate::export::{calibrate, export_net, ExportOptions, Provenance};
use crate::model::Fusion;
use crate::train::run_log::{RunPaths, ScaleMetrics};
use crate::train::{checkpoint, logit_adjust};
use anyhow::{Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{Scale, NUM_CLASSES};
use lmsc_runtime::kitti::Sequence;
use std::path::{Path, PathBuf};

/// The exported graphs, and the shipped weights' simulated validation scores when the adjustment or
/// the fusion changed them after their last validation.
pub(super) struct Shipped {
    pub manifest: Manifest,
    pub sim_val: Option<Vec<ScaleMetrics>>,
}

/// Exports the shipped model into `models` (one stage) and rescores it where it changed.
pub(super) fn export(
    a: &PipelineArgs,
    sim_ckpt: &Path,
    real: Option<&RealOutcome>,
    (sim_train, sim_val): (&[String], &[String]),
    models: &Path,
    st: &mut Stages,
) -> Result<Shipped> {
    let ship = match real {
        Some(_) => RunPaths::new(&a.run.join("real/final")).last,
        None => sim_ckpt.to_path_buf(),
    };
    st.start(&format!("exporting ONNX graphs to {}", models.display()));
    let fusion = real
        .and_then(|r| r.fusion.as_ref())
        .map(|f| f.fusion())
        .unwrap_or_default();
    let bias = real.map_or(&[][..], |r| &r.shipped_bias);
    let calib = calibration_dir(a, real, sim_train);
    let manifest = export_models(&ship, bias, &fusion, models, &calib)?;
    let changed = !bias.is_empty() || !fusion.is_identity();
    let sim_val = match changed {
        true => Some(score_on_sim_val(
            a,
            &models.join("checkpoint.safetensors"),
            sim_val,
        )?),
        false => None,
    };
    Ok(Shipped { manifest, sim_val })
}

/// The first training sequence's frames (real when there are real scans): what the calibration
/// ranges are measured on.
fn calibration_dir(a: &PipelineArgs, real: Option<&RealOutcome>, sim_train: &[String]) -> PathBuf {
    match real {
        Some(r) => Sequence::in_root(&r.data.train_root, &r.data.sequences[0]),
        None => Sequence::in_root(&a.data, &sim_train[0]),
    }
    .dir()
    .to_path_buf()
}

/// Graphs, calibration ranges (measured on 8 training frames) and the weights beside them, so
/// `lmsc-runtime bench` can time libtorch on the same weights. `bias` (the logit adjustment) goes into
/// the heads first, and `fusion` into the 1:1 output, so the checkpoint, the graphs and their golden
/// agreement all carry them.
fn export_models(
    ckpt: &Path,
    bias: &[(Scale, [f32; NUM_CLASSES])],
    fusion: &Fusion,
    models: &Path,
    calib_dir: &Path,
) -> Result<Manifest> {
    std::fs::create_dir_all(models).with_context(|| format!("creating {}", models.display()))?;
    // Weights only: a run's `last` checkpoint also carries the Adam moments (3x the size), which
    // nobody loading the shipped model needs.
    let ck = models.join("checkpoint.safetensors");
    let (mut net, mut meta) = checkpoint::load(ckpt, tch::Device::Cpu)
        .with_context(|| format!("loading {}", ckpt.display()))?;
    net.set_fusion(fusion.clone())?;
    meta.fusion = fusion.clone();
    if let (serde_json::Value::Object(m), false) = (&mut meta.run, fusion.is_identity()) {
        m.insert("fusion".into(), serde_json::json!(fusion.describe()));
    }
    for (scale, b) in bias {
        logit_adjust::apply(&net, *scale, b)?;
    }
    if !bias.is_empty() {
        if let serde_json::Value::Object(m) = &mut meta.run {
            m.insert(
                "logit_adjustment".into(),
                serde_json::json!(bias
                    .iter()
                    .map(|(s, b)| (s.name(), b.to_vec()))
                    .collect::<std::collections::BTreeMap<_, _>>()),
            );
        }
    }
    checkpoint::save(&net, &ck, &meta, &[])?;
    let calibration = calibrate(&net, calib_dir, 8)?;
    let opts = ExportOptions {
        calibration: Some(calibration),
        ..ExportOptions::default()
    };
    let manifest = export_net(&net, &Provenance::of_checkpoint(&ck, &meta), models, &opts)?;
    eprintln!("wrote {} graphs", manifest.graphs.len());
    Ok(manifest)
}

/// Copies the run's graphs, manifest, checkpoint and card over `dest` (each file atomically).
pub(super) fn install(models: &Path, dest: &Path) -> Result<()> {
    std::fs::create_dir_all(dest).with_context(|| format!("creating {}", dest.display()))?;
    for e in std::fs::read_dir(models).with_context(|| format!("listing {}", models.display()))? {
        let p = e?.path();
        if p.is_file() {
            let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            write_atomic(&dest.join(p.file_name().context("file name")?), &bytes)?;
        }
    }
    Ok(())
}
