//! Real frames at fewer LiDAR layers (issue 42): the LMSCNet paper's ablation cut KITTI's 64 layers to
//! 32, 16 and 8 by keeping every 2nd, 4th or 8th ring. Here every prepared real frame gets those inputs
//! beside its own, made from the scan's points exactly as `lmsc-runtime voxelize --layers N` makes
//! them (rings from the scan order, [`lmsc_runtime::beams`]), so training can see fewer beams
//! (`SensorAugment::layer_drop`) and the protocol can be scored at each count ([`eval_tree`]).
//!
//! Cutting points, not voxels: near the sensor a 0.2 m voxel spans several beams, so a real 32-layer
//! scan still fills it, while a voxel-level drop (`sensor::drop_beams`) would empty it.

use anyhow::{ensure, Context, Result};
use lmsc_runtime::beams::keep_layers;
use lmsc_runtime::formats::velodyne::{read_point_labels, read_scan};
use lmsc_runtime::formats::voxel::{read_packed, write_packed};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti::Sequence;
use lmsc_runtime::voxelize::voxelize;
use std::path::{Path, PathBuf};

/// The layer counts the paper reports below the full 64.
pub const LAYER_COUNTS: [usize; 3] = [32, 16, 8];

/// Voxels by which a frame's all-layer voxelization may differ from the input the label builder
/// wrote (or 0.1% of its occupied voxels, if more): the two agree on the shared frames but for one
/// voxel of one scan (sequence 01, scan 8, not yet traced), and the check is
/// there to catch a folder built from another scan, which differs in thousands.
pub const MAX_DIFFERING: usize = 8;

/// The extension of a frame's input at `layers` layers, beside its `.bin`: `ID.bin_l32`.
pub fn variant_ext(layers: usize) -> String {
    format!("bin_l{layers}")
}

/// Frame ids of a voxels folder: every `ID.bin`.
fn frame_ids(voxels: &Path) -> Result<Vec<String>> {
    let mut ids: Vec<String> = std::fs::read_dir(voxels)
        .with_context(|| format!("listing {}", voxels.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.file_name()
                .to_str()
                .and_then(|n| n.strip_suffix(".bin"))
                .map(String::from)
        })
        .collect();
    ids.sort();
    Ok(ids)
}

/// One scan's input grid at `layers` (None: all of them), labels deciding occupancy as in the
/// official inputs.
fn input_grid(
    points: &[[f32; 4]],
    labels: &[u32],
    layers: Option<usize>,
    dims: GridDims,
) -> Result<Vec<u8>> {
    let v = match layers {
        None => voxelize(points, Some(labels), dims)?,
        Some(n) => {
            let s = keep_layers(points, Some(labels), None, n)?;
            let l = s.labels.unwrap_or_default();
            voxelize(&s.points, Some(&l), dims)?
        }
    };
    Ok(v.grid)
}

/// Writes `ID.bin_lN` for every `ID.bin` of `voxels` (a prepared sequence: inputs are v1.1 grids of
/// the scans in `scans`), for every count of [`LAYER_COUNTS`]. Refuses a frame whose all-layer
/// voxelization is not (within [`MAX_DIFFERING`]) its `.bin`: the variants would then not be the same scan's. Skips a folder
/// already done (its `.layers_complete` marker).
pub fn write_variants(scans: &Sequence, voxels: &Path, dims: GridDims) -> Result<usize> {
    let marker = voxels.join(".layers_complete");
    if marker.is_file() {
        return Ok(0);
    }
    let ids = frame_ids(voxels)?;
    for id in &ids {
        let scan = scans.scan(id);
        let points = read_scan(&scan)?;
        let labels = read_point_labels(&scans.point_labels(id), points.len())?;
        let have = read_packed(&voxels.join(format!("{id}.bin")), dims)?;
        let full = input_grid(&points, &labels, None, dims)?;
        let differ = full.iter().zip(&have).filter(|(a, b)| a != b).count();
        let occupied = have.iter().filter(|&&v| v != 0).count();
        ensure!(
            differ <= MAX_DIFFERING.max(occupied / 1000),
            "{}: voxelizing {} again gives {differ} voxels other than its input grid's {occupied} \
             occupied ones; the fewer-layer inputs would not match it (was the folder built from \
             another scan or release?)",
            voxels.join(format!("{id}.bin")).display(),
            scan.display()
        );
        for n in LAYER_COUNTS {
            let g = input_grid(&points, &labels, Some(n), dims)
                .with_context(|| format!("{} at {n} layers", scan.display()))?;
            write_packed(&voxels.join(format!("{id}.{}", variant_ext(n))), &g, dims)?;
        }
    }
    write_atomic(&marker, b"complete\n")?;
    Ok(ids.len())
}

