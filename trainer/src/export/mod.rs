//! `trainer export`: one ONNX graph per output scale plus `manifest.json` (what `lmsc-runtime` runs), or
//! the weights as a reference-named PyTorch state dict.
//!
//! Each graph is the early-exit subgraph of the one network definition ([`crate::model::graph`]),
//! lowered op by op in [`onnx`]: `lmsc_1_8.onnx` holds only the encoder, `conv_out_scale_1_8` and
//! its head; `lmsc_1_1.onnx` has no auxiliary heads.

pub mod int8_float;
pub mod manifest;
pub mod metadata;
pub mod onnx;
pub mod proto;
pub mod state_dict;
pub mod zfold;

pub use manifest::{Manifest, ManifestGraph};
pub use onnx::{Calibration, Conv3dLowering, LowerOptions};

use crate::model::Net;
use crate::train::checkpoint::{self, CheckpointMeta};
use anyhow::{bail, ensure, Context, Result};
use clap::{Args, ValueEnum};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::native::NativeSpec;
use protobuf::Message;
use std::path::{Path, PathBuf};
use tch::Device;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, ValueEnum)]
pub enum ExportFormat {
    /// `lmsc_<scale>.onnx` per output scale and `manifest.json`.
    #[default]
    Onnx,
    /// `<checkpoint>.state_dict.safetensors` with the reference LMSCNet key names.
    TorchStateDict,
}

#[derive(Clone, Debug, Default)]
pub struct ExportOptions {
    pub format: ExportFormat,
    pub lower: LowerOptions,
    /// Scales to write; `None` writes every scale the model has.
    pub scales: Option<Vec<Scale>>,
    /// Activation ranges written into the graphs for an int8 runtime trunk.
    pub calibration: Option<Calibration>,
}

#[derive(Args, Debug, Clone)]
pub struct ExportArgs {
    /// Trainer checkpoint (`.safetensors` with its `.json` beside it).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output directory (created if missing).
    #[arg(long, default_value = "models")]
    pub out: PathBuf,
    /// What to write.
    #[arg(long, value_enum, default_value_t = ExportFormat::Onnx)]
    pub format: ExportFormat,
    /// How the heads' Conv3d layers are written: 2D convolutions over z-folded volumes (faster in ONNX
    /// Runtime on CPU) or ONNX Conv3d.
    #[arg(long, value_enum, default_value_t = Conv3dLowering::default())]
    pub conv3d: Conv3dLowering,
    /// Only these scales, comma-separated (e.g. 1_1,1_8); default: all the model has.
    #[arg(long, value_delimiter = ',', value_parser = lmsc_cli::choice::choice::<Scale>())]
    pub scales: Option<Vec<Scale>>,
    /// As-conv2d only: z slices per 2D convolution (a divisor of every head height); default per layer.
    #[arg(long, hide = true)]
    pub z_group: Option<usize>,
    /// Frames to measure activation ranges on (any input `lmsc-runtime --input` takes: a dataset root,
    /// a sequence, a folder of voxel .bin files). The ranges go into the graphs so the runtime can run
    /// its ONNX part in int8 (`lmsc-runtime --kernels native-int8`); without them only float runs.
    #[arg(long, value_name = "PATH")]
    pub calibrate: Option<PathBuf>,
    /// At most this many calibration frames, spread evenly over what `--calibrate` holds.
    #[arg(long, default_value_t = 8)]
    pub calibrate_frames: usize,
}

/// Where exported weights came from; recorded in the graphs' `lmsc.training_run` and the manifest.
#[derive(Clone, Debug, Default)]
pub struct Provenance {
    pub checkpoint: Option<PathBuf>,
    pub training_run: serde_json::Value,
}

