//! The `lmsc-runtime` run mode: complete every frame of an input (one file, a SemanticKITTI tree, or
//! the clouds of a recorded bag, [`crate::bag`]) and write the predictions, optionally scoring them
//! against the ground truth beside the inputs.
//!
//! Restartable by design: every file is written atomically and a frame whose outputs all exist is skipped,
//! so a killed run is finished by running the same command again (`--overwrite` redoes everything).
//! Non-finite LiDAR points are skipped and counted ([`lmsc_runtime::input`]); the summary prints the count.

mod job;
mod outputs;
mod summary;

pub use outputs::{Extras, PlyFormat};
pub use summary::RunSummary;
use summary::Tally;

use crate::progress;
use anyhow::{bail, ensure, Context, Result};
use job::Job;
use lmsc_runtime::embed::check_point_input;
use lmsc_runtime::engine::{Engine, EngineOptions, GraphInfo, Manifest, Want, MANIFEST_NAME};
use lmsc_runtime::eval::load_ground_truth;
use lmsc_runtime::formats::pointcloud2::voxelize_cloud;
use lmsc_runtime::formats::voxel::{self, Release};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::input::{load_occupancy, Frame, InputKind};
use lmsc_runtime::metrics::Confusion;
use lmsc_runtime::shard::Shard;
use ndarray::ArrayView3;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Where the graphs come from.
#[derive(Clone, Debug)]
pub enum ModelSource {
    /// One exported graph, e.g. `models/lmsc_1_4.onnx`.
    Graph(PathBuf),
    /// A models directory (`manifest.json` + `lmsc_*.onnx`).
    Directory(PathBuf),
}

/// A run, as the command line (or a program such as the trainer) asks for it. `RunConfig::new` gives
/// the command line's defaults.
#[derive(Clone, Debug)]
pub struct RunConfig {
    pub model: ModelSource,
    /// Output scale; `None`: the graph's only scale, or the finest a models directory offers.
    pub scale: Option<Scale>,
    pub input: PathBuf,
    pub input_kind: InputKind,
    /// The PointCloud2 topic of a bag input; `None`: the bag's only one.
    pub topic: Option<String>,
    /// Predictions go to `output/sequences/NN/predictions/` for SemanticKITTI inputs, else `output/`.
    pub output: PathBuf,
    /// Release of voxel inputs and ground truth.
    pub release: Release,
    /// Files written beside each `.label`.
    pub extras: Extras,
    /// SemanticKITTI benchmark layout: 1:1 `.label` files only, inside `sequences/NN/predictions/`.
    pub submission: bool,
    /// Score against the ground truth beside the inputs.
    pub eval: bool,
    /// Recompute frames whose outputs already exist.
    pub overwrite: bool,
    /// Report a bad frame and go on with the others.
    pub keep_going: bool,
    /// How the engine runs the graph; `scales` is set by the run to the one it needs.
    pub engine: EngineOptions,
    pub progress: bool,
    /// Only this shard's frames; `None`: from the scheduler's variables ([`Shard::resolve`]).
    pub shard: Option<Shard>,
    /// Average each frame with its left-right mirror ([`lmsc_runtime::engine::Engine::complete_flip_averaged`]):
    /// two passes per frame, for offline runs.
    pub tta: bool,
}

impl RunConfig {
    /// The command line's defaults for `model`, `input` and `output`.
    pub fn new(model: ModelSource, input: impl Into<PathBuf>, output: impl Into<PathBuf>) -> Self {
        RunConfig {
            model,
            scale: None,
            input: input.into(),
            input_kind: InputKind::Auto,
            topic: None,
            output: output.into(),
            release: Release::V1_1,
            extras: Extras::default(),
            submission: false,
            eval: false,
            overwrite: false,
            keep_going: false,
            engine: EngineOptions::default(),
            progress: true,
            shard: None,
            tta: false,
        }
    }
}

