//! The files one frame's run leaves behind: where they go, when they already exist (so a rerun skips the
//! frame), and writing them, each atomically.

use super::RunConfig;
use crate::bag::Bag;
use crate::render::{self, VoxelGeometry};
use anyhow::{bail, Context, Result};
use lmsc_runtime::engine::GraphInfo;
use lmsc_runtime::formats::{npy, voxel};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::input::Frame;
use lmsc_runtime::kitti;
use lmsc_runtime::nav::octomap::{self, OctomapOptions};
use lmsc_runtime::nav::{map_server, project, LabelView, OccupancyOptions};
use ndarray::ArrayView3;
use std::path::{Path, PathBuf};

pub use crate::render::PlyFormat;

/// Files written beside each `.label`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Extras {
    /// The predicted classes (0..19) as `FRAME.npy`, uint8 `[X, Y, Z]`.
    pub npy: bool,
    /// A bird's-eye-view `FRAME.png`, input beside prediction.
    pub png: bool,
    /// The predicted voxels as a coloured point cloud `FRAME.ply`.
    pub ply: Option<PlyFormat>,
    /// The 2D occupancy grid ([`lmsc_runtime::nav`]) as map_server's `FRAME.pgm` + `FRAME.yaml`.
    pub occupancy: Option<OccupancyOptions>,
    /// The occupied voxels as an OctoMap `FRAME.bt`.
    pub octomap: Option<OctomapOptions>,
}

impl Extras {
    pub fn is_empty(&self) -> bool {
        *self == Extras::default()
    }

    /// Refuses navigation options the library would refuse at the first frame, before any work.
    pub(super) fn check(&self) -> Result<()> {
        if let Some(options) = &self.occupancy {
            options.check().context("--occupancy")?;
        }
        let classes = self.octomap.as_ref().and_then(|o| o.classes.as_ref());
        if classes.is_some_and(|list| list.contains(&0)) {
            bail!("--octomap-classes lists class 0, empty space: list classes 1..");
        }
        Ok(())
    }
}

/// Creates the output directory and proves it is writable before any work is done.
pub(super) fn prepare(output: &Path) -> Result<()> {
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

/// Output file stem: the frame name, with the scale appended below 1:1 so runs at several scales can
/// share one output directory.
fn stem(frame: &Frame, scale: Scale) -> String {
    match scale {
        Scale::S1_1 => frame.name.clone(),
        s => format!("{}_{}", frame.name, s.name()),
    }
}

/// `root/sequences/NN/predictions/` for a frame of a SemanticKITTI tree, else `root/`.
pub(super) fn dir(root: &Path, frame: &Frame) -> PathBuf {
    match &frame.sequence {
        Some(seq) => kitti::Sequence::in_root(root, seq).predictions(),
        None => root.to_path_buf(),
    }
}

/// The files a frame's run must leave behind, with the exact size when it is known up front.
pub(super) fn planned(
    cfg: &RunConfig,
    info: &GraphInfo,
    scale: Scale,
    frame: &Frame,
) -> Vec<(PathBuf, Option<u64>)> {
    let dir = dir(&cfg.output, frame);
    let stem = stem(frame, scale);
    let mut out = vec![(
        dir.join(format!("{stem}.label")),
        Some(info.output.len() as u64 * 2),
    )];
    let extras = &cfg.extras;
    for (wanted, ext) in [
        (extras.npy, "npy"),
        (extras.png, "png"),
        (extras.ply.is_some(), "ply"),
        (extras.occupancy.is_some(), "pgm"),
        (extras.occupancy.is_some(), "yaml"),
        (extras.octomap.is_some(), "bt"),
    ] {
        if wanted {
            out.push((dir.join(format!("{stem}.{ext}")), None));
        }
    }
    out
}

/// Writes a bag's `times.txt` (every cloud's stamp, all shards alike) beside its predictions, once
/// and atomically, before any frame. One already there must hold the same stamps: other stamps mean
/// the tree came from another bag of the same name, whose finished frames a rerun would wrongly skip.
pub(super) fn write_times(root: &Path, bag: &Bag, overwrite: bool) -> Result<()> {
    let seq = kitti::Sequence::in_root(root, &bag.stem());
    let path = seq.times();
    let text = bag.times_txt();
    match std::fs::read(&path) {
        Ok(old) if old == text.as_bytes() => return Ok(()),
        Ok(_) if !overwrite => bail!(
            "{} holds other stamps than the clouds of {}: this output tree came from another bag of \
             that name; pass another --out, or --overwrite to redo every frame",
            path.display(),
            bag.path().display()
        ),
        _ => {}
    }
    std::fs::create_dir_all(seq.dir())
        .with_context(|| format!("cannot create output directory {}", seq.dir().display()))?;
    Ok(write_atomic(&path, text.as_bytes())?)
}

pub(super) fn is_complete(outputs: &[(PathBuf, Option<u64>)]) -> bool {
    outputs.iter().all(|(p, size)| match std::fs::metadata(p) {
        Ok(m) => m.is_file() && size.is_none_or(|s| m.len() == s),
        Err(_) => false,
    })
}

/// Writes the frame's extras, then its `.label` last: the label is what marks the frame done.
pub(super) fn write(
    cfg: &RunConfig,
    info: &GraphInfo,
    scale: Scale,
    frame: &Frame,
    occ: ArrayView3<'_, u8>,
    pred: ArrayView3<'_, u8>,
    pred_flat: &[u8],
) -> Result<()> {
    let dir = dir(&cfg.output, frame);
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("cannot create output directory {}", dir.display()))?;
    let stem = stem(frame, scale);
    let out = info.output;
    if cfg.extras.npy {
        npy::write_npy(&dir.join(format!("{stem}.npy")), pred_flat, &out.shape())?;
    }
    if cfg.extras.png {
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
    if let Some(format) = cfg.extras.ply {
        let geometry = VoxelGeometry {
            origin: info.grid_origin,
            voxel_size: info.voxel_size * scale.factor() as f32,
        };
        render::write_ply(
            &dir.join(format!("{stem}.ply")),
            pred,
            geometry,
            &info.class_colors,
            format,
        )?;
    }
    let view = LabelView {
        dims: out,
        voxel_size: info.voxel_size * scale.factor() as f32,
        origin: info.grid_origin,
        labels: pred_flat,
    };
    if let Some(options) = &cfg.extras.occupancy {
        // The image first, then the YAML that names it (map_server::write).
        map_server::write(&project(view, options)?, &dir.join(format!("{stem}.yaml")))?;
    }
    if let Some(options) = &cfg.extras.octomap {
        let (bytes, _) = octomap::encode(view, options)?;
        write_atomic(&dir.join(format!("{stem}.bt")), &bytes)?;
    }
    let raw: Vec<u16> = pred_flat
        .iter()
        .map(|&c| info.raw_id(c))
        .collect::<Result<_, _>>()?;
    voxel::write_labels_raw(&dir.join(format!("{stem}.label")), &raw, out)?;
    Ok(())
}