impl Provenance {
    /// The checkpoint's run description plus its epoch, best validation mIoU and path.
    pub fn of_checkpoint(path: &Path, meta: &CheckpointMeta) -> Provenance {
        let abs = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        let mut run = match &meta.run {
            serde_json::Value::Object(m) => m.clone(),
            serde_json::Value::Null => serde_json::Map::new(),
            other => {
                let mut m = serde_json::Map::new();
                m.insert("run".into(), other.clone());
                m
            }
        };
        run.insert("epoch".into(), meta.epoch.into());
        run.insert("best_miou".into(), meta.best_miou.into());
        run.insert("best_epoch".into(), meta.best_epoch.into());
        run.insert("checkpoint".into(), abs.display().to_string().into());
        Provenance {
            checkpoint: Some(abs),
            training_run: serde_json::Value::Object(run),
        }
    }
}

/// The graph file name for a scale.
pub fn graph_file_name(scale: Scale) -> String {
    format!("lmsc_{}.onnx", scale.name())
}

/// Exports a checkpoint's ONNX graphs and manifest into `out_dir`.
pub fn export_checkpoint(ckpt: &Path, out_dir: &Path, opts: &ExportOptions) -> Result<Manifest> {
    ensure!(
        opts.format == ExportFormat::Onnx,
        "export_checkpoint writes ONNX; use export_state_dict for the torch state dict"
    );
    let (net, meta) = checkpoint::load(ckpt, Device::Cpu)
        .with_context(|| format!("loading checkpoint {}", ckpt.display()))?;
    export_net(&net, &Provenance::of_checkpoint(ckpt, &meta), out_dir, opts)
}

/// The ONNX bytes of one scale's graph, with its metadata, and the native spec they carry.
fn graph_bytes(
    net: &Net,
    scale: Scale,
    lower: &LowerOptions,
    calibration: Option<&Calibration>,
    int8_float: Option<&[String]>,
    training_run: &serde_json::Value,
) -> Result<(Vec<u8>, Option<NativeSpec>)> {
    let (graph, mut native) = onnx::lower_with_native(net, scale, lower, calibration)
        .with_context(|| format!("lowering the {scale} graph"))?;
    let mut meta = metadata::metadata(&net.config, scale, training_run)?;
    if let Some(native) = native.as_mut() {
        native.int8_float = int8_float.map(<[String]>::to_vec);
        meta.push((
            lmsc_runtime::native::METADATA_KEY.to_string(),
            serde_json::to_string(&native)?,
        ));
    }
    let model = proto::model(graph, &meta, env!("CARGO_PKG_VERSION"));
    let bytes = model
        .write_to_bytes()
        .with_context(|| format!("serializing the {scale} graph"))?;
    Ok((bytes, native))
}

/// The graph's int8 float layers, measured on the calibration grids (see [`int8_float`]); `None` where
/// this CPU cannot run the int8 trunk, so nothing could be measured.
fn choose_int8_float(
    net: &Net,
    scale: Scale,
    bytes: &[u8],
    file: &str,
    spec: &NativeSpec,
    calibration: &Calibration,
    out_dir: &Path,
) -> Result<Option<int8_float::FloatChoice>> {
    if lmsc_runtime::native::simd::Isa::detect().is_portable() {
        eprintln!(
            "warning: {file}: this CPU has no AVX2+FMA, so the int8 trunk cannot run here to measure which \
             layers it must keep in float; the graph records no choice (the runtime then keeps its \
             default list). Export on an AVX2 machine to measure it."
        );
        return Ok(None);
    }
    let dir = tempfile::tempdir_in(out_dir)
        .with_context(|| format!("creating a scratch directory in {}", out_dir.display()))?;
    let path = dir.path().join(file);
    std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    let macs = net.graph.macs_by_layer(scale, net.config.grid.shape())?;
    let candidates: Vec<(String, u64)> = lmsc_runtime::native::quantize::layers(&spec.ranges)
        .into_iter()
        .map(|l| {
            let m = macs.iter().find(|(n, _)| *n == l).map_or(0, |(_, m)| *m);
            (l, m)
        })
        .collect();
    eprintln!(
        "{file}: measuring which of {} layers int8 keeps in float, on {} calibration frames",
        candidates.len(),
        calibration.frames
    );
    let choice = int8_float::choose(
        &path,
        &candidates,
        calibration.grids.view(),
        int8_float::TARGET,
    )
    .with_context(|| format!("choosing the int8 float layers of {file}"))?;
    let total: u64 = candidates.iter().map(|(_, m)| m).sum();
    let kept: u64 = candidates
        .iter()
        .filter(|(l, _)| choice.layers.contains(l))
        .map(|(_, m)| m)
        .sum();
    eprintln!(
        "{file}: int8 keeps [{}] in float ({:.0}% of the calibrated layers' multiply-adds): {:.3}% of \
         labels equal to float (all int8: {:.3}%; {} trials)",
        choice.layers.join(", "),
        100.0 * kept as f64 / total.max(1) as f64,
        100.0 * choice.agreement,
        100.0 * choice.all_int8,
        choice.trials
    );
    Ok(Some(choice))
}

