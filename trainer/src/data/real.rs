//! Real labelled LiDAR sequences (SemanticKITTI / KITTI-odometry layout) made into the two datasets the
//! real-data protocol needs:
//!
//! - `train/`: every scan an anchor, its target aggregating the other scans of the window, past and
//!   future. Denser ground truth from few scans; used for training only.
//! - `eval/`: every 5th scan, future scans only, exactly as SemanticKITTI built its files, so scores
//!   compare with the official procedure and with earlier figures.
//!
//! Only SemanticKITTI's training sequences (00-07, 09, 10) are used: 08 is the validation split and is
//! never read, 11-21 have no labels.

use crate::data::dataset::TRAIN_SEQUENCES;
use crate::data::layers;
use anyhow::{bail, Context, Result};
use lmsc_datagen::ssc_labels::{build_sequence, SscOptions};
use lmsc_runtime::formats::voxel::{read_occupancy, read_packed, Release};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti::Sequence;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// How the two datasets are built.
#[derive(Clone, Debug)]
pub struct RealOptions {
    /// Earlier scans in a training frame's window (the evaluation frames use none).
    pub past_scans: usize,
    /// Later scans in every window (SemanticKITTI: 70).
    pub future_scans: usize,
    /// Scans between evaluation anchors (SemanticKITTI: 5).
    pub eval_stride: usize,
}

impl Default for RealOptions {
    fn default() -> Self {
        RealOptions {
            past_scans: 70,
            future_scans: 70,
            eval_stride: 5,
        }
    }
}

/// The prepared real data.
#[derive(Clone, Debug, Serialize)]
pub struct RealData {
    /// Where the scans were read (after unpacking, when the source was compressed).
    pub source: PathBuf,
    pub train_root: PathBuf,
    pub eval_root: PathBuf,
    pub sequences: Vec<String>,
    /// Known (non-invalid) share of the grid, ours against the official files where they exist.
    pub density: Vec<Density>,
}

/// One frame's ground-truth density: the fraction of the grid that is not `.invalid`.
#[derive(Clone, Debug, Serialize)]
pub struct Density {
    pub sequence: String,
    pub frame: String,
    pub official: Option<f64>,
    /// Future scans only (the evaluation frame).
    pub future_only: f64,
    /// Past and future scans (the training frame).
    pub past_and_future: f64,
    /// Labelled (non-empty) voxels in the two targets.
    pub occupied_future_only: usize,
    pub occupied_past_and_future: usize,
}

/// Sequences of `root` that hold labelled scans, among SemanticKITTI's training sequences.
fn labelled_sequences(root: &Path) -> Vec<String> {
    TRAIN_SEQUENCES
        .iter()
        .filter(|s| {
            let q = Sequence::in_root(root, s);
            q.poses().is_file() && q.velodyne().is_dir() && q.labels().is_dir()
        })
        .map(|s| s.to_string())
        .collect()
}

fn has_plain_scans(root: &Path, seq: &str) -> bool {
    let dir = Sequence::in_root(root, seq).velodyne();
    std::fs::read_dir(dir)
        .map(|mut it| it.any(|e| e.is_ok_and(|e| e.path().extension().is_some_and(|x| x == "bin"))))
        .unwrap_or(false)
}

/// The directory holding plain scans: `source` itself, or (for the project's compressed mini set,
/// which ships an `unpack.sh`) its unpacked copy under `work/source`.
fn plain_source(source: &Path, work: &Path) -> Result<PathBuf> {
    let seqs = labelled_sequences(source);
    if seqs.is_empty() {
        bail!(
            "{}: no labelled SemanticKITTI training sequence (expected sequences/NN/{{velodyne,labels,poses.txt}} \
             for NN in 00-07, 09, 10)",
            source.display()
        );
    }
    if seqs.iter().all(|s| has_plain_scans(source, s)) {
        return Ok(source.to_path_buf());
    }
    let unpack = source.join("unpack.sh");
    if !unpack.is_file() {
        bail!(
            "{}: some sequences have no plain velodyne/*.bin scans and there is no unpack.sh to make them",
            source.display()
        );
    }
    let dest = work.join("source");
    std::fs::create_dir_all(work).with_context(|| format!("creating {}", work.display()))?;
    eprintln!("unpacking {} into {}", source.display(), dest.display());
    let status = Command::new("bash")
        .arg(&unpack)
        .arg(&dest)
        .status()
        .with_context(|| format!("running bash {}", unpack.display()))?;
    if !status.success() {
        bail!(
            "bash {} {} failed ({status}); see its message above (it needs xz, Debian's xz-utils)",
            unpack.display(),
            dest.display()
        );
    }
    Ok(dest)
}

