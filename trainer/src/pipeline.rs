//! The default job (`cargo run -p trainer` with no arguments): simulated data -> train -> validate ->
//! export -> run the runtime on a validation frame. Each stage is skipped when its output is complete,
//! so an interrupted job picks up where it stopped.

use crate::export::{calibrate, export_net, ExportOptions, Provenance};
use crate::model::Variant;
use crate::train::checkpoint;
use crate::train::fit::{self, RunPaths, TrainOptions};
use anyhow::{Context, Result};
use clap::Args;
use lmsc_datagen::synth::{generate, SynthOptions};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::run::{run, RunArgs};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug, Clone)]
pub struct PipelineArgs {
    /// Simulated dataset root (generated when absent).
    #[arg(long, default_value = "data/synth")]
    pub data: PathBuf,
    /// Training run directory.
    #[arg(long, default_value = "runs/default")]
    pub run: PathBuf,
    /// Where the exported graphs go.
    #[arg(long, default_value = "models")]
    pub models: PathBuf,
    /// Simulated sequences: all but the last train, the last validates.
    #[arg(long, default_value_t = 4)]
    pub sequences: usize,
    /// LiDAR scans per simulated sequence (every 5th gets SSC labels, as in SemanticKITTI).
    #[arg(long, default_value_t = 100)]
    pub scans: usize,
    /// Sized so the whole job takes about 30 minutes on 2 cores (~65 s per epoch of 60 crops plus a
    /// 4-frame validation).
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// Training crop side (voxels); validation is full size.
    #[arg(long, default_value_t = 64)]
    pub crop: usize,
    /// Validation frames per epoch.
    #[arg(long, default_value_t = 4)]
    pub val_frames: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Real labelled SemanticKITTI scans (KITTI-odometry layout) for the sim-to-real check; skipped
    /// when absent. Default: the project's shared mini set.
    #[arg(long)]
    pub real: Option<PathBuf>,
    /// Grid (tests use a small one; the default is SemanticKITTI's).
    #[arg(long, default_value = "256x256x32", hide = true)]
    pub grid: GridDims,
}

impl Default for PipelineArgs {
    fn default() -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct P {
            #[command(flatten)]
            a: PipelineArgs,
        }
        P::parse_from(["pipeline"]).a
    }
}

fn stage(n: usize, what: &str) {
    eprintln!("\n== [{n}/5] {what}");
}

