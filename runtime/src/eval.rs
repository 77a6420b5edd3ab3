//! Dataset-level SSC evaluation, following `evaluate_completion.py`: every `sequences/NN/voxels/*.label`
//! must have `PRED/sequences/NN/predictions/<same>.label` (raw ids, remapped with the same LUT as the truth),
//! scored where truth is not ignore and not invalid. Lower scales use LMSCNet's `.label_1_X` /
//! `.invalid_1_X` when present and pool the 1:1 truth otherwise.

use crate::error::{bail, ensure, invalid, Context, Result};
use crate::formats::voxel::{
    read_labels_raw, read_labels_remapped, read_packed, scaled_name, Release, ReleaseSignature,
};
use crate::grid::{GridDims, Scale, IGNORE_LABEL};
use crate::kitti;
use crate::labels::remap_slice;
use crate::metrics::{Confusion, Report};
use crate::pooling::{pool_invalid, pool_labels};
use crate::shard::Shard;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// SemanticKITTI root holding `sequences/NN/voxels/`.
    pub dataset: PathBuf,
    /// Root holding `sequences/NN/predictions/`.
    pub predictions: PathBuf,
    /// Sequence folder names, e.g. `["08"]`.
    pub sequences: Vec<String>,
    pub scale: Scale,
    /// Release of the *dataset* files; predictions are always v1.1 (what this project writes).
    pub release: Release,
    /// Full-resolution grid.
    pub dims: GridDims,
    /// Score only this shard's frames ([`Shard::owns`]); [`Partial`] files of all shards merge into
    /// exactly the unsharded result.
    pub shard: Shard,
}

/// Scores plus what they were computed over.
#[derive(Clone, Debug)]
pub struct EvalResult {
    pub report: Report,
    pub confusion: Confusion,
    pub frames: usize,
    /// E.g. that the ground truth looks like v1.0 files read as v1.1 ([`ReleaseSignature`]).
    pub notice: Option<String>,
}

pub use crate::kitti::sequence_name;

/// Frame stems (e.g. "000000") that have a 1:1 ground-truth `.label`, sorted. `.label_1_X` are skipped.
pub fn list_frames(voxels_dir: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(voxels_dir).with_context(|| {
        format!(
            "cannot list ground truth in {} (expected DATASET/sequences/NN/voxels)",
            voxels_dir.display()
        )
    })?;
    let mut stems = Vec::new();
    for e in entries {
        let e = e.with_context(|| format!("listing {}", voxels_dir.display()))?;
        let name = e.file_name();
        let name = name.to_string_lossy();
        if let Some(stem) = name.strip_suffix(".label") {
            if !stem.is_empty() && !stem.starts_with('.') {
                stems.push(stem.to_string());
            }
        }
    }
    stems.sort();
    Ok(stems)
}

/// Ground truth of one frame at `scale`: training classes (invalid already 255) and the invalid mask,
/// in v1.1 convention and file layout.
pub fn load_ground_truth(
    voxels_dir: &Path,
    stem: &str,
    scale: Scale,
    release: Release,
    dims: GridDims,
) -> Result<(Vec<u8>, Vec<u8>)> {
    let coarse = dims.at(scale)?;
    let pre_label = voxels_dir.join(scaled_name(stem, "label", scale));
    // Precomputed coarse files of a v1.0 dataset were pooled from shifted grids, which no 1-element
    // shift undoes, so for v1.0 we always pool the corrected 1:1 truth.
    if scale != Scale::S1_1 && release == Release::V1_1 && pre_label.is_file() {
        let labels = read_labels_remapped(&pre_label, coarse)?;
        let pre_invalid = voxels_dir.join(scaled_name(stem, "invalid", scale));
        let invalid = if pre_invalid.is_file() {
            read_packed(&pre_invalid, coarse)?
        } else {
            pool_invalid(&labels)
        };
        return Ok((labels, invalid));
    }
    let label_path = voxels_dir.join(format!("{stem}.label"));
    let invalid_path = voxels_dir.join(format!("{stem}.invalid"));
    let mut raw = read_labels_raw(&label_path, dims)?;
    release.to_v11(&mut raw);
    let mut invalid = read_packed(&invalid_path, dims).with_context(|| {
        format!("every ground-truth .label needs its .invalid mask beside it ({stem})")
    })?;
    release.to_v11(&mut invalid);
    let mut labels = remap_slice(&raw);
    for (l, &i) in labels.iter_mut().zip(&invalid) {
        if i != 0 {
            *l = IGNORE_LABEL;
        }
    }
    if scale == Scale::S1_1 {
        return Ok((labels, invalid));
    }
    let pooled = pool_labels(&labels, dims, scale)?;
    let inv = pool_invalid(&pooled);
    Ok((pooled, inv))
}

