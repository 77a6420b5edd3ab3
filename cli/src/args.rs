//! The `lmsc-runtime` command line, parsed in one place: its clap definition ([`Cli`]), and the run
//! mode's flags turned into the typed [`RunConfig`] the rest of the crate (and the trainer) uses. Here
//! rather than in the binary so tests can walk the definition (`Cli::command()`).

use crate::choice::choice;
use crate::run::{Extras, ModelSource, PlyFormat, RunConfig};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use lmsc_runtime::engine::{
    locate_ort_library, EngineOptions, Gate, KernelOverrides, Kernels, Optimization, StageKernels,
    Verify,
};
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::input::InputKind;
use lmsc_runtime::native::head::HeadAlgo;
use lmsc_runtime::nav::octomap::OctomapOptions;
use lmsc_runtime::nav::{
    OccupancyOptions, DEFAULT_GROUND_CLASSES, DEFAULT_OBSTACLE_CLASSES, KITTI_GROUND_Z,
};
use lmsc_runtime::shard::Shard;
use std::path::PathBuf;

/// `--version`'s text: this version and the ONNX Runtime library a run loads, found and checked as
/// opening an engine does (printing it loads nothing).
fn long_version() -> &'static str {
    static TEXT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    TEXT.get_or_init(|| {
        let ort = match locate_ort_library(None) {
            Ok((p, source)) => format!("{} (from {})", p.display(), source.describe()),
            Err(e) => format!("none usable: {e}"),
        };
        format!("{}\nonnxruntime: {ort}", env!("CARGO_PKG_VERSION"))
    })
}

#[derive(Parser, Debug)]
#[command(
    name = "lmsc-runtime",
    version,
    long_version = long_version(),
    about = "LMSCNet semantic scene completion runtime",
    long_about = "LMSCNet semantic scene completion runtime.\n\nWithout a subcommand it completes frames: \
                  lmsc-runtime --model models/lmsc_1_4.onnx --input PATH --out DIR",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// The default mode: complete frames (see `lmsc_cli::run`).
    #[command(flatten)]
    pub run: RunArgs,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Turn a LiDAR scan (KITTI velodyne .bin) into a bit-packed SemanticKITTI input grid.
    Voxelize(crate::voxelize::VoxelizeArgs),
    /// Score predictions against SemanticKITTI ground truth, like evaluate_completion.py.
    Eval(crate::eval::EvalArgs),
    /// Print per-scale latency, FPS and peak memory of the ONNX graphs (and libtorch, when available).
    Bench(crate::bench::BenchArgs),
    /// Print a shell completion script (e.g. `lmsc-runtime completions bash > /etc/bash_completion.d/lmsc-runtime`).
    #[command(hide = true)]
    Completions(CompletionsArgs),
    /// Print the man page (roff), e.g. `lmsc-runtime man > lmsc-runtime.1`.
    #[command(hide = true)]
    Man,
}

