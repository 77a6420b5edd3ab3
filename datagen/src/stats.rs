//! `synth-stats`: how a generated (or real) dataset compares with SemanticKITTI: input density, known
//! (not invalid) fraction and the class histogram of the voxel labels after the learning map, beside the
//! reference counts LMSCNet's loss weights come from.

use anyhow::{bail, Context, Result};
use lmsc_runtime::formats::voxel::{read_labels_raw, read_packed};
use lmsc_runtime::grid::{GridDims, NUM_CLASSES};
use lmsc_runtime::kitti;
use lmsc_runtime::labels::{class_name, remap};
use serde::Serialize;
use std::fmt::Write;
use std::path::{Path, PathBuf};

/// SemanticKITTI voxel counts per class, the reference the histogram is compared with.
pub use lmsc_runtime::labels::VOXEL_COUNTS as REFERENCE_COUNTS;

/// The road's learning id (SemanticKITTI raw 40).
const ROAD: usize = 9;

#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct Range {
    pub mean: f64,
    pub min: f64,
    pub max: f64,
}

impl Range {
    fn of(v: &[f64]) -> Range {
        if v.is_empty() {
            return Range::default();
        }
        Range {
            mean: v.iter().sum::<f64>() / v.len() as f64,
            min: v.iter().copied().fold(f64::INFINITY, f64::min),
            max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ClassRow {
    pub class: u8,
    pub name: String,
    /// Valid voxels of this class over all frames.
    pub voxels: u64,
    /// Share of all valid voxels.
    pub share: f64,
    /// SemanticKITTI's share.
    pub reference_share: f64,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DatasetStats {
    pub root: PathBuf,
    pub dims: GridDims,
    pub frames: usize,
    /// Occupied fraction of the grid in the input `.bin`, per frame.
    pub input_occupancy: Range,
    /// Fraction of the grid that is not `.invalid`, per frame.
    pub known_fraction: Range,
    /// Voxels mapped to 255 (outlier, other-structure, other-object, unused ids) among the valid ones.
    pub ignored_voxels: u64,
    pub classes: Vec<ClassRow>,
    /// Share of the road's valid voxels in its most common z layer: 1.0 for a level sensor over flat
    /// ground, ~0.4 in real scans (sensor pitch and roll, road grade and camber).
    pub road_top_layer: f64,
}

/// Every frame with voxel files under `root` (`sequences/*/voxels/FRAME.bin`, with its `.label` and
/// `.invalid`), sorted by sequence, then frame.
fn frames(root: &Path) -> Result<Vec<(kitti::Sequence, String)>> {
    let seqs = kitti::sequences(root).with_context(|| {
        format!(
            "expected a dataset root holding sequences/NN/voxels/ at {}",
            root.display()
        )
    })?;
    let mut out = Vec::new();
    for seq in seqs {
        let vox = seq.voxels();
        if !vox.is_dir() {
            continue;
        }
        let mut names = Vec::new();
        for f in
            std::fs::read_dir(&vox).with_context(|| format!("cannot list {}", vox.display()))?
        {
            let p = f?.path();
            if p.extension().is_some_and(|x| x == "bin") {
                let Some(name) = p.file_stem().and_then(|s| s.to_str()) else {
                    bail!(
                        "{}: the file name is not UTF-8; name frames like 000000.bin",
                        p.display()
                    );
                };
                names.push(name.to_string());
            }
        }
        names.sort();
        out.extend(names.into_iter().map(|n| (seq.clone(), n)));
    }
    if out.is_empty() {
        bail!(
            "no voxel frames under {} (expected sequences/NN/voxels/NNNNNN.bin with .label and .invalid)",
            root.join(kitti::SEQUENCES).display()
        );
    }
    Ok(out)
}

/// Scans a dataset of v1.1 voxel files on grid `dims`.
pub fn dataset_stats(root: &Path, dims: GridDims) -> Result<DatasetStats> {
    let n = dims.len() as f64;
    let mut occupancy = Vec::new();
    let mut known = Vec::new();
    let mut counts = [0u64; NUM_CLASSES];
    let mut ignored = 0u64;
    let mut road_layers = vec![0u64; dims.z];
    let files = frames(root)?;
    for (seq, frame) in &files {
        let input = read_packed(&seq.voxel_file(frame, "bin"), dims)?;
        let invalid = read_packed(&seq.voxel_file(frame, "invalid"), dims)?;
        let labels = read_labels_raw(&seq.voxel_file(frame, "label"), dims)?;
        occupancy.push(input.iter().filter(|&&v| v != 0).count() as f64 / n);
        known.push(invalid.iter().filter(|&&v| v == 0).count() as f64 / n);
        for (i, (&raw, &inv)) in labels.iter().zip(&invalid).enumerate() {
            if inv != 0 {
                continue;
            }
            match remap(raw) as usize {
                c if c < NUM_CLASSES => {
                    counts[c] += 1;
                    if c == ROAD {
                        // Voxel order is [X][Y][Z]: z is the fastest index.
                        road_layers[i % dims.z] += 1;
                    }
                }
                _ => ignored += 1,
            }
        }
    }
    let total: u64 = counts.iter().sum::<u64>().max(1);
    let ref_total: f64 = REFERENCE_COUNTS.iter().sum();
    let classes = (0..NUM_CLASSES)
        .map(|c| ClassRow {
            class: c as u8,
            name: class_name(c as u8).to_string(),
            voxels: counts[c],
            share: counts[c] as f64 / total as f64,
            reference_share: REFERENCE_COUNTS[c] / ref_total,
        })
        .collect();
    Ok(DatasetStats {
        root: root.to_path_buf(),
        dims,
        frames: files.len(),
        input_occupancy: Range::of(&occupancy),
        known_fraction: Range::of(&known),
        ignored_voxels: ignored,
        classes,
        road_top_layer: road_layers.iter().max().copied().unwrap_or(0) as f64
            / road_layers.iter().sum::<u64>().max(1) as f64,
    })
}

impl DatasetStats {
    /// Classes (1..19) with no valid voxel.
    pub fn missing_classes(&self) -> Vec<&str> {
        self.classes
            .iter()
            .skip(1)
            .filter(|c| c.voxels == 0)
            .map(|c| c.name.as_str())
            .collect()
    }

    /// Semantic classes ordered by voxel count, largest first.
    pub fn ranking(&self) -> Vec<&str> {
        let mut rows: Vec<&ClassRow> = self.classes.iter().skip(1).collect();
        rows.sort_by_key(|c| std::cmp::Reverse(c.voxels));
        rows.into_iter().map(|c| c.name.as_str()).collect()
    }

    pub fn table(&self) -> String {
        let mut s = String::new();
        let pct = |r: &Range| {
            format!(
                "mean {:.3}%  min {:.3}%  max {:.3}%",
                r.mean * 100.0,
                r.min * 100.0,
                r.max * 100.0
            )
        };
        let _ = writeln!(
            s,
            "{} frames of {} in {}",
            self.frames,
            self.dims,
            self.root.display()
        );
        let _ = writeln!(
            s,
            "input occupancy: {}   (SemanticKITTI: 0.45-1.1%)",
            pct(&self.input_occupancy)
        );
        let _ = writeln!(s, "known (not invalid): {}", pct(&self.known_fraction));
        let _ = writeln!(s, "ignored (255) valid voxels: {}", self.ignored_voxels);
        let _ = writeln!(
            s,
            "road voxels in their most common z layer: {:.1}%",
            100.0 * self.road_top_layer
        );
        let _ = writeln!(
            s,
            "{:>3} {:<14} {:>12} {:>9} {:>9} {:>6}",
            "id", "class", "voxels", "share%", "ref%", "ratio"
        );
        for c in &self.classes {
            let ratio = if c.reference_share > 0.0 {
                c.share / c.reference_share
            } else {
                0.0
            };
            let _ = writeln!(
                s,
                "{:>3} {:<14} {:>12} {:>9.4} {:>9.4} {:>6.2}",
                c.class,
                c.name,
                c.voxels,
                c.share * 100.0,
                c.reference_share * 100.0,
                ratio
            );
        }
        let _ = writeln!(
            s,
            "largest classes: {}",
            self.ranking()[..5.min(self.ranking().len())].join(", ")
        );
        let missing = self.missing_classes();
        if !missing.is_empty() {
            let _ = writeln!(s, "missing classes: {}", missing.join(", "));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn road_id_names_the_road() {
        assert_eq!(class_name(ROAD as u8), "road");
    }

    /// Road voxels 3 in layer 1 and 1 in layer 2 (one more, invalid, in layer 3 is not counted):
    /// the most common layer holds 3 of 4.
    #[test]
    fn road_top_layer_counts_valid_road_voxels_by_z() {
        use lmsc_runtime::formats::voxel::{write_labels_raw, write_packed};
        let dims = GridDims::new(8, 8, 4);
        let dir = tempfile::tempdir().unwrap();
        let seq = kitti::Sequence::in_root(dir.path(), "00");
        std::fs::create_dir_all(seq.voxels()).unwrap();
        let at = |x: usize, y: usize, z: usize| (x * 8 + y) * 4 + z;
        let mut labels = vec![0u16; dims.len()];
        let mut invalid = vec![0u8; dims.len()];
        for (x, y, z) in [(0, 0, 1), (1, 0, 1), (2, 0, 1), (3, 0, 2), (4, 0, 3)] {
            labels[at(x, y, z)] = 40;
        }
        invalid[at(4, 0, 3)] = 1;
        let file = |ext| seq.voxel_file("000000", ext);
        write_packed(&file("bin"), &vec![0u8; dims.len()], dims).unwrap();
        write_packed(&file("invalid"), &invalid, dims).unwrap();
        write_labels_raw(&file("label"), &labels, dims).unwrap();
        let s = dataset_stats(dir.path(), dims).unwrap();
        assert!(
            (s.road_top_layer - 0.75).abs() < 1e-12,
            "{}",
            s.road_top_layer
        );
    }
}
