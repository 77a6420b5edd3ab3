//! The `lmsc-runtime` run mode: complete every frame of an input (one file or a SemanticKITTI tree) and
//! write the predictions, optionally scoring them against the ground truth beside the inputs.
//!
//! Restartable by design: every file is written atomically and a frame whose outputs all exist is skipped,
//! so a killed run is finished by running the same command again (`--overwrite` redoes everything).
//!
//! Non-finite LiDAR points (NaN/inf coordinates) are skipped and counted, never an error: real drivers emit
//! them for missing returns. The count is printed in the summary.

use crate::engine::{Engine, EngineOptions, GraphInfo, Kernels, Manifest, Optimization, Want};
use crate::formats::{npy, pcd, velodyne, voxel};
use crate::fsutil::write_atomic;
use crate::grid::{GridDims, Scale, GRID_ORIGIN, IGNORE_LABEL, VOXEL_SIZE};
use crate::metrics::{Confusion, Report};
use crate::render::{self, PlyFormat, VoxelGeometry};
use crate::{labels, pooling, voxelize};
use anyhow::{anyhow, bail, ensure, Context, Result};
use ndarray::ArrayView3;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A velodyne scan is ~2 MB; anything this large is not one and is refused before it is read.
const MAX_SCAN_BYTES: u64 = 256 << 20;

/// What an input file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum InputKind {
    /// Decide per file: `.npy` is a grid; a `.bin` under `voxels/` or `velodyne/` follows its folder,
    /// otherwise its size decides (exactly X*Y*Z/8 bytes = packed voxels, else a multiple of 16 = scan).
    #[default]
    Auto,
    /// Bit-packed occupancy `.bin` (262,144 bytes for 256x256x32).
    Voxels,
    /// KITTI scan `.bin`: f32 x, y, z, intensity per point; voxelized first (any point occupies its voxel;
    /// NaN/inf points are skipped and counted in the summary).
    Velodyne,
    /// `.npy` uint8 grid [X, Y, Z] or [1, X, Y, Z] of 0/1.
    Npy,
    /// PCL `.pcd` point cloud (ASCII, binary or binary_compressed; x, y, z), voxelized like a scan.
    Pcd,
}