/// Options of the hidden `completions` subcommand (both binaries have it).
#[derive(clap::Args, Debug)]
pub struct CompletionsArgs {
    /// The shell to write completions for.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

/// Writes `cmd`'s completion script for `shell`, generated from its clap definition.
pub fn write_completions(
    mut cmd: clap::Command,
    shell: clap_complete::Shell,
    out: &mut impl std::io::Write,
) {
    let name = cmd.get_name().to_string();
    clap_complete::generate(shell, &mut cmd, name, out);
}

/// Writes `cmd`'s man page (roff, section 1), then one page per visible subcommand.
pub fn write_man(cmd: clap::Command, out: &mut impl std::io::Write) -> Result<()> {
    use anyhow::Context;
    clap_mangen::Man::new(cmd.clone())
        .render(out)
        .context("writing the man page")?;
    for sub in cmd.get_subcommands().filter(|s| !s.is_hide_set()) {
        let page = sub
            .clone()
            .name(format!("{}-{}", cmd.get_name(), sub.get_name()));
        clap_mangen::Man::new(page)
            .render(out)
            .context("writing the man page")?;
    }
    Ok(())
}

/// Options of the run mode (the default mode of `lmsc-runtime`).
#[derive(clap::Args, Clone, Debug)]
pub struct RunArgs {
    /// One exported graph, e.g. models/lmsc_1_4.onnx.
    #[arg(long, value_name = "FILE", conflicts_with = "models")]
    pub model: Option<PathBuf>,
    /// A models directory (manifest.json + lmsc_*.onnx); choose the scale with --scale.
    #[arg(long, value_name = "DIR")]
    pub models: Option<PathBuf>,
    /// Output scale [default: the model's only scale, or the finest in --models].
    #[arg(long, value_parser = choice::<Scale>())]
    pub scale: Option<Scale>,
    /// A voxel .bin, a velodyne .bin, a .pcd point cloud, a .npy grid, a SemanticKITTI-layout directory
    /// (ROOT/sequences/NN/{voxels,velodyne}/*.bin, a single sequence folder, or a folder of files), or a
    /// recorded bag: ROS 1 FILE.bag or ROS 2 FILE.mcap, one frame per sensor_msgs/PointCloud2 message in
    /// bag order, written as DIR/sequences/FILE/predictions/NNNNNN.label beside a times.txt of the
    /// header stamps (--eval looks for ground truth in sequences/FILE/voxels/ beside the bag).
    #[arg(long, value_name = "PATH")]
    pub input: Option<PathBuf>,
    /// The PointCloud2 topic of a bag input [default: the bag's only PointCloud2 topic].
    #[arg(long, value_name = "NAME")]
    pub topic: Option<String>,
    /// Where predictions go: DIR/sequences/NN/predictions/ for SemanticKITTI inputs, else DIR/.
    #[arg(long = "out", alias = "output", value_name = "DIR")]
    pub output: Option<PathBuf>,
    /// What the input files hold.
    #[arg(long, default_value = "auto", value_parser = choice::<InputKind>())]
    pub input_kind: InputKind,
    /// SemanticKITTI voxel release of voxel inputs and ground truth (v1.0 files sit one voxel high).
    #[arg(long, default_value = "v1.1", value_parser = choice::<Release>())]
    pub release: Release,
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
    /// Also write the completion's 2D occupancy grid as map_server's FRAME.pgm + FRAME.yaml: occupied
    /// where an obstacle class has a voxel in the height band above the column's ground, free over ground
    /// only, unknown elsewhere (docs/navigation.md).
    #[arg(long)]
    pub occupancy: bool,
    /// Classes that block in --occupancy (training ids, comma-separated).
    #[arg(long, value_name = "IDS", value_delimiter = ',', requires = "occupancy",
          default_values_t = DEFAULT_OBSTACLE_CLASSES)]
    pub obstacle_classes: Vec<u8>,
    /// Classes --occupancy treats as ground: they set a column's ground level and never block.
    #[arg(long, value_name = "IDS", value_delimiter = ',', requires = "occupancy",
          default_values_t = DEFAULT_GROUND_CLASSES)]
    pub ground_classes: Vec<u8>,
    /// Lower edge of --occupancy's height band, metres above each column's ground level.
    #[arg(long, value_name = "M", requires = "occupancy", allow_negative_numbers = true,
          default_value_t = OccupancyOptions::default().band_min)]
    pub band_min: f32,
    /// Upper edge of --occupancy's height band, metres above the ground level (what the robot clears).
    #[arg(long, value_name = "M", requires = "occupancy", allow_negative_numbers = true,
          default_value_t = OccupancyOptions::default().band_max)]
    pub band_max: f32,
    /// Grid-frame z of the ground where a column has no ground voxel, and the map's plane (KITTI's
    /// HDL-64E sits 1.73 m above the road).
    #[arg(long, value_name = "M", requires = "occupancy", allow_negative_numbers = true,
          default_value_t = KITTI_GROUND_Z)]
    pub nominal_ground_z: f32,
    /// Also write the completion's voxels as an OctoMap FRAME.bt (what liboctomap's writeBinary
    /// writes; octovis and octomap_server read it).
    #[arg(long)]
    pub octomap: bool,
    /// Classes --octomap writes as occupied (training ids, comma-separated) [default: every non-empty
    /// class].
    #[arg(long, value_name = "IDS", value_delimiter = ',', requires = "octomap")]
    pub octomap_classes: Option<Vec<u8>>,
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
    /// Test-time flip average, for offline runs: each frame also runs mirrored left-right and the
    /// two passes' logits are averaged (about twice the inference time; the summary's latency says
    /// it). Off by default.
    #[arg(long)]
    pub tta: bool,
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
    #[arg(long, default_value = "all", value_parser = choice::<Optimization>())]
    pub optimization: Optimization,
    /// Which code runs the graph (`native-int8` labels may differ from float where classes are nearly
    /// tied).
    #[arg(long, default_value = "native", value_parser = choice::<Kernels>())]
    pub kernels: Kernels,
    /// Keep optimized graphs here so later runs start faster.
    #[arg(long, value_name = "DIR")]
    pub optimized_cache: Option<PathBuf>,
    /// Skip checking each graph against the sha256 in manifest.json (for a graph edited on purpose).
    #[arg(long)]
    pub no_verify: bool,
    /// A graph no manifest digest vouches for (a lone .onnx, no sha256): open it with a notice (warn)
    /// or refuse it (strict).
    #[arg(long, default_value = "warn", value_parser = choice::<Verify>())]
    pub verify: Verify,
    /// Coarse-to-fine gating of the fused 1:1 head: compute it only near what the coarse heads or
    /// the scan see, the rest empty (docs/performance.md, "Gated 1:1 head"); off is the exact path.
    #[arg(long, default_value = "auto", value_parser = choice::<Gate>())]
    pub gate: Gate,
    /// The gate's sets: `exact` (on them the labels are the ungated head's bit for bit) or lean by N
    /// (the head's earlier convolutions computed at most N voxels out, zeros read past that; 1 ran
    /// at 0.95-0.98x exact's time, docs/performance.md, "Lean gate") [default: exact].
    #[arg(long, value_name = "N|exact", value_parser = parse_lean)]
    pub gate_lean: Option<Lean>,
    /// Voxels the gate's seeds grow by before the class convolution's set (docs/performance.md,
    /// "Gated 1:1 head"): less computes less and keeps fewer of the ungated labels [default: the
    /// measured rule's].
    #[arg(long, value_name = "N")]
    pub gate_margin: Option<usize>,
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
    pub shard: Option<Shard>,
}