/// Builds (or reuses, when complete) `work/train` and `work/eval` from the labelled sequences of `source`.
pub fn prepare(source: &Path, work: &Path, opts: &RealOptions, progress: bool) -> Result<RealData> {
    let t0 = Instant::now();
    let src = plain_source(source, work)?;
    let sequences = labelled_sequences(&src);
    let (train_root, eval_root) = (work.join("train"), work.join("eval"));
    for seq in &sequences {
        let scans = Sequence::in_root(&src, seq);
        for (root, past, stride) in [
            (&train_root, opts.past_scans, 1),
            (&eval_root, 0, opts.eval_stride),
        ] {
            let out = Sequence::in_root(root, seq).voxels();
            let marker = out.join(".complete");
            if marker.is_file() {
                continue;
            }
            let o = SscOptions {
                future_scans: opts.future_scans,
                past_scans: past,
                stride,
                out_dir: Some(out.clone()),
                ..SscOptions::default()
            };
            build_sequence(scans.dir(), &o, progress)
                .with_context(|| format!("building SSC labels for {}", scans.dir().display()))?;
            write_atomic(&marker, b"complete\n")?;
        }
        for root in [&train_root, &eval_root] {
            let out = Sequence::in_root(root, seq).voxels();
            let n = layers::write_variants(&scans, &out, GridDims::SEMANTIC_KITTI)
                .with_context(|| format!("fewer-layer inputs of sequence {seq}"))?;
            if progress && n > 0 {
                eprintln!(
                    "sequence {seq}: {n} frames at {:?} layers in {}",
                    layers::LAYER_COUNTS,
                    out.display()
                );
            }
        }
    }
    let density = measure_density(&src, &train_root, &eval_root, &sequences)?;
    if progress {
        eprintln!(
            "real data: {} sequences from {} ready in {:.0} s",
            sequences.len(),
            src.display(),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(RealData {
        source: src,
        train_root,
        eval_root,
        sequences,
        density,
    })
}

/// Densities of every evaluation frame that also has a training frame (all of them: training frames
/// exist for every scan).
fn measure_density(
    src: &Path,
    train_root: &Path,
    eval_root: &Path,
    sequences: &[String],
) -> Result<Vec<Density>> {
    let dims = GridDims::SEMANTIC_KITTI;
    let known =
        |inv: &[u8]| 1.0 - inv.iter().filter(|&&v| v != 0).count() as f64 / inv.len() as f64;
    let occupied = |p: &Path| -> Result<usize> {
        let raw = lmsc_runtime::formats::voxel::read_labels_raw(p, dims)?;
        Ok(raw
            .iter()
            .filter(|&&l| {
                lmsc_runtime::labels::remap(l) != 0 && lmsc_runtime::labels::remap(l) != 255
            })
            .count())
    };
    let mut out = Vec::new();
    for seq in sequences {
        let (eval, train) = (
            Sequence::in_root(eval_root, seq),
            Sequence::in_root(train_root, seq),
        );
        for frame in lmsc_runtime::eval::list_frames(&eval.voxels())? {
            let official_path = Sequence::in_root(src, seq).voxel_file(&frame, "invalid");
            // The shared mini set's official files are the v1.0 release (one voxel higher).
            let official = official_path
                .is_file()
                .then(|| read_occupancy(&official_path, dims, Release::V1_0))
                .transpose()?
                .map(|g| known(&g));
            let inv = |s: &Sequence| read_packed(&s.voxel_file(&frame, "invalid"), dims);
            out.push(Density {
                sequence: seq.clone(),
                frame: frame.clone(),
                official,
                future_only: known(&inv(&eval)?),
                past_and_future: known(&inv(&train)?),
                occupied_future_only: occupied(&eval.voxel_file(&frame, "label"))?,
                occupied_past_and_future: occupied(&train.voxel_file(&frame, "label"))?,
            });
        }
    }
    Ok(out)
}

/// The density table (Markdown), with means over frames.
pub fn density_table(d: &[Density]) -> String {
    let mut s = String::from(
        "| seq | frame | known (not invalid), official 71-scan file | ours, future scans only | ours, past + future | labelled voxels, future only -> past + future |\n|---|---|---|---|---|---|\n",
    );
    let pct = |v: f64| format!("{:.1}%", 100.0 * v);
    for r in d {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} -> {} |\n",
            r.sequence,
            r.frame,
            r.official.map(pct).unwrap_or_else(|| "-".into()),
            pct(r.future_only),
            pct(r.past_and_future),
            r.occupied_future_only,
            r.occupied_past_and_future
        );
    }
    let n = d.len().max(1) as f64;
    let off: Vec<f64> = d.iter().filter_map(|r| r.official).collect();
    s += &format!(
        "| mean | {} frames | {} | {} | {} | {:.0} -> {:.0} |\n",
        d.len(),
        if off.is_empty() {
            "-".into()
        } else {
            pct(off.iter().sum::<f64>() / off.len() as f64)
        },
        pct(d.iter().map(|r| r.future_only).sum::<f64>() / n),
        pct(d.iter().map(|r| r.past_and_future).sum::<f64>() / n),
        d.iter().map(|r| r.occupied_future_only as f64).sum::<f64>() / n,
        d.iter()
            .map(|r| r.occupied_past_and_future as f64)
            .sum::<f64>()
            / n,
    );
    s
}