/// Writes `lmsc_<scale>.onnx` for each scale and then `manifest.json` (last, so a manifest only ever
/// lists complete graphs). Files are written atomically.
pub fn export_net(
    net: &Net,
    source: &Provenance,
    out_dir: &Path,
    opts: &ExportOptions,
) -> Result<Manifest> {
    let available = net.graph.scales();
    let mut scales = match &opts.scales {
        Some(s) => {
            for scale in s {
                ensure!(
                    available.contains(scale),
                    "{} has no {scale} output (it has {}); pick from those",
                    net.config.variant.name(),
                    available
                        .iter()
                        .map(|s| s.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            s.clone()
        }
        None => available,
    };
    ensure!(!scales.is_empty(), "no scales to export");
    scales.sort_by_key(|s| std::cmp::Reverse(s.factor()));
    scales.dedup();
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("creating the output directory {}", out_dir.display()))?;

    let grid = net.config.grid;
    let mut graphs = Vec::new();
    for &scale in &scales {
        let cal = opts.calibration.as_ref();
        let file = graph_file_name(scale);
        let (mut bytes, spec) =
            graph_bytes(net, scale, &opts.lower, cal, None, &source.training_run)?;
        if let (Some(cal), Some(spec)) = (cal, spec.filter(|s| !s.ranges.is_empty())) {
            if let Some(choice) = choose_int8_float(net, scale, &bytes, &file, &spec, cal, out_dir)?
            {
                bytes = graph_bytes(
                    net,
                    scale,
                    &opts.lower,
                    Some(cal),
                    Some(&choice.layers),
                    &source.training_run,
                )?
                .0;
            }
        }
        write_atomic(&out_dir.join(&file), &bytes)?;
        let params = net.trainable_params(&[scale])?;
        let gflops = 2.0 * net.graph.macs(scale, grid.shape())? as f64 / 1e9;
        graphs.push(ManifestGraph {
            scale: scale.name().to_string(),
            file: file.into(),
            params: Some(params as u64),
            gflops: Some((gflops * 100.0).round() / 100.0),
            sha256: Some(manifest::sha256_hex(&bytes)),
        });
    }
    let manifest = Manifest {
        format: manifest::MANIFEST_FORMAT,
        model: net.config.variant.name().to_string(),
        grid_dims: grid.shape(),
        num_classes: net.config.num_classes,
        graphs,
        // A checkpoint kept inside the models directory is recorded relative to it, so the directory
        // can be moved or committed as a whole.
        checkpoint: source.checkpoint.as_ref().map(|p| {
            let dir = std::fs::canonicalize(out_dir).unwrap_or_else(|_| out_dir.to_path_buf());
            p.strip_prefix(&dir).unwrap_or(p).to_path_buf()
        }),
        conv3d: Some(opts.lower.conv3d.name().to_string()),
    };
    manifest.write(out_dir)?;
    Ok(manifest)
}

/// Measures activation ranges of `net` on up to `max_frames` frames found under `path`, spread evenly.
pub fn calibrate(net: &Net, path: &Path, max_frames: usize) -> Result<Calibration> {
    let frames = lmsc_runtime::input::discover(path, lmsc_runtime::input::InputKind::Auto)
        .with_context(|| format!("finding calibration frames in {}", path.display()))?;
    let n = frames.len().min(max_frames.max(1));
    let grid = net.config.grid;
    let mut flat = Vec::with_capacity(n * grid.len());
    for k in 0..n {
        let frame = &frames[k * frames.len() / n];
        flat.extend(
            lmsc_runtime::input::load_frame_grid(frame, grid)
                .with_context(|| format!("calibration frame {}", frame.input.display()))?,
        );
    }
    let grids = tch::Tensor::from_slice(&flat)
        .view([n as i64, grid.x as i64, grid.y as i64, grid.z as i64])
        .to_device(net.device());
    Calibration::measure(net, &grids, 2)
}

/// Writes a checkpoint's weights as `<out_dir>/<checkpoint stem>.state_dict.safetensors` with reference
/// key names; returns the path.
pub fn export_state_dict(ckpt: &Path, out_dir: &Path) -> Result<PathBuf> {
    let (net, _meta) = checkpoint::load(ckpt, Device::Cpu)
        .with_context(|| format!("loading checkpoint {}", ckpt.display()))?;
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("creating the output directory {}", out_dir.display()))?;
    let stem = ckpt
        .file_stem()
        .with_context(|| format!("{} has no file name", ckpt.display()))?;
    let path = out_dir.join(format!("{}.state_dict.safetensors", stem.to_string_lossy()));
    state_dict::write(&net, &path, 0)?;
    Ok(path)
}

/// `trainer export`.
pub fn run(args: &ExportArgs) -> Result<()> {
    if args.z_group.is_some() && args.conv3d != Conv3dLowering::AsConv2d {
        bail!("--z-group applies to --conv3d as-conv2d only");
    }
    match args.format {
        ExportFormat::TorchStateDict => {
            let path = export_state_dict(&args.checkpoint, &args.out)?;
            println!("wrote {}", path.display());
        }
        ExportFormat::Onnx => {
            let (net, meta) = checkpoint::load(&args.checkpoint, Device::Cpu)
                .with_context(|| format!("loading checkpoint {}", args.checkpoint.display()))?;
            let calibration = args
                .calibrate
                .as_deref()
                .map(|p| calibrate(&net, p, args.calibrate_frames))
                .transpose()?;
            let opts = ExportOptions {
                format: ExportFormat::Onnx,
                lower: LowerOptions {
                    conv3d: args.conv3d,
                    z_group: args.z_group,
                },
                scales: args.scales.clone(),
                calibration,
            };
            let source = Provenance::of_checkpoint(&args.checkpoint, &meta);
            let m = export_net(&net, &source, &args.out, &opts)?;
            if let Some(c) = &opts.calibration {
                println!("activation ranges from {} calibration frames", c.frames);
            }
            println!(
                "{} {}x{}x{} ({} Conv3d) -> {}",
                m.model,
                m.grid_dims[0],
                m.grid_dims[1],
                m.grid_dims[2],
                m.conv3d.as_deref().unwrap_or("?"),
                args.out.display()
            );
            for g in &m.graphs {
                println!(
                    "  {:<14} scale {}  {:>7} params  {:>6.2} GFLOPs  sha256 {}",
                    g.file.display().to_string(),
                    g.scale,
                    g.params.unwrap_or(0),
                    g.gflops.unwrap_or(0.0),
                    g.sha256.as_deref().map_or("-", |h| &h[..16.min(h.len())])
                );
            }
            println!("  {}", manifest::MANIFEST_NAME);
        }
    }
    Ok(())
}