impl RunArgs {
    /// Whether the run mode was asked for at all (no flag of it given: print the help).
    pub fn is_empty(&self) -> bool {
        self.input.is_none() && self.model.is_none() && self.models.is_none()
    }

    /// The run these flags ask for.
    pub fn config(&self) -> Result<RunConfig> {
        let input = self.input.clone().context(
            "no --input given: pass a voxel/velodyne .bin, a .pcd cloud, a .npy grid, a SemanticKITTI directory or a .bag/.mcap",
        )?;
        let output = self
            .output
            .clone()
            .context("no --out given: pass the directory the predictions should go to")?;
        let model = match (&self.model, &self.models) {
            (Some(m), _) => ModelSource::Graph(m.clone()),
            (None, Some(dir)) => ModelSource::Directory(dir.clone()),
            (None, None) => {
                bail!("no model given: pass --model FILE.onnx or --models DIR (with --scale)")
            }
        };
        if let (Gate::Off, Some(Lean(Some(n)))) = (self.gate, self.gate_lean) {
            bail!("--gate-lean {n} shapes the gate, but --gate off turns it off: drop one of them");
        }
        if let (Gate::Off, Some(m)) = (self.gate, self.gate_margin) {
            bail!(
                "--gate-margin {m} shapes the gate, but --gate off turns it off: drop one of them"
            );
        }
        let ply_format = if self.ply_ascii {
            PlyFormat::Ascii
        } else {
            PlyFormat::Binary
        };
        Ok(RunConfig {
            scale: self.scale,
            input_kind: self.input_kind,
            topic: self.topic.clone(),
            release: self.release,
            extras: Extras {
                npy: self.npy,
                png: self.png,
                ply: self.ply.then_some(ply_format),
                occupancy: self.occupancy.then(|| OccupancyOptions {
                    obstacle_classes: self.obstacle_classes.clone(),
                    ground_classes: self.ground_classes.clone(),
                    band_min: self.band_min,
                    band_max: self.band_max,
                    nominal_ground_z: self.nominal_ground_z,
                }),
                octomap: self.octomap.then(|| OctomapOptions {
                    classes: self.octomap_classes.clone(),
                }),
            },
            submission: self.submission,
            eval: self.eval,
            overwrite: self.overwrite,
            keep_going: self.keep_going,
            engine: EngineOptions {
                ort_library: self.ort_library.clone(),
                threads: self.threads.filter(|&t| t > 0),
                optimization: self.optimization,
                optimized_cache_dir: self.optimized_cache.clone(),
                kernels: self.kernels,
                verify_checksums: !self.no_verify,
                verify: self.verify,
                observed: !self.no_observed,
                gate: self.gate,
                gate_rule: (self.gate_lean.is_some() || self.gate_margin.is_some()).then(|| {
                    let default = lmsc_runtime::native::head::gate::GateRule::default();
                    lmsc_runtime::native::head::gate::GateRule {
                        lean: self.gate_lean.map_or(default.lean, |Lean(r)| r),
                        margin: self.gate_margin.unwrap_or(default.margin),
                        ..default
                    }
                }),
                overrides: kernel_overrides_from_env()?,
                ..Default::default()
            },
            progress: !self.quiet,
            shard: self.shard,
            tta: self.tta,
            ..RunConfig::new(model, input, output)
        })
    }
}