/// Runs the whole job: opens the model, finds the frames, processes them and returns the summary.
/// With `keep_going` a bad frame is reported and counted instead of ending the run.
pub fn run(cfg: &RunConfig) -> Result<RunSummary> {
    cfg.extras.check()?;
    if cfg.submission {
        ensure!(
            cfg.extras.is_empty(),
            "--submission writes only the .label files the benchmark accepts; drop --npy/--png/--ply/\
             --occupancy/--octomap or write them in a separate run"
        );
    }
    let shard = Shard::resolve(cfg.shard)?;
    let job = Job::plan(cfg, shard)?;
    let frames = job.frames();
    if cfg.submission {
        if let Some(f) = frames.iter().find(|f| f.sequence.is_none()) {
            bail!(
                "--submission needs SemanticKITTI-layout input (ROOT/sequences/NN/voxels/*.bin) to name \
                 sequences, but {} is not inside sequences/NN/",
                f.input.display()
            );
        }
    }
    outputs::prepare(&cfg.output)?;

    let (engine, scale) = open_engine(cfg)?;
    if cfg.submission {
        ensure!(
            scale == Scale::S1_1,
            "--submission: the benchmark takes 1:1 predictions but the run's scale is {scale}; use --scale 1_1"
        );
    }
    let info = engine.info(scale)?.clone();
    if job.has_points() {
        check_point_input(&engine, scale)?;
    }
    if let Job::Bag(bag, _) = &job {
        outputs::write_times(&cfg.output, bag, cfg.overwrite)?;
    }
    let ctx = RunContext {
        cfg,
        engine: &engine,
        info: &info,
        scale,
    };

    let mut tally = Tally {
        summary: RunSummary {
            scale: Some(scale),
            frames: frames.len(),
            graph_notices: info.notice.iter().cloned().collect(),
            tta: cfg.tta,
            ..Default::default()
        },
        bar: progress::frames(frames.len(), !cfg.progress),
        keep_going: cfg.keep_going,
    };
    let mut confusion = cfg.eval.then(Confusion::new);
    let started = Instant::now();
    let grid = info.grid;
    match &job {
        Job::Files(frames) => {
            for frame in frames {
                let load = || Ok(load_occupancy(frame, grid, cfg.release)?);
                let outcome = process(&ctx, frame, load, confusion.as_mut());
                tally.record(|| format!("frame {}", frame.input.display()), outcome)?;
            }
        }
        Job::Bag(bag, frames) => {
            // Finished frames are skipped before the bag is read again, so a complete rerun reads
            // nothing but the first pass.
            let mut todo = Vec::new();
            for (i, frame) in frames {
                if confusion.is_none() && is_done(&ctx, frame) {
                    tally.record(String::new, Ok(Outcome::Skipped))?;
                } else {
                    todo.push(*i);
                }
            }
            let mut pending = frames.iter().filter(|(i, _)| todo.binary_search(i).is_ok());
            bag.clouds(&todo, |i, cloud| {
                let Some((_, frame)) = pending.next().filter(|(j, _)| *j == i) else {
                    bail!("{}: cloud {i} came out of order", bag.path().display());
                };
                let load = || {
                    let v = voxelize_cloud(cloud?, None, grid)?;
                    Ok((v.grid, v.stats.dropped_non_finite))
                };
                let outcome = process(&ctx, frame, load, confusion.as_mut());
                let what = || {
                    format!(
                        "frame {} of {} (cloud {i} on {})",
                        frame.name,
                        bag.path().display(),
                        bag.topic()
                    )
                };
                tally.record(what, outcome)
            })?;
        }
    }
    let Tally {
        mut summary, bar, ..
    } = tally;
    bar.finish_and_clear();
    summary.wall = started.elapsed();
    if let Job::Files(frames) = &job {
        summary.notice = release_notice(frames, ctx.info.grid, cfg.release);
    }
    if let Some(c) = confusion {
        if summary.evaluated == 0 && summary.processed > 0 {
            let expected = match &job {
                Job::Bag(bag, _) => format!(
                    "FRAME.label and FRAME.invalid in {}, beside the bag",
                    bag.truth_dir().display()
                ),
                Job::Files(_) => {
                    "FRAME.label and FRAME.invalid in the sequence's voxels/ folder".into()
                }
            };
            bail!("--eval: no ground truth found for any processed frame (expected {expected})");
        }
        if summary.evaluated > 0 {
            summary.report = Some(c.report());
        }
    }
    Ok(summary)
}

/// [`run`], then prints the summary; a run with failed frames (`--keep-going`) still ends in an error.
pub fn run_command(cfg: &RunConfig) -> Result<()> {
    let summary = run(cfg)?;
    for n in summary.graph_notices.iter().chain(&summary.notice) {
        eprintln!("{n}");
    }
    println!("{summary}");
    ensure!(
        summary.failed == 0,
        "{} of {} frames failed (see the errors above); fix or remove them and rerun: completed frames are skipped",
        summary.failed,
        summary.frames
    );
    Ok(())
}

/// Checks up to 16 voxel inputs (with the `.invalid` beside each, in a SemanticKITTI tree) for the
/// v1.0 signature.
fn release_notice(frames: &[Frame], grid: GridDims, release: Release) -> Option<String> {
    if release != Release::V1_1 {
        return None;
    }
    let mut sig = voxel::ReleaseSignature::default();
    let voxel_inputs = frames
        .iter()
        .filter(|f| matches!(f.kind, InputKind::Voxels | InputKind::Auto));
    for f in voxel_inputs.take(16) {
        sig.observe_files(&[f.input.clone(), f.input.with_extension("invalid")], grid);
    }
    sig.notice(release, "voxel inputs")
}

