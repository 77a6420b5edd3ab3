//! What an input path holds: one file (a voxel grid, a scan, a point cloud, a `.npy` grid) or a tree
//! of frames in the SemanticKITTI layout, and each frame as the 0/1 grid the engine takes.
//!
//! Non-finite LiDAR points (NaN/inf coordinates) are skipped and counted, never an error: real drivers
//! emit them for missing returns.

use crate::error::{bail, ensure, invalid, Context, Result};
use crate::formats::{npy, pcd, velodyne, voxel};
use crate::grid::GridDims;
use crate::{kitti, voxelize};
use std::path::{Path, PathBuf};

/// A velodyne scan is ~2 MB; anything this large is not one and is refused before it is read.
const MAX_SCAN_BYTES: u64 = 256 << 20;

/// What an input file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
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

impl InputKind {
    pub const ALL: [InputKind; 5] = [
        InputKind::Auto,
        InputKind::Voxels,
        InputKind::Velodyne,
        InputKind::Npy,
        InputKind::Pcd,
    ];

    /// The spelling of `--input-kind`.
    pub const fn name(self) -> &'static str {
        match self {
            InputKind::Auto => "auto",
            InputKind::Voxels => "voxels",
            InputKind::Velodyne => "velodyne",
            InputKind::Npy => "npy",
            InputKind::Pcd => "pcd",
        }
    }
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

/// Reads or voxelizes a frame into a 0/1 grid (file layout, v1.1); returns it and the non-finite point count.
pub fn load_occupancy(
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
                invalid!("{}: {len} bytes is far more than a LiDAR scan ({} MiB at most); is this the right file?",
                frame.input.display(),
                MAX_SCAN_BYTES >> 20));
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
                invalid!("{}: grid of shape {shape:?}, expected [{}, {}, {}] (or with a leading 1) uint8 0/1",
                frame.input.display(),
                grid.x,
                grid.y,
                grid.z));
            let flat: Vec<u8> = a.iter().copied().collect();
            crate::grid::ensure_binary(&flat).with_context(|| frame.input.display().to_string())?;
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

/// Finds the frames of an input path (one file, a SemanticKITTI tree `ROOT/sequences/NN/{voxels,velodyne}`,
/// one sequence folder, or a folder of files), sorted by sequence then name.
pub fn discover(input: &Path, kind: InputKind) -> Result<Vec<Frame>> {
    let meta = std::fs::metadata(input).with_context(|| {
        format!(
            "cannot open input {}: no such file or directory",
            input.display()
        )
    })?;
    let mut frames = if meta.is_file() {
        vec![single_file(input, kind)?]
    } else if kitti::is_tree(input) {
        let mut frames = Vec::new();
        for seq in kitti::sequences(input)? {
            frames.extend(sequence_frames(&seq, kind)?);
        }
        frames
    } else if input.join(kitti::VOXELS).is_dir() || input.join(kitti::VELODYNE).is_dir() {
        sequence_frames(&kitti::Sequence::at(input), kind)?
    } else {
        folder_frames(input, kind, sequence_of(input))?
    };
    ensure!(
        !frames.is_empty(),
        invalid!("{} holds no input frames (expected sequences/NN/voxels/*.bin, sequences/NN/velodyne/*.bin, or \
         .bin/.npy files)",
        input.display()));
    frames.sort_by(|a, b| (&a.sequence, &a.name).cmp(&(&b.sequence, &b.name)));
    Ok(frames)
}

/// The sequence name and ground-truth folder of a `…/sequences/NN/{voxels,velodyne}` folder.
fn sequence_of(folder: &Path) -> Option<(String, PathBuf)> {
    let seq = kitti::Sequence::at(folder.parent()?);
    let sub = folder.file_name()?;
    (seq.in_tree() && (sub == kitti::VOXELS || sub == kitti::VELODYNE))
        .then(|| (seq.name(), seq.voxels()))
}

fn sequence_frames(seq: &kitti::Sequence, kind: InputKind) -> Result<Vec<Frame>> {
    let (voxels, velodyne) = (seq.voxels(), seq.velodyne());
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
    let named = seq.in_tree().then(|| (seq.name(), seq.voxels()));
    folder_frames(&folder, kind, named)
}

fn folder_frames(
    folder: &Path,
    kind: InputKind,
    seq: Option<(String, PathBuf)>,
) -> Result<Vec<Frame>> {
    let folder_kind = match (kind, folder.file_name().and_then(|n| n.to_str())) {
        (InputKind::Auto, Some(kitti::VOXELS)) => InputKind::Voxels,
        (InputKind::Auto, Some(kitti::VELODYNE)) => InputKind::Velodyne,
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
        Some(kitti::VOXELS) => Some(InputKind::Voxels),
        Some(kitti::VELODYNE) => Some(InputKind::Velodyne),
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
        bail!(invalid!("{}: {len} bytes is neither a packed voxel grid ({packed} bytes) nor a velodyne scan (a multiple \
             of {} bytes); pass --input-kind to say which it is",
            path.display(),
            velodyne::POINT_BYTES))
    }
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Directory entries, sorted, without hidden files (temporary files of interrupted writes).
fn list_dir(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| !kitti::is_hidden(p))
        .collect();
    v.sort();
    Ok(v)
}
