//! A KITTI-odometry sequence directory as the label builder sees it: the scan list, LiDAR-frame poses and
//! the point filters applied in each scan's own frame (voxelizer.md §2, §5).
//!
//! Everything that can be checked without reading point data is checked in [`Sequence::open`], so a bad
//! input fails before the first output file is written.

use super::pose::{self, M4};
use anyhow::{bail, Context, Result};
use lmsc_runtime::formats::poses::{read_calib, read_poses, Mat4};
use lmsc_runtime::formats::velodyne::{read_point_labels, read_scan, semantic, POINT_BYTES};
use lmsc_runtime::kitti;
use lmsc_runtime::voxelize::filter_reason;
use std::path::{Path, PathBuf};

/// One scan after filtering, in its own LiDAR frame, with the counts the frame-selection test needs.
#[derive(Clone, Debug, Default)]
pub struct LabelledScan {
    pub xyz: Vec<[f32; 3]>,
    /// Raw semantic ids (instance bits dropped), one per kept point.
    pub labels: Vec<u16>,
    /// Points in the file, before filtering.
    pub n_points: usize,
    /// Of those, points with a non-zero semantic id.
    pub n_labelled: usize,
}

impl LabelledScan {
    /// `labels` are the raw u32 file values (semantic id in the low 16 bits).
    /// Applies the official filters (runtime [`filter_reason`]: 2.5-70 m, ego-car box) in the scan's frame.
    pub fn new(points: &[[f32; 4]], labels: &[u32]) -> Result<Self> {
        if points.len() != labels.len() {
            bail!(
                "scan has {} points but {} labels; every point needs exactly one label",
                points.len(),
                labels.len()
            );
        }
        let mut s = LabelledScan {
            n_points: points.len(),
            ..Default::default()
        };
        for (p, &l) in points.iter().zip(labels) {
            let sem = semantic(l);
            s.n_labelled += (sem != 0) as usize;
            let q = [p[0], p[1], p[2]];
            if filter_reason(q).is_none() {
                s.xyz.push(q);
                s.labels.push(sem);
            }
        }
        Ok(s)
    }
}

/// A validated sequence directory.
pub struct Sequence {
    pub dir: PathBuf,
    /// `velodyne/*.bin`, sorted by name; the position in this list is the scan index.
    pub scans: Vec<PathBuf>,
    pub labels: Vec<PathBuf>,
    /// LiDAR-frame poses `V_t` (scan t -> scan 0).
    pub poses: Vec<M4>,
}

impl Sequence {
    /// Lists and checks the inputs: scans present and 16-byte records, one label file of matching size per
    /// scan, one pose per scan, `Tr` present (or `tr` given).
    pub fn open(dir: &Path, tr: Option<&Mat4>) -> Result<Self> {
        if !dir.is_dir() {
            bail!("sequence directory {} does not exist", dir.display());
        }
        let tree = kitti::Sequence::at(dir);
        let vel_dir = tree.velodyne();
        let lab_dir = tree.labels();
        let mut scans: Vec<PathBuf> = std::fs::read_dir(&vel_dir)
            .with_context(|| {
                format!(
                    "cannot list {}: a sequence needs velodyne/*.bin scans",
                    vel_dir.display()
                )
            })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "bin") && p.is_file())
            .collect();
        scans.sort();
        if scans.is_empty() {
            bail!("{}: no .bin scans found", vel_dir.display());
        }
        if !lab_dir.is_dir() {
            bail!(
                "{} does not exist: the SSC labels need per-point labels (labels/NNNNNN.label)",
                lab_dir.display()
            );
        }
        let mut labels = Vec::with_capacity(scans.len());
        for scan in &scans {
            let Some(frame) = scan.file_stem().and_then(|s| s.to_str()) else {
                bail!(
                    "{}: the scan's file name is not UTF-8; name scans like 000000.bin",
                    scan.display()
                );
            };
            let label = tree.point_labels(frame);
            let scan_len = std::fs::metadata(scan)
                .with_context(|| format!("cannot read {}", scan.display()))?
                .len();
            if scan_len % POINT_BYTES as u64 != 0 {
                bail!(
                    "{}: {scan_len} bytes is not a multiple of {POINT_BYTES} (x, y, z, remission as f32)",
                    scan.display()
                );
            }
            let label_len = std::fs::metadata(&label)
                .with_context(|| {
                    format!(
                        "missing {} (the labels of {})",
                        label.display(),
                        scan.display()
                    )
                })?
                .len();
            let points = scan_len / POINT_BYTES as u64;
            if label_len != points * 4 {
                bail!(
                    "{}: {label_len} bytes holds {} labels, but {} has {points} points; \
                     each point needs one u32 label",
                    label.display(),
                    label_len as f64 / 4.0,
                    scan.display()
                );
            }
            labels.push(label);
        }
        let poses_path = tree.poses();
        if !poses_path.is_file() {
            bail!(
                "{} does not exist: the label builder needs one pose per scan (KITTI poses.txt, camera frame)",
                poses_path.display()
            );
        }
        let mut cam_poses = read_poses(&poses_path)?;
        // A partial copy of a sequence (its first scans) keeps the full poses.txt; pose i belongs to
        // scan i, so that works only when the scans present are exactly 000000..N-1.
        let prefix = scans.iter().enumerate().all(|(i, p)| {
            p.file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.parse::<usize>().ok())
                == Some(i)
        });
        if cam_poses.len() > scans.len() && prefix {
            cam_poses.truncate(scans.len());
        }
        if cam_poses.len() != scans.len() {
            bail!(
                "{} has {} poses but {} has {} scans; they must match one to one \
                 (or the scans must be the sequence's first ones, numbered from 000000)",
                poses_path.display(),
                cam_poses.len(),
                vel_dir.display(),
                scans.len()
            );
        }
        let tr = match tr {
            Some(tr) => *tr,
            None => read_calib(&tree.calib())?.tr,
        };
        let poses = pose::velodyne_poses(&cam_poses, &tr)?;
        Ok(Sequence {
            dir: dir.to_path_buf(),
            scans,
            labels,
            poses,
        })
    }

    pub fn len(&self) -> usize {
        self.scans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    pub fn load(&self, t: usize) -> Result<LabelledScan> {
        let points = read_scan(&self.scans[t])?;
        let labels = read_point_labels(&self.labels[t], points.len())?;
        LabelledScan::new(&points, &labels)
            .with_context(|| format!("scan {}", self.scans[t].display()))
    }
}
