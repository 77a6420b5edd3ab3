//! The SemanticKITTI tree, in one place: `ROOT/sequences/NN/` holds `velodyne/FRAME.bin` (scans),
//! `labels/FRAME.label` (per-point labels), `voxels/FRAME.{bin,label,invalid,occluded}` (the SSC inputs
//! and ground truth), `predictions/FRAME.label`, `poses.txt`, `calib.txt` and `times.txt`. Every reader
//! and writer of a tree (the runtime, the label builder, the simulator, the trainer) asks here.

use crate::error::{Context, Result};
use std::path::{Path, PathBuf};

/// The folder under the root that holds the sequences.
pub const SEQUENCES: &str = "sequences";
/// Scans: `FRAME.bin`, f32 x, y, z, intensity per point.
pub const VELODYNE: &str = "velodyne";
/// Per-point labels: `FRAME.label`, u32 per point.
pub const LABELS: &str = "labels";
/// SSC inputs and ground truth: `FRAME.bin`, `.label`, `.invalid`, `.occluded`.
pub const VOXELS: &str = "voxels";
/// What a completion writes: `FRAME.label` (raw ids).
pub const PREDICTIONS: &str = "predictions";

/// One sequence folder, `ROOT/sequences/NN`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sequence {
    dir: PathBuf,
}

impl Sequence {
    /// Sequence `name` ("00") of the tree at `root`.
    pub fn in_root(root: &Path, name: &str) -> Self {
        Sequence {
            dir: root.join(SEQUENCES).join(name),
        }
    }

    /// The sequence folder itself.
    pub fn at(dir: impl Into<PathBuf>) -> Self {
        Sequence { dir: dir.into() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The folder name ("00").
    pub fn name(&self) -> String {
        self.dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// Whether the folder sits in a `sequences/` folder, as in a full tree.
    pub fn in_tree(&self) -> bool {
        self.dir
            .parent()
            .and_then(Path::file_name)
            .is_some_and(|n| n == SEQUENCES)
    }

    pub fn velodyne(&self) -> PathBuf {
        self.dir.join(VELODYNE)
    }
    pub fn labels(&self) -> PathBuf {
        self.dir.join(LABELS)
    }
    pub fn voxels(&self) -> PathBuf {
        self.dir.join(VOXELS)
    }
    pub fn predictions(&self) -> PathBuf {
        self.dir.join(PREDICTIONS)
    }
    pub fn poses(&self) -> PathBuf {
        self.dir.join("poses.txt")
    }
    pub fn calib(&self) -> PathBuf {
        self.dir.join("calib.txt")
    }
    pub fn times(&self) -> PathBuf {
        self.dir.join("times.txt")
    }

    /// `velodyne/FRAME.bin`.
    pub fn scan(&self, frame: &str) -> PathBuf {
        frame_file(&self.velodyne(), frame, "bin")
    }
    /// `labels/FRAME.label`.
    pub fn point_labels(&self, frame: &str) -> PathBuf {
        frame_file(&self.labels(), frame, "label")
    }
    /// `voxels/FRAME.EXT` (`bin`, `label`, `invalid`, `occluded`).
    pub fn voxel_file(&self, frame: &str, ext: &str) -> PathBuf {
        frame_file(&self.voxels(), frame, ext)
    }
    /// `predictions/FRAME.label`.
    pub fn prediction(&self, frame: &str) -> PathBuf {
        frame_file(&self.predictions(), frame, "label")
    }
}

/// `DIR/FRAME.EXT`: a frame's file in one of a sequence's folders, or in an output folder a caller
/// chose outside the tree (the label builder's `--out`).
pub fn frame_file(dir: &Path, frame: &str, ext: &str) -> PathBuf {
    dir.join(format!("{frame}.{ext}"))
}

/// Whether `root` holds a `sequences/` folder.
pub fn is_tree(root: &Path) -> bool {
    root.join(SEQUENCES).is_dir()
}

/// The sequence folders of a tree, sorted by name.
pub fn sequences(root: &Path) -> Result<Vec<Sequence>> {
    let dir = root.join(SEQUENCES);
    let mut out: Vec<Sequence> = std::fs::read_dir(&dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir() && !is_hidden(p))
        .map(Sequence::at)
        .collect();
    out.sort_by(|a, b| a.dir.cmp(&b.dir));
    Ok(out)
}

/// The six-digit frame name of index `i` ("000042").
pub fn frame_name(i: usize) -> String {
    format!("{i:06}")
}

/// The two-digit folder name of sequence index `i` ("08"), as a writer of a new tree numbers them.
pub fn sequence_folder(i: usize) -> String {
    format!("{i:02}")
}

/// Accepts "8" or "08" and returns the folder name "08".
pub fn sequence_name(s: &str) -> Result<String> {
    let t = s.trim();
    match t.parse::<u32>() {
        Ok(n) if t.chars().all(|c| c.is_ascii_digit()) => Ok(format!("{n:02}")),
        _ => Err(crate::error::Error::InvalidInput(format!(
            "sequence {s:?}: expected a number such as 08"
        ))),
    }
}

/// Temporary files of interrupted atomic writes start with '.'; listings leave them out.
pub(crate) fn is_hidden(p: &Path) -> bool {
    p.file_name()
        .is_some_and(|n| n.to_string_lossy().starts_with('.'))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_follow_the_release_layout() {
        let s = Sequence::in_root(Path::new("/d"), "05");
        assert_eq!(s.name(), "05");
        assert!(s.in_tree());
        assert_eq!(
            s.scan("000001"),
            Path::new("/d/sequences/05/velodyne/000001.bin")
        );
        assert_eq!(
            s.point_labels("000001"),
            Path::new("/d/sequences/05/labels/000001.label")
        );
        assert_eq!(
            s.voxel_file("000001", "invalid"),
            Path::new("/d/sequences/05/voxels/000001.invalid")
        );
        assert_eq!(s.predictions(), Path::new("/d/sequences/05/predictions"));
        assert_eq!(
            s.prediction("000001"),
            Path::new("/d/sequences/05/predictions/000001.label")
        );
        assert_eq!(s.poses(), Path::new("/d/sequences/05/poses.txt"));
        assert!(!Sequence::at("/d/05").in_tree());
        assert_eq!(frame_name(42), "000042");
        assert_eq!(sequence_folder(3), "03");
        assert_eq!(Sequence::in_root(Path::new("/d"), &sequence_folder(5)), s);
        assert_eq!(
            frame_file(Path::new("/out"), "000005", "occluded"),
            Path::new("/out/000005.occluded")
        );
    }

    #[test]
    fn sequence_names() {
        assert_eq!(sequence_name("8").unwrap(), "08");
        assert_eq!(sequence_name("08").unwrap(), "08");
        assert_eq!(sequence_name("21").unwrap(), "21");
        assert_eq!(sequence_folder(8), "08");
        assert_eq!(sequence_folder(21), "21");
        assert!(sequence_name("x").is_err());
        assert!(sequence_name("-1").is_err());
    }
}