pub fn run_pipeline(a: &PipelineArgs) -> Result<()> {
    let t0 = Instant::now();
    let seqs: Vec<String> = (0..a.sequences).map(|i| format!("{i:02}")).collect();
    anyhow::ensure!(
        a.sequences >= 2,
        "--sequences {}: need at least one training and one validation sequence",
        a.sequences
    );
    let (train_seqs, val_seqs) = (
        seqs[..seqs.len() - 1].to_vec(),
        seqs[seqs.len() - 1..].to_vec(),
    );

    stage(1, &format!("simulated dataset in {}", a.data.display()));
    let marker = a.data.join(".complete");
    if marker.is_file() {
        eprintln!("reusing it ({} exists)", marker.display());
    } else {
        let opts = SynthOptions {
            sequences: a.sequences,
            frames_per_sequence: a.scans,
            seed: a.seed,
            grid: a.grid,
            ..SynthOptions::default()
        };
        let s = generate(&a.data, &opts, true).context("generating the simulated dataset")?;
        eprintln!(
            "{} sequences in {:.0} s ({:.1} scans/s)",
            s.sequences.len(),
            s.seconds,
            s.scans_per_second
        );
        write_atomic(&marker, b"complete\n")?;
    }

    stage(2, &format!("training LMSCNet in {}", a.run.display()));
    let paths = RunPaths::new(&a.run);
    let done = checkpoint::read_meta(&paths.last)
        .map(|m| m.epoch >= a.epochs)
        .unwrap_or(false);
    if done {
        eprintln!("reusing the completed run");
    } else {
        let opts = TrainOptions {
            data: a.data.clone(),
            out: a.run.clone(),
            epochs: a.epochs,
            batch: a.batch,
            crop: Some(a.crop),
            lr: 1e-3,
            lr_decay: 0.98,
            seed: a.seed,
            variant: Variant::Multiscale,
            grid: a.grid,
            release: "v1.1".into(),
            train_sequences: train_seqs.clone(),
            val_sequences: val_seqs.clone(),
            flips: true,
            workers: 2,
            max_train: None,
            max_val: Some(a.val_frames),
            threads: None,
            device: "auto".into(),
            progress: true,
        };
        fit::train(opts, paths.last.exists())?;
    }
    let best = checkpoint::read_meta(&paths.best)?;

    stage(
        3,
        &format!("exporting ONNX graphs to {}", a.models.display()),
    );
    // The weights travel with the graphs so `lmsc-runtime bench` can time libtorch on the same weights.
    std::fs::create_dir_all(&a.models)
        .with_context(|| format!("creating {}", a.models.display()))?;
    let ck = a.models.join("checkpoint.safetensors");
    for (from, to) in [
        (paths.best.clone(), ck.clone()),
        (
            checkpoint::meta_path(&paths.best),
            checkpoint::meta_path(&ck),
        ),
    ] {
        let bytes = std::fs::read(&from).with_context(|| format!("reading {}", from.display()))?;
        write_atomic(&to, &bytes)?;
    }
    // Activation ranges for the runtime's int8 trunk, measured on training frames.
    let (net, meta) = checkpoint::load(&ck, tch::Device::Cpu)
        .with_context(|| format!("loading {}", ck.display()))?;
    let calib_dir = a.data.join("sequences").join(&train_seqs[0]);
    let calibration = calibrate(&net, &calib_dir, 8)?;
    let opts = ExportOptions {
        calibration: Some(calibration),
        ..ExportOptions::default()
    };
    let manifest = export_net(
        &net,
        &Provenance::of_checkpoint(&ck, &meta),
        &a.models,
        &opts,
    )?;
    eprintln!("wrote {} graphs", manifest.graphs.len());

    stage(4, "lmsc-runtime on a validation frame");
    let frame = first_frame(&a.data, &val_seqs[0])?;
    let out = a.run.join("prediction");
    let args = RunArgs {
        models: Some(a.models.clone()),
        scale: Some(Scale::S1_1),
        input: Some(frame.clone()),
        output: Some(out.clone()),
        png: true,
        overwrite: true,
        quiet: true,
        ..RunArgs::default()
    };
    run(&args).context("running the exported 1:1 graph")?;

    stage(5, "sim-to-real check on real SemanticKITTI scans");
    let real = real_check(a)?;

    write_model_card(
        a,
        &manifest,
        &records_of(&paths.log)?,
        best.best_epoch,
        real.as_ref(),
    )?;
    let mut summary = format!(
        "\nDone in {:.1} min. Best epoch {} of {} (validation on sequence {}, {} frames):\n",
        t0.elapsed().as_secs_f64() / 60.0,
        best.best_epoch,
        checkpoint::read_meta(&paths.last)?.epoch,
        val_seqs[0],
        a.val_frames
    );
    let records = records_of(&paths.log)?;
    if let Some(r) = records.iter().find(|r| r.epoch == best.best_epoch) {
        summary += "scale    IoU    mIoU\n";
        for m in &r.val {
            summary += &format!(
                "{:<6} {:>6.2} {:>6.2}\n",
                m.scale,
                100.0 * m.iou,
                100.0 * m.miou
            );
        }
    }
    summary += &format!(
        "model card  {}/MODEL_CARD.md\ndata        {}\nrun         {} (metrics.jsonl, curve.png)\ncheckpoint  {}\ngraphs      {}/lmsc_1_{{1,2,4,8}}.onnx\nprediction  {}\n",
        a.models.display(),
        a.data.display(),
        a.run.display(),
        paths.best.display(),
        a.models.display(),
        out.display()
    );
    println!("{summary}");
    Ok(())
}