struct RunContext<'a> {
    cfg: &'a RunConfig,
    engine: &'a Engine,
    info: &'a GraphInfo,
    scale: Scale,
}

pub(super) struct FrameStats {
    pub(super) inference: Duration,
    pub(super) total: Duration,
    pub(super) non_finite: usize,
    /// `Some(found)` when evaluating.
    pub(super) evaluated: Option<bool>,
}

pub(super) enum Outcome {
    Skipped,
    Done(FrameStats),
}

/// Opens the engine with only the graph this run needs.
fn open_engine(cfg: &RunConfig) -> Result<(Engine, Scale)> {
    let mut options = cfg.engine.clone();
    let (source, scale) = match &cfg.model {
        ModelSource::Graph(m) => (m, cfg.scale),
        ModelSource::Directory(dir) => {
            let scale = match cfg.scale {
                Some(s) => Some(s),
                None if dir.join(MANIFEST_NAME).is_file() => Manifest::read(dir)?
                    .graphs
                    .iter()
                    .filter_map(|g| g.scale.parse::<Scale>().ok())
                    .min(),
                None => None,
            };
            options.scales = scale.map(|s| vec![s]);
            (dir, scale)
        }
    };
    let engine = Engine::open_with(source, &options)?;
    let scale = match scale {
        Some(s) => s,
        None => *engine
            .scales()
            .first()
            .with_context(|| format!("{} holds no usable graph", source.display()))?,
    };
    engine.info(scale)?;
    Ok((engine, scale))
}

/// Whether the frame's outputs all exist (and `--overwrite` is off), so it need not be inferred.
fn is_done(ctx: &RunContext<'_>, frame: &Frame) -> bool {
    !ctx.cfg.overwrite
        && outputs::is_complete(&outputs::planned(ctx.cfg, ctx.info, ctx.scale, frame))
}

/// One frame: skipped when done (and not scored), else `load`ed (the 0/1 grid and its non-finite
/// point count), completed, scored and written.
fn process(
    ctx: &RunContext<'_>,
    frame: &Frame,
    load: impl FnOnce() -> Result<(Vec<u8>, usize)>,
    confusion: Option<&mut Confusion>,
) -> Result<Outcome> {
    let complete = is_done(ctx, frame);
    if complete && confusion.is_none() {
        return Ok(Outcome::Skipped);
    }
    let started = Instant::now();
    let grid = ctx.info.grid;
    let (occupancy, non_finite) = load()?;
    let occ = ArrayView3::from_shape(grid.shape(), &occupancy)
        .with_context(|| format!("occupancy of {} does not fit {grid}", frame.input.display()))?;

    let t = Instant::now();
    let completion = match ctx.cfg.tta {
        true => ctx
            .engine
            .complete_flip_averaged(occ, ctx.scale, Want::LABELS)?,
        false => ctx.engine.complete_one(occ, ctx.scale, Want::LABELS)?,
    };
    let inference = t.elapsed();
    let pred = completion.labels_of(0)?;
    let pred_flat: Vec<u8> = pred.iter().copied().collect();

    let evaluated = match confusion {
        Some(c) => Some(evaluate(ctx, frame, &pred_flat, c)?),
        None => None,
    };
    if !complete {
        outputs::write(ctx.cfg, ctx.info, ctx.scale, frame, occ, pred, &pred_flat)?;
    }
    Ok(Outcome::Done(FrameStats {
        inference,
        total: started.elapsed(),
        non_finite,
        evaluated,
    }))
}

/// Scores one frame if its ground truth exists; returns whether it did.
fn evaluate(
    ctx: &RunContext<'_>,
    frame: &Frame,
    pred: &[u8],
    confusion: &mut Confusion,
) -> Result<bool> {
    let Some(dir) = &frame.truth_dir else {
        return Ok(false);
    };
    let label = dir.join(format!("{}.label", frame.name));
    if !label.is_file() || !dir.join(format!("{}.invalid", frame.name)).is_file() {
        return Ok(false);
    }
    let (truth, invalid) =
        load_ground_truth(dir, &frame.name, ctx.scale, ctx.cfg.release, ctx.info.grid)?;
    confusion
        .add(pred, &truth, Some(&invalid))
        .with_context(|| format!("scoring against {}", label.display()))?;
    Ok(true)
}
