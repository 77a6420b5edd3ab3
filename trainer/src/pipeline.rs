//! The default job (`cargo run -p trainer` with no arguments): simulated data -> train -> validate ->
//! export -> run the runtime on a validation frame. Each stage is skipped when its output is complete,
//! so an interrupted job picks up where it stopped.

use crate::export::{export_checkpoint, ExportOptions};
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
    eprintln!("\n== [{n}/4] {what}");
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
    let manifest = export_checkpoint(&ck, &a.models, &ExportOptions::default())?;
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

    let mut summary = format!(
        "\nDone in {:.1} min. Best epoch {} of {} (validation on sequence {}, {} frames):\n",
        t0.elapsed().as_secs_f64() / 60.0,
        best.best_epoch,
        best.epoch,
        val_seqs[0],
        a.val_frames
    );
    let records: Vec<fit::EpochRecord> = std::fs::read_to_string(&paths.log)?
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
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
        "data        {}\nrun         {} (metrics.jsonl, curve.png)\ncheckpoint  {}\ngraphs      {}/lmsc_1_{{1,2,4,8}}.onnx\nprediction  {}\n",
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