/// Sim against real, from `trainer synth-stats` of both roots: each class's share of the labelled
/// voxels (so the two ground truths' different densities do not hide the class mix), and the densities.
pub fn sim_real_table(sim_root: &Path, real_root: &Path, dims: GridDims) -> Result<String> {
    let sim = lmsc_datagen::stats::dataset_stats(sim_root, dims)?;
    let real = lmsc_datagen::stats::dataset_stats(real_root, dims)?;
    let labelled = |d: &lmsc_datagen::stats::DatasetStats| -> f64 {
        d.classes
            .iter()
            .skip(1)
            .map(|c| c.voxels)
            .sum::<u64>()
            .max(1) as f64
    };
    let (ls, lr) = (labelled(&sim), labelled(&real));
    let total = |d: &lmsc_datagen::stats::DatasetStats| -> f64 {
        d.classes.iter().map(|c| c.voxels).sum::<u64>().max(1) as f64
    };
    let mut rows: Vec<(String, f64, f64)> = real
        .classes
        .iter()
        .skip(1)
        .zip(sim.classes.iter().skip(1))
        .map(|(r, s)| (r.name.clone(), r.voxels as f64 / lr, s.voxels as f64 / ls))
        .collect();
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    let mut t = format!(
        "| | real ({} frames) | simulated ({} frames) | sim / real |\n|---|---|---|---|\n",
        real.frames, sim.frames
    );
    let ratio = |s: f64, r: f64| {
        if r > 0.0 {
            format!("{:.2}", s / r)
        } else {
            "-".into()
        }
    };
    t += &format!(
        "| input occupancy | {:.2}% | {:.2}% | {} |\n| known (not invalid) | {:.1}% | {:.1}% | {} |\n| labelled share of known voxels | {:.2}% | {:.2}% | {} |\n",
        100.0 * real.input_occupancy.mean,
        100.0 * sim.input_occupancy.mean,
        ratio(sim.input_occupancy.mean, real.input_occupancy.mean),
        100.0 * real.known_fraction.mean,
        100.0 * sim.known_fraction.mean,
        ratio(sim.known_fraction.mean, real.known_fraction.mean),
        100.0 * lr / total(&real),
        100.0 * ls / total(&sim),
        ratio(ls / total(&sim), lr / total(&real)),
    );
    t += &format!(
        "| road voxels in their most common z layer | {:.1}% | {:.1}% | {} |\n",
        100.0 * real.road_top_layer,
        100.0 * sim.road_top_layer,
        ratio(sim.road_top_layer, real.road_top_layer),
    );
    for (name, r, s) in rows {
        t += &format!(
            "| {name} (% of labelled) | {:.2} | {:.2} | {} |\n",
            100.0 * r,
            100.0 * s,
            ratio(s, r)
        );
    }
    Ok(t)
}
