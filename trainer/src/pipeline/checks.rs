//! The runtime checks on the exported graphs: `lmsc-runtime` completing a held-out frame (the job's
//! prediction and PNG), and the int8 path's agreement with float ([`super::int8`]).

use super::real::RealOutcome;
use super::{int8, PipelineArgs, Stages};
use anyhow::{Context, Result};
use lmsc_cli::run::{run, Extras, ModelSource, RunConfig};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::kitti::Sequence;
use std::path::{Path, PathBuf};

/// Runs the exported 1:1 graph on the first held-out frame (real when there are real scans) into
/// `RUN/prediction`; returns that folder.
pub(super) fn predict_frame(
    a: &PipelineArgs,
    real: Option<&RealOutcome>,
    sim_val: &[String],
    models: &Path,
    st: &mut Stages,
) -> Result<PathBuf> {
    st.start("lmsc-runtime on a held-out frame");
    let frame = match real {
        Some(r) => first_frame(&r.data.eval_root, &r.data.sequences[0])?,
        None => first_frame(&a.data, &sim_val[0])?,
    };
    let out = a.run.join("prediction");
    let cfg = RunConfig {
        scale: Some(Scale::S1_1),
        extras: Extras {
            png: true,
            ..Extras::default()
        },
        overwrite: true,
        progress: false,
        ..RunConfig::new(ModelSource::Directory(models.to_path_buf()), &frame, &out)
    };
    run(&cfg).context("running the exported 1:1 graph")?;
    Ok(out)
}

/// The int8 agreement table (or why it could not be measured: a warning, not a failure) and the
/// frames it ran on.
pub(super) fn int8_agreement(
    a: &PipelineArgs,
    real: Option<&RealOutcome>,
    sim_val: &[String],
    models: &Path,
    st: &mut Stages,
) -> (std::result::Result<Vec<int8::Agreement>, String>, PathBuf) {
    st.start("int8 agreement (--kernels native-int8 against native)");
    let input = match real {
        Some(r) => r.data.eval_root.clone(),
        None => Sequence::in_root(&a.data, &sim_val[0]).dir().to_path_buf(),
    };
    let rows = int8::measure(models, &input, &a.run.join("int8")).map_err(|e| format!("{e:#}"));
    match &rows {
        Ok(rows) => eprint!("{}", int8::table(rows)),
        Err(e) => eprintln!("warning: int8 agreement not measured: {e}"),
    }
    (rows, input)
}

/// The first input frame of a sequence's `voxels/` folder.
fn first_frame(root: &Path, seq: &str) -> Result<PathBuf> {
    let dir = Sequence::in_root(root, seq).voxels();
    let mut bins: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "bin"))
        .collect();
    bins.sort();
    bins.into_iter()
        .next()
        .with_context(|| format!("no .bin frames in {}", dir.display()))
}