/// `--gate-lean`: `exact` or a reach in voxels.
#[derive(Clone, Copy, Debug)]
pub struct Lean(pub Option<usize>);

fn parse_lean(v: &str) -> Result<Lean, String> {
    match v {
        "exact" => Ok(Lean(None)),
        n => n
            .parse()
            .map(|r| Lean(Some(r)))
            .map_err(|_| format!("{n:?}: give `exact` (the default) or a number of voxels")),
    }
}

/// The kernel overrides the environment asks for, for measuring one path against another (the bench's
/// child processes set them): `LMSC_HEAD=direct|winograd`, `LMSC_ENCODER=native|winograd|ort`,
/// `LMSC_DECODER=native|ort`; unset, empty or `default` leaves the engine's choice.
pub fn kernel_overrides_from_env() -> Result<KernelOverrides> {
    kernel_overrides_from(|k| std::env::var(k).ok())
}

/// [`kernel_overrides_from_env`] over any variable lookup (tests pass a map).
pub fn kernel_overrides_from(var: impl Fn(&str) -> Option<String>) -> Result<KernelOverrides> {
    let get = |k: &str| {
        var(k)
            .map(|v| v.trim().to_ascii_lowercase())
            .filter(|v| !v.is_empty() && v != "default")
    };
    let head = match get("LMSC_HEAD").as_deref() {
        None => None,
        Some(v) => Some(
            HeadAlgo::ALL
                .into_iter()
                .find(|a| a.name() == v)
                .with_context(|| {
                    format!("LMSC_HEAD={v:?}: expected direct, winograd or default")
                })?,
        ),
    };
    let stage = |k: &str| -> Result<StageKernels> {
        Ok(match get(k).as_deref() {
            None => StageKernels::Auto,
            Some("native" | "winograd") => StageKernels::Native,
            Some("ort" | "onnx") => StageKernels::Ort,
            Some(v) => bail!("{k}={v:?}: expected native, ort or default"),
        })
    };
    Ok(KernelOverrides {
        head,
        encoder: stage("LMSC_ENCODER")?,
        decoder: stage("LMSC_DECODER")?,
    })
}