/// Options of the run mode (the default mode of `lmsc-runtime`).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct RunArgs {
    /// One exported graph, e.g. models/lmsc_1_4.onnx.
    #[arg(long, value_name = "FILE", conflicts_with = "models")]
    pub model: Option<PathBuf>,
    /// A models directory (manifest.json + lmsc_*.onnx); choose the scale with --scale.
    #[arg(long, value_name = "DIR")]
    pub models: Option<PathBuf>,
    /// Output scale [default: the model's only scale, or the finest in --models].
    #[arg(long)]
    pub scale: Option<Scale>,
    /// A voxel .bin, a velodyne .bin, a .pcd point cloud, a .npy grid, or a SemanticKITTI-layout directory
    /// (ROOT/sequences/NN/{voxels,velodyne}/*.bin, a single sequence folder, or a folder of files).
    #[arg(long, value_name = "PATH")]
    pub input: Option<PathBuf>,
    /// Where predictions go: DIR/sequences/NN/predictions/ for SemanticKITTI inputs, else DIR/.
    #[arg(long = "out", alias = "output", value_name = "DIR")]
    pub output: Option<PathBuf>,
    /// What the input files hold.
    #[arg(long, value_enum, default_value_t)]
    pub input_kind: InputKind,
    /// SemanticKITTI voxel release of voxel inputs and ground truth (v1.0 files sit one voxel high).
    #[arg(long, default_value = "v1.1")]
    pub release: voxel::Release,
    /// Also write the predicted classes (0..19) as FRAME.npy, uint8 [X, Y, Z].
    #[arg(long)]
    pub npy: bool,
    /// Also write a bird's-eye-view FRAME.png (input beside prediction).
    #[arg(long)]
    pub png: bool,
    /// Also write the predicted voxels as a coloured point cloud FRAME.ply (binary).
    #[arg(long)]
    pub ply: bool,
    /// Write the PLY as ASCII instead of binary.
    #[arg(long, requires = "ply")]
    pub ply_ascii: bool,
    /// SemanticKITTI benchmark layout: 1:1 .label files only, in sequences/NN/predictions/.
    #[arg(long)]
    pub submission: bool,
    /// Score against FRAME.label + FRAME.invalid in each sequence's voxels/ folder (pooled to the scale).
    /// Frames whose outputs already exist are inferred again for scoring but not rewritten.
    #[arg(long)]
    pub eval: bool,
    /// Turn off the observed-voxel rule: by default every voxel the scan hit takes its best non-empty
    /// class (a return is a surface, and the ground truth labels it); this gives the graph's own
    /// arg-max (README, "Observed voxels").
    #[arg(long)]
    pub no_observed: bool,
    /// Recompute frames whose outputs already exist.
    #[arg(long)]
    pub overwrite: bool,
    /// Report a bad frame and go on with the others (exit status is still non-zero).
    #[arg(long)]
    pub keep_going: bool,
    /// ONNX Runtime intra-op threads; 0 = ONNX Runtime's choice, one per physical core [default: 0].
    #[arg(long)]
    pub threads: Option<usize>,
    /// ONNX Runtime graph optimization level.
    #[arg(long, default_value = "all")]
    pub optimization: Optimization,
    /// Which code runs the graph (`native-int8` labels may differ from float where classes are nearly
    /// tied).
    #[arg(long, default_value = "native")]
    pub kernels: Kernels,
    /// Keep optimized graphs here so later runs start faster.
    #[arg(long, value_name = "DIR")]
    pub optimized_cache: Option<PathBuf>,
    /// Skip checking each graph against the sha256 in manifest.json (for a graph edited on purpose).
    #[arg(long)]
    pub no_verify: bool,
    /// Path to libonnxruntime.so [default: ORT_DYLIB_PATH, then .lmsc/ and the LMSC venv].
    #[arg(long, value_name = "FILE")]
    pub ort_library: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Process only shard I of N (0-based) of the input frames, so N machines share a dataset and
    /// write one output tree [default: from JOB_COMPLETION_INDEX + LMSC_SHARDS or
    /// SLURM_ARRAY_TASK_ID/COUNT when set, else all]. The rule is in `lmsc_runtime::shard`.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::shard::Shard>,
}

/// One input frame and where its outputs and ground truth live.
#[derive(Clone, Debug)]
pub struct Frame {
    pub input: PathBuf,
    pub kind: InputKind,
    /// Sequence folder name ("00") when the input follows the SemanticKITTI layout.
    pub sequence: Option<String>,
    pub name: String,
    /// `voxels/` folder of the sequence, where ground truth would be.
    pub truth_dir: Option<PathBuf>,
}

/// What a finished run did.
#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    pub scale: Option<Scale>,
    pub frames: usize,
    pub processed: usize,
    pub skipped: usize,
    pub failed: usize,
    pub non_finite_points: usize,
    /// Engine time per processed frame.
    pub inference: Vec<Duration>,
    /// Read + voxelize + infer + write per processed frame.
    pub per_frame: Vec<Duration>,
    pub wall: Duration,
    pub evaluated: usize,
    pub eval_missing: usize,
    pub report: Option<Report>,
    /// Said once per run: e.g. that the inputs look like v1.0 files read as v1.1.
    pub notice: Option<String>,
    /// How the graph runs, when it is not as asked ([`GraphInfo::notice`](crate::engine::GraphInfo)).
    pub graph_notices: Vec<String>,
}

/// Nearest-rank percentile of durations, in milliseconds.
pub fn percentile_ms(d: &[Duration], p: f64) -> Option<f64> {
    if d.is_empty() {
        return None;
    }
    let mut v: Vec<f64> = d.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil().max(1.0) as usize;
    v.get(rank.min(v.len()) - 1).copied()
}