/// The first input frame of a sequence's `voxels/` folder.
fn first_frame(root: &Path, seq: &str) -> Result<PathBuf> {
    let dir = root.join("sequences").join(seq).join("voxels");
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

fn records_of(log: &Path) -> Result<Vec<fit::EpochRecord>> {
    let text =
        std::fs::read_to_string(log).with_context(|| format!("reading {}", log.display()))?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// The sim-to-real gap: SSC ground truth built from the real scans by the same label builder as the
/// simulated data (only a few scans, so it is partial), scored with the exported model's weights.
pub struct RealCheck {
    pub source: PathBuf,
    pub frames: usize,
    pub eval: fit::EvalResult,
}

fn default_real() -> Option<PathBuf> {
    let shared = std::env::var_os("LMSC_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared"));
    // `.cargo/config.toml` makes the variable absolute; shown (and written into the model card) relative
    // to the project, as the docs name it.
    let shared = std::env::current_dir()
        .ok()
        .and_then(|d| shared.strip_prefix(d).ok().map(PathBuf::from))
        .unwrap_or(shared);
    let seq = shared.join("data/semantickitti-mini/sequences/00");
    seq.join("poses.txt").is_file().then_some(seq)
}

fn real_check(a: &PipelineArgs) -> Result<Option<RealCheck>> {
    let Some(src) = a.real.clone().or_else(default_real) else {
        eprintln!("no real scans found (pass --real SEQUENCE_DIR); skipping");
        return Ok(None);
    };
    if a.grid != GridDims::SEMANTIC_KITTI {
        eprintln!("the real scans need the 256x256x32 grid; skipping");
        return Ok(None);
    }
    let root = a.data.with_file_name("real-semantickitti");
    let voxels = root.join("sequences/00/voxels");
    if !voxels.join(".complete").is_file() {
        let opts = lmsc_datagen::ssc_labels::SscOptions {
            out_dir: Some(voxels.clone()),
            ..Default::default()
        };
        lmsc_datagen::ssc_labels::build_sequence(&src, &opts, true)
            .with_context(|| format!("building SSC labels for {}", src.display()))?;
        write_atomic(&voxels.join(".complete"), b"complete\n")?;
    }
    let ds =
        crate::data::dataset::Dataset::open(&root, &["00".to_string()], a.grid, "v1.1".parse()?)?;
    let (net, _) = checkpoint::load(
        &a.models.join("checkpoint.safetensors"),
        tch::Device::cuda_if_available(),
    )?;
    let eval = fit::evaluate(&net, &ds, None, 1, true)?;
    eprintln!(
        "{} real frames from {}:\n{}",
        ds.len(),
        src.display(),
        eval.table()
    );
    Ok(Some(RealCheck {
        source: src,
        frames: ds.len(),
        eval,
    }))
}

fn write_model_card(
    a: &PipelineArgs,
    manifest: &crate::export::manifest::Manifest,
    records: &[fit::EpochRecord],
    best_epoch: usize,
    real: Option<&RealCheck>,
) -> Result<()> {
    let best = records.iter().find(|r| r.epoch == best_epoch);
    let train_min: f64 = records
        .iter()
        .map(|r| r.train_seconds + r.val_seconds)
        .sum::<f64>()
        / 60.0;
    let mut s = String::from("# Model card: the default LMSC model\n\n");
    s += "LMSCNet (multiscale, 4 heads) trained by `cargo run -p trainer` on the project's **simulated** data.\n";
    s += "It exists so the whole pipeline runs out of the box; it is **not trained on real SemanticKITTI** and its\n";
    s += "numbers are not comparable with the paper's.\n\n## Graphs\n\n| file | scale | params | GFLOPs |\n|---|---|---|---|\n";
    for g in &manifest.graphs {
        s += &format!(
            "| `{}` | {} | {} | {:.2} |\n",
            g.file.display(),
            g.scale,
            g.params.unwrap_or(0),
            g.gflops.unwrap_or(0.0)
        );
    }
    s += &format!(
        "\nInput `occupancy` uint8 [N, {0}]; outputs `logits` float32 and `labels` uint8 at each scale (see README).\n\n## Data\n\n\
         `trainer synth` with seed {1}: {2} sequences of {3} simulated HDL-64E scans (every 5th labelled, as SemanticKITTI);\n\
         sequences 00..{4:02} train, {5:02} validates ({6} frames per validation pass).\n\n## Schedule\n\n\
         {7} epochs, batch {8}, random {9}x{9} x-y crops with flips, Adam lr 1e-3 x 0.98 per epoch, seed {1};\n\
         {10:.0} min of training and validation on this machine. Best epoch by validation 1:1 mIoU: {11}.\n\n\
         ## Validation (simulated sequence {5:02}, full 256x256x32 frames, best epoch)\n\n| scale | IoU % | mIoU % |\n|---|---|---|\n",
        manifest.grid_dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", "),
        a.seed,
        a.sequences,
        a.scans,
        a.sequences.saturating_sub(2),
        a.sequences - 1,
        a.val_frames,
        records.last().map(|r| r.epoch).unwrap_or(0),
        a.batch,
        a.crop,
        train_min,
        best_epoch
    );
    if let Some(r) = best {
        for m in &r.val {
            s += &format!(
                "| {} | {:.2} | {:.2} |\n",
                m.scale,
                100.0 * m.iou,
                100.0 * m.miou
            );
        }
    }
    s += "\n## Sim-to-real gap\n\n";
    match real {
        Some(rc) => {
            s += &format!(
                "The same weights on {} real SemanticKITTI frames of sequence 00 ({}), ground truth built by\n\
                 `trainer ssc-labels` from only the 10 shared scans (the official data aggregates 70 future scans,\n\
                 so this ground truth is partial: more of the scene is invalid and ignored).\n\n| scale | IoU % | mIoU % |\n|---|---|---|\n",
                rc.frames,
                rc.source.display()
            );
            for (scale, _, r) in &rc.eval.per_scale {
                s += &format!(
                    "| {} | {:.2} | {:.2} |\n",
                    scale.name(),
                    100.0 * r.iou_completion,
                    100.0 * r.miou
                );
            }
        }
        None => s += "Not measured (no real scans were available to this run).\n",
    }
    s += "\n## What it is not\n\nNot a SemanticKITTI model: the simulated world has simple shapes, no clutter and its own class\n\
          statistics. For real use, train on SemanticKITTI (`trainer train --data ROOT`) or convert the published\n\
          reference weights with `scripts/convert_reference_checkpoint.py`, then `trainer export`.\n";
    write_atomic(&a.models.join("MODEL_CARD.md"), s.as_bytes())
}