/// Every argument of `cmd` and its subcommands, at any depth, that `--help` would show without a
/// line of help (as `command path --flag`). Hidden arguments and clap's own `--help`/`--version` are
/// left out. Both binaries' tests call it, so a new flag without a doc comment fails the build's tests.
pub fn undocumented_args(cmd: &clap::Command) -> Vec<String> {
    fn walk(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
        for arg in cmd.get_arguments() {
            let builtin = matches!(arg.get_id().as_str(), "help" | "version");
            if builtin || arg.is_hide_set() {
                continue;
            }
            if arg.get_help().is_none() && arg.get_long_help().is_none() {
                let name = arg
                    .get_long()
                    .map(|l| format!("--{l}"))
                    .unwrap_or_else(|| arg.get_id().to_string());
                out.push(format!("{path} {name}"));
            }
        }
        for sub in cmd.get_subcommands() {
            if sub.get_name() != "help" && !sub.is_hide_set() {
                walk(sub, &format!("{path} {}", sub.get_name()), out);
            }
        }
    }
    let mut out = Vec::new();
    walk(cmd, cmd.get_name(), &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// `--gate-lean`: `exact` or a voxel count; anything else says what to give.
    #[test]
    fn gate_lean_takes_exact_or_a_number() {
        assert_eq!(parse_lean("exact").unwrap().0, None);
        assert_eq!(parse_lean("2").unwrap().0, Some(2));
        for bad in ["", "-1", "one", "1.5"] {
            let e = parse_lean(bad).unwrap_err();
            assert!(e.contains("exact"), "{bad:?}: {e}");
        }
    }

    /// The run mode's required flags (`--models m --input i --out o`) followed by `extra`.
    fn run_args(extra: &[&str]) -> Result<Cli, clap::Error> {
        let base = [
            "lmsc-runtime",
            "--models",
            "m",
            "--input",
            "i",
            "--out",
            "o",
        ];
        Cli::try_parse_from(base.iter().chain(extra))
    }

    /// A lean gate under `--gate off` is a contradiction, refused with what to do; exact is fine.
    #[test]
    fn a_lean_gate_with_the_gate_off_is_refused() {
        let config = |args: &[&str]| run_args(args).unwrap().run.config();
        let e = config(&["--gate", "off", "--gate-lean", "1"]).unwrap_err();
        assert!(e.to_string().contains("drop one"), "{e}");
        assert!(config(&["--gate", "off", "--gate-lean", "exact"]).is_ok());
        assert!(config(&["--gate", "on", "--gate-lean", "1"]).is_ok());
    }

    /// `--gate-margin` reaches the engine's rule, keeps the lean choice beside it, and is refused
    /// with the gate off.
    #[test]
    fn a_gate_margin_shapes_the_rule_and_is_refused_with_the_gate_off() {
        let config = |args: &[&str]| run_args(args).unwrap().run.config();
        let rule = |args: &[&str]| config(args).unwrap().engine.gate_rule;
        let default = lmsc_runtime::native::head::gate::GateRule::default();
        assert_eq!(rule(&[]), None);
        let r = rule(&["--gate-margin", "0"]).unwrap();
        assert_eq!(
            (r.margin, r.lean, r.threshold),
            (0, default.lean, default.threshold)
        );
        let r = rule(&["--gate-margin", "2", "--gate-lean", "1"]).unwrap();
        assert_eq!((r.margin, r.lean), (2, Some(1)));
        assert_eq!(rule(&["--gate-lean", "1"]).unwrap().margin, default.margin);
        let e = config(&["--gate", "off", "--gate-margin", "0"]).unwrap_err();
        assert!(e.to_string().contains("drop one"), "{e}");
    }

    /// Every flag of every subcommand says what it does, and every `--help` renders.
    #[test]
    fn every_flag_has_help() {
        Cli::command().debug_assert();
        let mut cmd = Cli::command();
        cmd.build();
        assert_eq!(undocumented_args(&cmd), Vec::<String>::new());
        for sub in cmd.get_subcommands_mut() {
            assert!(!sub.render_long_help().to_string().is_empty());
        }
        assert!(cmd.render_long_help().to_string().contains("--kernels"));
    }

    /// Completions and the man page come from the same definition and name every subcommand.
    #[test]
    fn completions_and_man_page() {
        let mut bash = Vec::new();
        write_completions(Cli::command(), clap_complete::Shell::Bash, &mut bash);
        let bash = String::from_utf8(bash).unwrap();
        assert!(bash.contains("voxelize") && bash.contains("--kernels"));
        let mut man = Vec::new();
        write_man(Cli::command(), &mut man).unwrap();
        let man = String::from_utf8(man).unwrap();
        assert!(man.contains(".TH lmsc-runtime") && man.contains("lmsc-runtime-eval"));
    }

    /// The measurement switches of the environment become engine options; a typo is an error.
    #[test]
    fn kernel_overrides_come_from_the_environment() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| pairs.iter().find(|p| p.0 == k).map(|p| p.1.to_string())
        };
        assert_eq!(
            kernel_overrides_from(env(&[])).unwrap(),
            KernelOverrides::default()
        );
        let o = kernel_overrides_from(env(&[
            ("LMSC_HEAD", "Direct"),
            ("LMSC_ENCODER", "winograd"),
            ("LMSC_DECODER", "ort"),
        ]))
        .unwrap();
        assert_eq!(o.head, Some(HeadAlgo::Direct));
        assert_eq!(
            (o.encoder, o.decoder),
            (StageKernels::Native, StageKernels::Ort)
        );
        assert!(kernel_overrides_from(env(&[("LMSC_HEAD", "fast")])).is_err());
        assert!(kernel_overrides_from(env(&[("LMSC_DECODER", "gpu")])).is_err());
    }

    /// The navigation flags' defaults are the library's, so `--occupancy` alone is
    /// `OccupancyOptions::default()`; the options need the output they shape.
    #[test]
    fn navigation_flags_default_to_the_library() {
        let parse = |extra: &[&str]| run_args(extra).map(|c| c.run.config().unwrap().extras);
        let e = parse(&["--occupancy", "--octomap"]).unwrap();
        assert_eq!(e.occupancy, Some(OccupancyOptions::default()));
        assert_eq!(e.octomap, Some(OctomapOptions::default()));
        assert_eq!(parse(&[]).unwrap().occupancy, None);
        let e = parse(&[
            "--occupancy",
            "--ground-classes",
            "9,15",
            "--band-min",
            "-0.2",
            "--band-max",
            "1.2",
            "--nominal-ground-z",
            "-1.5",
            "--octomap",
            "--octomap-classes",
            "1,13",
        ])
        .unwrap();
        let o = e.occupancy.unwrap();
        assert_eq!(o.ground_classes, vec![9, 15]);
        assert_eq!(
            (o.band_min, o.band_max, o.nominal_ground_z),
            (-0.2, 1.2, -1.5)
        );
        assert_eq!(o.obstacle_classes, DEFAULT_OBSTACLE_CLASSES.to_vec());
        assert_eq!(e.octomap.unwrap().classes, Some(vec![1, 13]));
        assert!(parse(&["--band-max", "1.0"]).is_err());
        assert!(parse(&["--octomap-classes", "1"]).is_err());
    }

    /// Typed values list their choices in `--help`.
    #[test]
    fn help_lists_the_choices() {
        let help = Cli::command().render_long_help().to_string();
        for choice in ["native-int8", "extended", "1_8", "v1.0"] {
            assert!(help.contains(choice), "--help does not list {choice}");
        }
    }

    /// The spellings of the previous release still parse, as hidden aliases.
    #[test]
    fn old_spellings_still_parse() {
        let c = Cli::try_parse_from(["lmsc-runtime", "--input", "a", "--output", "b"]).unwrap();
        assert_eq!(c.run.output.as_deref(), Some(std::path::Path::new("b")));
        let c = Cli::try_parse_from(["lmsc-runtime", "eval", "--dataset", "d"]).unwrap();
        match c.command {
            Some(Command::Eval(e)) => {
                assert_eq!(e.dataset.as_deref(), Some(std::path::Path::new("d")))
            }
            _ => panic!("eval did not parse"),
        }
        let c = Cli::try_parse_from([
            "lmsc-runtime",
            "--input",
            "a",
            "--kernels",
            "int8",
            "--scale",
            "1:4",
        ])
        .unwrap();
        assert_eq!(c.run.kernels, Kernels::NativeInt8);
        assert_eq!(c.run.scale, Some(Scale::S1_4));
        assert!(
            Cli::try_parse_from(["lmsc-runtime", "--input", "a", "--kernels", "fast"]).is_err()
        );
    }
}