impl fmt::Display for RunSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let ms = |d: &[Duration], p| {
            percentile_ms(d, p).map_or("-".to_string(), |v| format!("{v:.1} ms"))
        };
        writeln!(
            f,
            "frames: {} ({} processed, {} skipped as complete, {} failed) at scale {}",
            self.frames,
            self.processed,
            self.skipped,
            self.failed,
            self.scale.map_or("-", Scale::name)
        )?;
        writeln!(
            f,
            "latency (inference): p50 {}, p95 {}; per frame incl. I/O: p50 {}, p95 {}",
            ms(&self.inference, 50.0),
            ms(&self.inference, 95.0),
            ms(&self.per_frame, 50.0),
            ms(&self.per_frame, 95.0)
        )?;
        let fps = if self.processed > 0 && self.wall > Duration::ZERO {
            format!("{:.2}", self.processed as f64 / self.wall.as_secs_f64())
        } else {
            "-".to_string()
        };
        write!(
            f,
            "throughput: {fps} FPS over {:.2} s",
            self.wall.as_secs_f64()
        )?;
        if self.non_finite_points > 0 {
            write!(f, "\nskipped {} non-finite points", self.non_finite_points)?;
        }
        if let Some(r) = &self.report {
            write!(
                f,
                "\nevaluation at scale {} over {} frames ({} without ground truth):\n{r}",
                self.scale.map_or("-", Scale::name),
                self.evaluated,
                self.eval_missing
            )?;
        }
        Ok(())
    }
}