/// Path of a frame's prediction at `scale`: `<stem>.label` at 1:1; below it `<stem>_1_X.label`, the name
/// `lmsc-runtime --scale` writes (so one directory can hold every scale), or else LMSCNet's
/// `<stem>.label_1_X` when only that exists.
pub fn prediction_path(pred_dir: &Path, stem: &str, scale: Scale) -> PathBuf {
    if scale == Scale::S1_1 {
        return pred_dir.join(format!("{stem}.label"));
    }
    let ours = pred_dir.join(format!("{stem}_{}.label", scale.name()));
    let lmscnet = pred_dir.join(scaled_name(stem, "label", scale));
    if !ours.is_file() && lmscnet.is_file() {
        return lmscnet;
    }
    ours
}

/// Runs the evaluation over all frames of the chosen sequences.
pub fn evaluate(opts: &EvalOptions) -> Result<EvalResult> {
    opts.dims.at(opts.scale)?;
    if opts.sequences.is_empty() {
        bail!(invalid!("no sequences to evaluate"));
    }
    let mut conf = Confusion::new();
    let mut frames = 0;
    let mut sig = ReleaseSignature::default();
    for seq in &opts.sequences {
        let seq = sequence_name(seq)?;
        let voxels_dir = kitti::Sequence::in_root(&opts.dataset, &seq).voxels();
        let pred_dir = kitti::Sequence::in_root(&opts.predictions, &seq).predictions();
        let stems = list_frames(&voxels_dir)?;
        if stems.is_empty() {
            bail!(invalid!(
                "{}: no ground-truth .label files (test sequences ship only inputs)",
                voxels_dir.display()
            ));
        }
        let coarse = opts.dims.at(opts.scale)?;
        for stem in stems.iter().filter(|s| opts.shard.owns(&seq, s)) {
            let pred_path = prediction_path(&pred_dir, stem, opts.scale);
            if !pred_path.is_file() {
                let also = if opts.scale == Scale::S1_1 {
                    String::new()
                } else {
                    format!(
                        " (nor {}); `lmsc-runtime --scale {}` writes these names",
                        scaled_name(stem, "label", opts.scale),
                        opts.scale.name()
                    )
                };
                bail!(invalid!(
                    "missing prediction {}{also} for ground truth {}; every frame needs one",
                    pred_path.display(),
                    voxels_dir.join(format!("{stem}.label")).display()
                ));
            }
            let witness = ["bin", "invalid"].map(|e| voxels_dir.join(format!("{stem}.{e}")));
            sig.observe_files(&witness, opts.dims);
            let (gt, invalid) =
                load_ground_truth(&voxels_dir, stem, opts.scale, opts.release, opts.dims)
                    .with_context(|| format!("sequence {seq} frame {stem}"))?;
            let pred = remap_slice(&read_labels_raw(&pred_path, coarse)?);
            conf.add(&pred, &gt, Some(&invalid)).with_context(|| {
                format!(
                    "scoring {}: predictions must hold raw ids of real classes \
                     (learning_map_inv values such as 0, 10, 40), not ids that map to ignore",
                    pred_path.display()
                )
            })?;
            frames += 1;
        }
    }
    Ok(EvalResult {
        report: conf.report(),
        confusion: conf,
        frames,
        notice: sig.notice(opts.release, "ground-truth frames"),
    })
}

/// One shard's evaluation as a file: the confusion matrix and what it covers, so shards scored on
/// different machines merge into exactly the unsharded result ([`merge`]).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Partial {
    pub format: u32,
    pub scale: String,
    pub sequences: Vec<String>,
    /// `I/N`.
    pub shard: String,
    pub frames: usize,
    /// `confusion[pred][gt]`, 20 x 20.
    pub confusion: Vec<Vec<u64>>,
}

const PARTIAL_FORMAT: u32 = 1;