/// A copy of the evaluation tree `eval_root` (its `sequences`) whose inputs are the frames at
/// `layers` layers and whose ground truth is the very same files (links): what the protocol scores
/// at that count. Built in `dest` once (its `.complete` marker).
pub fn eval_tree(
    eval_root: &Path,
    sequences: &[String],
    layers: usize,
    dest: &Path,
) -> Result<PathBuf> {
    let marker = dest.join(".complete");
    if marker.is_file() {
        return Ok(dest.to_path_buf());
    }
    let ext = variant_ext(layers);
    for seq in sequences {
        let (from, to) = (
            Sequence::in_root(eval_root, seq).voxels(),
            Sequence::in_root(dest, seq).voxels(),
        );
        std::fs::create_dir_all(&to).with_context(|| format!("creating {}", to.display()))?;
        for e in std::fs::read_dir(&from).with_context(|| format!("listing {}", from.display()))? {
            let e = e.with_context(|| format!("listing {}", from.display()))?;
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') || name.contains(".bin") {
                continue;
            }
            let link = to.join(&name);
            if link.symlink_metadata().is_err() {
                let target = std::fs::canonicalize(e.path())
                    .with_context(|| format!("resolving {}", e.path().display()))?;
                std::os::unix::fs::symlink(&target, &link)
                    .with_context(|| format!("linking {}", link.display()))?;
            }
        }
        for id in frame_ids(&from)? {
            let variant = from.join(format!("{id}.{ext}"));
            ensure!(
                variant.is_file(),
                "{} is missing: the real frames were prepared before fewer-layer inputs existed; \
                 rerun the job (it adds them) or delete {}",
                variant.display(),
                from.join(".layers_complete").display()
            );
            let bytes = std::fs::read(&variant)
                .with_context(|| format!("reading {}", variant.display()))?;
            write_atomic(&to.join(format!("{id}.bin")), &bytes)?;
        }
    }
    write_atomic(&marker, b"complete\n")?;
    Ok(dest.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::formats::voxel::read_packed;

    /// A scan of `rings` rings, top first, each a full azimuth sweep over a flat floor and a wall.
    fn scan(rings: usize) -> (Vec<[f32; 4]>, Vec<u32>) {
        let mut pts = Vec::new();
        for r in 0..rings {
            let el = (2.0 - 26.8 * r as f32 / (rings - 1) as f32).to_radians();
            for j in 0..720 {
                let az = std::f32::consts::TAU * (j as f32 + 0.5) / 720.0;
                // The wall ahead at 20 m, or the floor 1.73 m below the sensor.
                let d = if el < -0.087 { -1.73 / el.sin() } else { 20.0 };
                let d = d.min(40.0);
                pts.push([
                    d * el.cos() * az.cos(),
                    d * el.cos() * az.sin(),
                    d * el.sin(),
                    0.5,
                ]);
            }
        }
        let labels = vec![40u32; pts.len()]; // road
        (pts, labels)
    }

    #[test]
    fn variants_thin_the_input_and_the_eval_tree_keeps_the_truth() {
        let dims = GridDims::SEMANTIC_KITTI;
        let tmp = tempfile::tempdir().unwrap();
        let seq = Sequence::in_root(tmp.path(), "00");
        std::fs::create_dir_all(seq.velodyne()).unwrap();
        std::fs::create_dir_all(seq.labels()).unwrap();
        std::fs::create_dir_all(seq.voxels()).unwrap();
        let (pts, labels) = scan(64);
        let raw: Vec<u8> = pts.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(seq.scan("000000"), raw).unwrap();
        let lab: Vec<u8> = labels.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(seq.point_labels("000000"), lab).unwrap();
        let full = input_grid(&pts, &labels, None, dims).unwrap();
        write_packed(&seq.voxel_file("000000", "bin"), &full, dims).unwrap();
        std::fs::write(seq.voxel_file("000000", "label"), b"truth").unwrap();

        assert_eq!(write_variants(&seq, &seq.voxels(), dims).unwrap(), 1);
        let occupied = |g: &[u8]| g.iter().filter(|&&v| v != 0).count();
        let mut last = occupied(&full);
        assert!(last > 0);
        for n in LAYER_COUNTS {
            let g = read_packed(&seq.voxel_file("000000", &variant_ext(n)), dims).unwrap();
            let o = occupied(&g);
            assert!(
                o < last,
                "{n} layers: {o} occupied voxels, not fewer than {last}"
            );
            assert!(
                g.iter().zip(&full).all(|(&v, &f)| v <= f),
                "{n} layers add a voxel"
            );
            last = o;
        }
        // Done once.
        assert_eq!(write_variants(&seq, &seq.voxels(), dims).unwrap(), 0);

        let dest = tmp.path().join("l16");
        eval_tree(tmp.path(), &["00".into()], 16, &dest).unwrap();
        let t = Sequence::in_root(&dest, "00");
        assert_eq!(
            std::fs::read(t.voxel_file("000000", "bin")).unwrap(),
            std::fs::read(seq.voxel_file("000000", "bin_l16")).unwrap()
        );
        assert_eq!(
            std::fs::read(t.voxel_file("000000", "label")).unwrap(),
            b"truth"
        );
        assert!(!t.voxel_file("000000", "bin_l32").exists());
    }

    #[test]
    fn a_folder_from_another_scan_is_refused() {
        let dims = GridDims::SEMANTIC_KITTI;
        let tmp = tempfile::tempdir().unwrap();
        let seq = Sequence::in_root(tmp.path(), "00");
        for d in [seq.velodyne(), seq.labels(), seq.voxels()] {
            std::fs::create_dir_all(d).unwrap();
        }
        let (pts, labels) = scan(64);
        let raw: Vec<u8> = pts.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(seq.scan("000000"), raw).unwrap();
        let lab: Vec<u8> = labels.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(seq.point_labels("000000"), lab).unwrap();
        write_packed(&seq.voxel_file("000000", "bin"), &vec![0; dims.len()], dims).unwrap();
        let e = write_variants(&seq, &seq.voxels(), dims).unwrap_err();
        assert!(
            format!("{e:#}").contains("other than its input grid"),
            "{e:#}"
        );
        assert!(!seq.voxels().join(".layers_complete").exists());
    }
}