/// Runs the whole command: opens the model, finds the frames, processes them and returns the summary.
/// Errors are one-line `anyhow` chains; with `--keep-going` a bad frame is reported and counted instead.
pub fn run(args: &RunArgs) -> Result<RunSummary> {
    let input = args.input.as_deref().context(
        "no --input given: pass a voxel/velodyne .bin, a .pcd cloud, a .npy grid or a SemanticKITTI directory",
    )?;
    let output = args
        .output
        .as_deref()
        .context("no --out given: pass the directory the predictions should go to")?;
    if args.submission {
        ensure!(
            !(args.npy || args.png || args.ply),
            "--submission writes only the .label files the benchmark accepts; drop --npy/--png/--ply or \
             write them in a separate run"
        );
    }
    let shard = crate::shard::Shard::resolve(args.shard)?;
    let mut frames = discover(input, args.input_kind)?;
    frames.retain(|f| shard.owns(f.sequence.as_deref().unwrap_or(""), &f.name));
    if args.submission {
        if let Some(f) = frames.iter().find(|f| f.sequence.is_none()) {
            bail!(
                "--submission needs SemanticKITTI-layout input (ROOT/sequences/NN/voxels/*.bin) to name \
                 sequences, but {} is not inside sequences/NN/",
                f.input.display()
            );
        }
    }
    prepare_output(output)?;

    let (engine, scale) = open_engine(args)?;
    if args.submission {
        ensure!(
            scale == Scale::S1_1,
            "--submission: the benchmark takes 1:1 predictions but the run's scale is {scale}; use --scale 1_1"
        );
    }
    let info = engine.info(scale)?.clone();
    if frames
        .iter()
        .any(|f| matches!(f.kind, InputKind::Velodyne | InputKind::Pcd))
    {
        ensure!(
            info.voxel_size == VOXEL_SIZE && info.grid_origin == GRID_ORIGIN,
            "{} was trained on voxels of {} m from origin {:?}, but the voxelizer uses the SemanticKITTI \
             geometry ({VOXEL_SIZE} m from {GRID_ORIGIN:?}); pass voxel or .npy grids instead",
            info.path.display(),
            info.voxel_size,
            info.grid_origin
        );
    }
    let ctx = RunContext {
        args,
        engine: &engine,
        info: &info,
        scale,
        output,
    };

    let bar = progress_bar(frames.len(), args.quiet);
    let mut summary = RunSummary {
        scale: Some(scale),
        frames: frames.len(),
        graph_notices: info.notice.iter().cloned().collect(),
        ..Default::default()
    };
    let mut confusion = args.eval.then(Confusion::new);
    let started = Instant::now();
    for frame in &frames {
        match process(&ctx, frame, confusion.as_mut()) {
            Ok(Outcome::Skipped) => summary.skipped += 1,
            Ok(Outcome::Done(stats)) => {
                summary.processed += 1;
                summary.inference.push(stats.inference);
                summary.per_frame.push(stats.total);
                summary.non_finite_points += stats.non_finite;
                match stats.evaluated {
                    Some(true) => summary.evaluated += 1,
                    Some(false) => summary.eval_missing += 1,
                    None => {}
                }
            }
            Err(e) => {
                let e = e.context(format!("frame {}", frame.input.display()));
                if !args.keep_going {
                    bar.finish_and_clear();
                    return Err(e);
                }
                summary.failed += 1;
                bar.suspend(|| eprintln!("error: {e:#}"));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    summary.wall = started.elapsed();
    summary.notice = release_notice(&frames, ctx.info.grid, args.release);
    if let Some(c) = confusion {
        if summary.evaluated == 0 && summary.processed > 0 {
            bail!(
                "--eval: no ground truth found for any processed frame (expected FRAME.label and \
                 FRAME.invalid in the sequence's voxels/ folder)"
            );
        }
        if summary.evaluated > 0 {
            summary.report = Some(c.report());
        }
    }
    Ok(summary)
}

/// Checks up to 16 voxel inputs (with the `.invalid` beside each, in a SemanticKITTI tree) for the
/// v1.0 signature.
fn release_notice(frames: &[Frame], grid: GridDims, release: voxel::Release) -> Option<String> {
    if release != voxel::Release::V1_1 {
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

/// [`run`], then prints the summary; a run with failed frames (`--keep-going`) still ends in an error.
pub fn run_command(args: &RunArgs) -> Result<()> {
    let summary = run(args)?;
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

struct RunContext<'a> {
    args: &'a RunArgs,
    engine: &'a Engine,
    info: &'a GraphInfo,
    scale: Scale,
    output: &'a Path,
}

struct FrameStats {
    inference: Duration,
    total: Duration,
    non_finite: usize,
    /// `Some(found)` when evaluating.
    evaluated: Option<bool>,
}

enum Outcome {
    Skipped,
    Done(FrameStats),
}

fn progress_bar(n: usize, quiet: bool) -> indicatif::ProgressBar {
    if quiet || n < 2 {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(n as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{bar:40} {pos}/{len} frames [{elapsed} < {eta}] {per_sec}",
    ) {
        bar.set_style(style);
    }
    bar
}

/// Creates the output directory and proves it is writable before any work is done.
fn prepare_output(output: &Path) -> Result<()> {
    std::fs::create_dir_all(output).with_context(|| {
        format!(
            "cannot create output directory {}: check the path and permissions",
            output.display()
        )
    })?;
    let probe = output.join(".lmsc-write-probe");
    write_atomic(&probe, b"")
        .with_context(|| format!("output directory {} is not writable", output.display()))?;
    std::fs::remove_file(&probe).with_context(|| format!("cannot clean up {}", probe.display()))?;
    Ok(())
}

/// Opens the engine with only the graph this run needs.
fn open_engine(args: &RunArgs) -> Result<(Engine, Scale)> {
    let mut options = EngineOptions {
        ort_library: args.ort_library.clone(),
        threads: args.threads.filter(|&t| t > 0),
        optimization: args.optimization,
        optimized_cache_dir: args.optimized_cache.clone(),
        kernels: args.kernels,
        verify_checksums: !args.no_verify,
        observed: !args.no_observed,
        ..Default::default()
    };
    let (source, scale) = match (&args.model, &args.models) {
        (Some(m), _) => (m.clone(), args.scale),
        (None, Some(dir)) => {
            let scale = match args.scale {
                Some(s) => Some(s),
                None if dir.join(crate::engine::MANIFEST_NAME).is_file() => Manifest::read(dir)?
                    .graphs
                    .iter()
                    .filter_map(|g| g.scale.parse::<Scale>().ok())
                    .min(),
                None => None,
            };
            options.scales = scale.map(|s| vec![s]);
            (dir.clone(), scale)
        }
        (None, None) => {
            bail!("no model given: pass --model FILE.onnx or --models DIR (with --scale)")
        }
    };
    let engine = Engine::open_with(&source, &options)?;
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

/// Output file stem: the frame name, with the scale appended below 1:1 so runs at several scales can share
/// one output directory.
fn output_stem(frame: &Frame, scale: Scale) -> String {
    match scale {
        Scale::S1_1 => frame.name.clone(),
        s => format!("{}_{}", frame.name, s.name()),
    }
}

fn output_dir(root: &Path, frame: &Frame) -> PathBuf {
    match &frame.sequence {
        Some(seq) => root.join("sequences").join(seq).join("predictions"),
        None => root.to_path_buf(),
    }
}

/// The files a frame's run must leave behind, with the exact size when it is known up front.
fn planned_outputs(ctx: &RunContext<'_>, frame: &Frame) -> Vec<(PathBuf, Option<u64>)> {
    let dir = output_dir(ctx.output, frame);
    let stem = output_stem(frame, ctx.scale);
    let mut out = vec![(
        dir.join(format!("{stem}.label")),
        Some(ctx.info.output.len() as u64 * 2),
    )];
    if ctx.args.npy {
        out.push((dir.join(format!("{stem}.npy")), None));
    }
    if ctx.args.png {
        out.push((dir.join(format!("{stem}.png")), None));
    }
    if ctx.args.ply {
        out.push((dir.join(format!("{stem}.ply")), None));
    }
    out
}

fn is_complete(outputs: &[(PathBuf, Option<u64>)]) -> bool {
    outputs.iter().all(|(p, size)| match std::fs::metadata(p) {
        Ok(m) => m.is_file() && size.is_none_or(|s| m.len() == s),
        Err(_) => false,
    })
}

fn process(
    ctx: &RunContext<'_>,
    frame: &Frame,
    confusion: Option<&mut Confusion>,
) -> Result<Outcome> {
    let outputs = planned_outputs(ctx, frame);
    if !ctx.args.overwrite && is_complete(&outputs) && confusion.is_none() {
        return Ok(Outcome::Skipped);
    }
    let started = Instant::now();
    let grid = ctx.info.grid;
    let (occupancy, non_finite) = load_occupancy(frame, grid, ctx.args.release)?;
    let occ = ArrayView3::from_shape(grid.shape(), &occupancy).map_err(|e| {
        anyhow!(
            "occupancy of {} does not fit {grid}: {e}",
            frame.input.display()
        )
    })?;

    let t = Instant::now();
    let completion = ctx.engine.complete_one(occ, ctx.scale, Want::LABELS)?;
    let inference = t.elapsed();
    let pred = completion.labels_of(0)?;
    let pred_flat: Vec<u8> = pred.iter().copied().collect();

    let evaluated = match confusion {
        Some(c) => Some(evaluate(ctx, frame, &pred_flat, c)?),
        None => None,
    };
    if ctx.args.overwrite || !is_complete(&outputs) {
        write_outputs(ctx, frame, occ, pred, &pred_flat)?;
    }
    Ok(Outcome::Done(FrameStats {
        inference,
        total: started.elapsed(),
        non_finite,
        evaluated,
    }))
}

fn write_outputs(
    ctx: &RunContext<'_>,
    frame: &Frame,
    occ: ArrayView3<'_, u8>,
    pred: ArrayView3<'_, u8>,
    pred_flat: &[u8],
) -> Result<()> {
    let info = ctx.info;
    let dir = output_dir(ctx.output, frame);
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("cannot create output directory {}", dir.display()))?;
    let stem = output_stem(frame, ctx.scale);
    let out = info.output;
    if ctx.args.npy {
        npy::write_npy(&dir.join(format!("{stem}.npy")), pred_flat, &out.shape())?;
    }
    if ctx.args.png {
        render::write_bev_png(
            &dir.join(format!("{stem}.png")),
            occ,
            pred,
            &info.class_colors,
            &render::Legend {
                class_names: &info.class_names,
                voxel_size: info.voxel_size,
            },
        )?;
    }
    if ctx.args.ply {
        let geometry = VoxelGeometry {
            origin: info.grid_origin,
            voxel_size: info.voxel_size * ctx.scale.factor() as f32,
        };
        let format = if ctx.args.ply_ascii {
            PlyFormat::Ascii
        } else {
            PlyFormat::Binary
        };
        render::write_ply(
            &dir.join(format!("{stem}.ply")),
            pred,
            geometry,
            &info.class_colors,
            format,
        )?;
    }
    let raw: Vec<u16> = pred_flat
        .iter()
        .map(|&c| info.raw_id(c))
        .collect::<Result<_>>()?;
    voxel::write_labels_raw(&dir.join(format!("{stem}.label")), &raw, out)?;
    Ok(())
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
    let invalid = dir.join(format!("{}.invalid", frame.name));
    if !label.is_file() || !invalid.is_file() {
        return Ok(false);
    }
    let grid = ctx.info.grid;
    let mut raw = voxel::read_labels_raw(&label, grid)?;
    ctx.args.release.to_v11(&mut raw);
    let invalid_mask = voxel::read_occupancy(&invalid, grid, ctx.args.release)?;
    let mut truth = labels::remap_slice(&raw);
    for (t, &inv) in truth.iter_mut().zip(&invalid_mask) {
        if inv != 0 {
            *t = IGNORE_LABEL;
        }
    }
    let truth = pooling::pool_labels(&truth, grid, ctx.scale)
        .with_context(|| format!("pooling {} to scale {}", label.display(), ctx.scale))?;
    confusion
        .add(pred, &truth, None)
        .with_context(|| format!("scoring against {}", label.display()))?;
    Ok(true)
}

/// Reads or voxelizes a frame into a 0/1 grid (file layout, v1.1); returns it and the non-finite point count.
fn load_occupancy(
    frame: &Frame,
    grid: GridDims,
    release: voxel::Release,
) -> Result<(Vec<u8>, usize)> {
    match frame.kind {
        InputKind::Voxels | InputKind::Auto => {
            Ok((voxel::read_occupancy(&frame.input, grid, release)?, 0))
        }
        InputKind::Velodyne => {
            let len = std::fs::metadata(&frame.input)
                .with_context(|| format!("cannot open {}", frame.input.display()))?
                .len();
            ensure!(
                len <= MAX_SCAN_BYTES,
                "{}: {len} bytes is far more than a LiDAR scan ({} MiB at most); is this the right file?",
                frame.input.display(),
                MAX_SCAN_BYTES >> 20
            );
            let points = velodyne::read_scan(&frame.input)?;
            let v = voxelize::voxelize(&points, None, grid)
                .with_context(|| format!("voxelizing {}", frame.input.display()))?;
            Ok((v.grid, v.stats.dropped_non_finite))
        }
        InputKind::Pcd => {
            let points = pcd::read_pcd(&frame.input)?;
            let v = voxelize::voxelize(&points, None, grid)
                .with_context(|| format!("voxelizing {}", frame.input.display()))?;
            Ok((v.grid, v.stats.dropped_non_finite))
        }
        InputKind::Npy => {
            let a = npy::read_npy::<u8>(&frame.input)?;
            let shape = a.shape().to_vec();
            let ok = shape == grid.shape() || shape == [1, grid.x, grid.y, grid.z];
            ensure!(
                ok,
                "{}: grid of shape {shape:?}, expected [{}, {}, {}] (or with a leading 1) uint8 0/1",
                frame.input.display(),
                grid.x,
                grid.y,
                grid.z
            );
            let flat: Vec<u8> = a.iter().copied().collect();
            if let Some(v) = flat.iter().find(|&&v| v > 1) {
                bail!(
                    "{}: occupancy must be 0 or 1, found {v}",
                    frame.input.display()
                );
            }
            Ok((flat, 0))
        }
    }
}

/// One input file (voxel `.bin`, velodyne `.bin` or `.npy`, told apart as for `--input`) as a 0/1 grid
/// in file layout.
pub fn load_input_grid(path: &Path, grid: GridDims) -> Result<Vec<u8>> {
    load_frame_grid(&single_file(path, InputKind::Auto)?, grid)
}

/// One [`discover`]ed frame as a 0/1 grid in file layout (v1.1).
pub fn load_frame_grid(frame: &Frame, grid: GridDims) -> Result<Vec<u8>> {
    Ok(load_occupancy(frame, grid, voxel::Release::default())?.0)
}

/// Finds the frames of an input path (see [`RunArgs::input`]), sorted by sequence then name.
pub fn discover(input: &Path, kind: InputKind) -> Result<Vec<Frame>> {
    let meta = std::fs::metadata(input).with_context(|| {
        format!(
            "cannot open input {}: no such file or directory",
            input.display()
        )
    })?;
    let mut frames = if meta.is_file() {
        vec![single_file(input, kind)?]
    } else if input.join("sequences").is_dir() {
        let mut seqs = list_dir(&input.join("sequences"))?;
        seqs.retain(|p| p.is_dir());
        let mut frames = Vec::new();
        for seq in seqs {
            frames.extend(sequence_frames(&seq, kind)?);
        }
        frames
    } else if input.join("voxels").is_dir() || input.join("velodyne").is_dir() {
        sequence_frames(input, kind)?
    } else {
        folder_frames(input, kind, sequence_of(input))?
    };
    ensure!(
        !frames.is_empty(),
        "{} holds no input frames (expected sequences/NN/voxels/*.bin, sequences/NN/velodyne/*.bin, or \
         .bin/.npy files)",
        input.display()
    );
    frames.sort_by(|a, b| (&a.sequence, &a.name).cmp(&(&b.sequence, &b.name)));
    Ok(frames)
}

/// The sequence name of a `…/sequences/NN/{voxels,velodyne}` folder.
fn sequence_of(folder: &Path) -> Option<(String, PathBuf)> {
    let seq_dir = folder.parent()?;
    let in_sequences = seq_dir.parent()?.file_name()? == "sequences";
    let sub = folder.file_name()?;
    (in_sequences && (sub == "voxels" || sub == "velodyne")).then(|| {
        (
            seq_dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            seq_dir.join("voxels"),
        )
    })
}

fn sequence_frames(seq_dir: &Path, kind: InputKind) -> Result<Vec<Frame>> {
    let voxels = seq_dir.join("voxels");
    let velodyne = seq_dir.join("velodyne");
    let has_bins = |d: &Path| {
        list_dir(d)
            .map(|l| l.iter().any(|p| p.extension().is_some_and(|e| e == "bin")))
            .unwrap_or(false)
    };
    let folder = match kind {
        InputKind::Velodyne => velodyne,
        InputKind::Voxels | InputKind::Npy | InputKind::Pcd => voxels,
        InputKind::Auto if has_bins(&voxels) => voxels,
        InputKind::Auto => velodyne,
    };
    if !folder.is_dir() {
        return Ok(Vec::new());
    }
    let name = seq_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let in_sequences = seq_dir
        .parent()
        .and_then(Path::file_name)
        .is_some_and(|n| n == "sequences");
    let seq = in_sequences.then(|| (name, seq_dir.join("voxels")));
    folder_frames(&folder, kind, seq)
}

fn folder_frames(
    folder: &Path,
    kind: InputKind,
    seq: Option<(String, PathBuf)>,
) -> Result<Vec<Frame>> {
    let folder_kind = match (kind, folder.file_name().and_then(|n| n.to_str())) {
        (InputKind::Auto, Some("voxels")) => InputKind::Voxels,
        (InputKind::Auto, Some("velodyne")) => InputKind::Velodyne,
        (k, _) => k,
    };
    let mut frames = Vec::new();
    for p in list_dir(folder)? {
        let Some(ext) = p.extension().and_then(|e| e.to_str()) else {
            continue;
        };
        let wanted = match folder_kind {
            InputKind::Npy => ext == "npy",
            InputKind::Pcd => ext == "pcd",
            InputKind::Voxels | InputKind::Velodyne => ext == "bin",
            InputKind::Auto => ext == "bin" || ext == "npy" || ext == "pcd",
        };
        if !wanted || !p.is_file() {
            continue;
        }
        let kind = match folder_kind {
            InputKind::Auto => auto_kind(&p)?,
            k => k,
        };
        frames.push(Frame {
            name: stem(&p),
            input: p,
            kind,
            sequence: seq.as_ref().map(|s| s.0.clone()),
            truth_dir: Some(
                seq.as_ref()
                    .map_or_else(|| folder.to_path_buf(), |s| s.1.clone()),
            ),
        });
    }
    Ok(frames)
}

fn single_file(path: &Path, kind: InputKind) -> Result<Frame> {
    let folder = path.parent().unwrap_or(Path::new("."));
    let seq = sequence_of(folder);
    let folder_kind = match folder.file_name().and_then(|n| n.to_str()) {
        Some("voxels") => Some(InputKind::Voxels),
        Some("velodyne") => Some(InputKind::Velodyne),
        _ => None,
    };
    let kind = match kind {
        InputKind::Auto if path.extension().is_some_and(|e| e == "npy") => InputKind::Npy,
        InputKind::Auto if path.extension().is_some_and(|e| e == "pcd") => InputKind::Pcd,
        InputKind::Auto => match folder_kind {
            Some(k) => k,
            None => auto_kind(path)?,
        },
        k => k,
    };
    let truth_dir = match &seq {
        Some((_, voxels)) => Some(voxels.clone()),
        None => Some(folder.to_path_buf()),
    };
    Ok(Frame {
        input: path.to_path_buf(),
        kind,
        sequence: seq.map(|s| s.0),
        name: stem(path),
        truth_dir,
    })
}

/// Tells a voxel `.bin` from a scan by size alone (used outside voxels/ and velodyne/ folders). The grid
/// size is not known yet here, so the SemanticKITTI packed size is what identifies voxels.
fn auto_kind(path: &Path) -> Result<InputKind> {
    if path.extension().is_some_and(|e| e == "npy") {
        return Ok(InputKind::Npy);
    }
    if path.extension().is_some_and(|e| e == "pcd") {
        return Ok(InputKind::Pcd);
    }
    let len = std::fs::metadata(path)
        .with_context(|| format!("cannot open {}", path.display()))?
        .len();
    let packed = (GridDims::SEMANTIC_KITTI.len() / 8) as u64;
    if len == packed {
        Ok(InputKind::Voxels)
    } else if len % velodyne::POINT_BYTES as u64 == 0 && len > 0 {
        Ok(InputKind::Velodyne)
    } else {
        bail!(
            "{}: {len} bytes is neither a packed voxel grid ({packed} bytes) nor a velodyne scan (a multiple \
             of {} bytes); pass --input-kind to say which it is",
            path.display(),
            velodyne::POINT_BYTES
        )
    }
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Directory entries, sorted, without hidden files (temporary files of interrupted writes start with '.').
fn list_dir(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            !p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .collect();
    v.sort();
    Ok(v)
}