impl Partial {
    pub fn new(opts: &EvalOptions, result: &EvalResult) -> Partial {
        Partial {
            format: PARTIAL_FORMAT,
            scale: opts.scale.name().to_string(),
            sequences: opts.sequences.clone(),
            shard: opts.shard.to_string(),
            frames: result.frames,
            confusion: result.confusion.conf.iter().map(|r| r.to_vec()).collect(),
        }
    }

    /// Written atomically: a killed shard leaves no half file for the merge to read.
    pub fn write(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_vec_pretty(self)?;
        crate::fsutil::write_atomic(path, &json)
            .with_context(|| format!("cannot write {}", path.display()))
    }

    pub fn read(path: &Path) -> Result<Partial> {
        let text =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let p: Partial = serde_json::from_slice(&text).with_context(|| {
            format!(
                "{} is not an `lmsc-runtime eval --confusion` file",
                path.display()
            )
        })?;
        ensure!(
            p.format == PARTIAL_FORMAT,
            invalid!(
                "{}: format {} (this runtime reads {PARTIAL_FORMAT})",
                path.display(),
                p.format
            )
        );
        Ok(p)
    }
}

/// Sums the shards' matrices. Refuses files of different scales or sequences, and a set of shards
/// that is not exactly 0..N once each: a missing shard would otherwise give a quietly partial score.
pub fn merge(files: &[PathBuf]) -> Result<(EvalResult, Partial)> {
    ensure!(
        !files.is_empty(),
        invalid!("--merge needs the shards' confusion files")
    );
    let parts = files
        .iter()
        .map(|f| Partial::read(f))
        .collect::<Result<Vec<_>>>()?;
    let first = &parts[0];
    let mut seen: Vec<Shard> = Vec::new();
    let mut conf = Confusion::new();
    let mut frames = 0;
    for (p, f) in parts.iter().zip(files) {
        ensure!(
            p.scale == first.scale && p.sequences == first.sequences,
            invalid!(
                "{} scores scale {} of sequences {:?}, but {} scores scale {} of {:?}",
                f.display(),
                p.scale,
                p.sequences,
                files[0].display(),
                first.scale,
                first.sequences
            )
        );
        let shard: Shard = p.shard.parse().with_context(|| f.display().to_string())?;
        ensure!(
            !seen.contains(&shard),
            invalid!("shard {shard} appears twice ({})", f.display())
        );
        seen.push(shard);
        ensure!(
            p.confusion.len() == crate::grid::NUM_CLASSES
                && p.confusion
                    .iter()
                    .all(|r| r.len() == crate::grid::NUM_CLASSES),
            invalid!(
                "{}: the confusion matrix is not {n}x{n}",
                f.display(),
                n = crate::grid::NUM_CLASSES
            )
        );
        let mut c = Confusion::new();
        for (row, src) in c.conf.iter_mut().zip(&p.confusion) {
            row.copy_from_slice(src);
        }
        conf.merge(&c);
        frames += p.frames;
    }
    let count = seen[0].count();
    let mut missing: Vec<String> = (0..count)
        .filter(|&i| !seen.iter().any(|s| s.index() == i && s.count() == count))
        .map(|i| format!("{i}/{count}"))
        .collect();
    if seen.iter().any(|s| s.count() != count) {
        missing.push("(shards of different counts)".into());
    }
    ensure!(
        missing.is_empty(),
        invalid!(
            "the shards do not cover the dataset: missing {}",
            missing.join(", ")
        )
    );
    let merged = Partial {
        shard: Shard::ALL.to_string(),
        frames,
        confusion: conf.conf.iter().map(|r| r.to_vec()).collect(),
        ..first.clone()
    };
    Ok((
        EvalResult {
            report: conf.report(),
            confusion: conf,
            frames,
            notice: None,
        },
        merged,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prediction_names_follow_what_the_run_writes() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        assert_eq!(
            prediction_path(d, "000005", Scale::S1_1),
            d.join("000005.label")
        );
        assert_eq!(
            prediction_path(d, "000005", Scale::S1_4),
            d.join("000005_1_4.label")
        );
        std::fs::write(d.join("000005.label_1_4"), b"").unwrap();
        assert_eq!(
            prediction_path(d, "000005", Scale::S1_4),
            d.join("000005.label_1_4")
        );
        std::fs::write(d.join("000005_1_4.label"), b"").unwrap();
        assert_eq!(
            prediction_path(d, "000005", Scale::S1_4),
            d.join("000005_1_4.label")
        );
    }
}
