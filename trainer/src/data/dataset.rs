//! A SemanticKITTI-layout dataset: `ROOT/sequences/NN/voxels/FRAME.{bin,label,invalid}`, sequences
//! chosen by name (not by position as the reference loader does).

use anyhow::{bail, Context, Result};
use lmsc_runtime::formats::voxel::{self, Release};
use lmsc_runtime::grid::{GridDims, Scale, IGNORE_LABEL, NUM_CLASSES};
use lmsc_runtime::kitti::{self, Sequence};
use lmsc_runtime::{labels, pooling};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// SemanticKITTI's split (lmscnet.md Appendix A).
pub const TRAIN_SEQUENCES: [&str; 10] =
    ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"];
pub const VAL_SEQUENCES: [&str; 1] = ["08"];

#[derive(Clone, Debug)]
pub struct Frame {
    pub sequence: String,
    pub id: String,
    /// The sequence folder whose `voxels/` holds the frame's files.
    pub folder: Sequence,
}

impl Frame {
    /// `voxels/ID.EXT` (`bin`, `label`, `invalid`).
    pub fn path(&self, ext: &str) -> PathBuf {
        self.folder.voxel_file(&self.id, ext)
    }

    /// The coarse ground truth beside it, `voxels/ID.EXT_1_X`.
    fn scaled(&self, ext: &str, scale: Scale) -> PathBuf {
        self.folder
            .voxels()
            .join(voxel::scaled_name(&self.id, ext, scale))
    }
}

/// One training sample in file layout (x, y, z): occupancy 0/1 and labels 0..K-1 / 255 per scale
/// (finest first, as `Scale::ALL`), invalid voxels already set to 255.
#[derive(Clone, Debug)]
pub struct Sample {
    pub dims: GridDims,
    pub occupancy: Vec<u8>,
    pub labels: Vec<Vec<u8>>,
}

#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub dims: GridDims,
    pub release: Release,
    pub frames: Vec<Frame>,
    /// Where frames of a mixed-in second dataset begin (training sets only).
    pub mix_start: Option<usize>,
    /// For the caller to print: e.g. that the files look like v1.0 ones read as v1.1.
    pub notice: Option<String>,
}

/// Set once a cache write failed, so the warning is printed once per process.
static CACHE_WARNED: AtomicBool = AtomicBool::new(false);

impl Dataset {
    /// Lists the labelled frames of the given sequences, checking that every input has its
    /// `.label` and `.invalid` beside it.
    pub fn open(
        root: &Path,
        sequences: &[String],
        dims: GridDims,
        release: Release,
    ) -> Result<Dataset> {
        if !kitti::is_tree(root) {
            bail!(
                "{} has no sequences/ directory: expected a SemanticKITTI layout ROOT/sequences/NN/voxels/ \
                 (make one with `trainer synth --out ROOT`)",
                root.display()
            );
        }
        let mut frames = Vec::new();
        for seq in sequences {
            let folder = Sequence::in_root(root, seq);
            let dir = folder.voxels();
            let entries = std::fs::read_dir(&dir)
                .with_context(|| format!("sequence {seq}: cannot read {}", dir.display()))?;
            let mut names: Vec<String> = Vec::new();
            for e in entries {
                let e = e.with_context(|| format!("listing {}", dir.display()))?;
                names.push(e.file_name().to_string_lossy().into_owned());
            }
            names.sort();
            let has = |n: &str| names.binary_search_by(|x| x.as_str().cmp(n)).is_ok();
            let mut ids: Vec<String> = names
                .iter()
                .filter_map(|n| n.strip_suffix(".bin"))
                .map(String::from)
                .collect();
            ids.sort();
            let labelled = names.iter().filter(|n| n.ends_with(".label")).count();
            for id in &ids {
                for ext in ["label", "invalid"] {
                    if !has(&format!("{id}.{ext}")) {
                        bail!(
                            "{}: {id}.bin has no {id}.{ext} beside it ({} inputs, {labelled} labels): \
                             every training frame needs .bin, .label and .invalid",
                            dir.display(),
                            ids.len()
                        );
                    }
                }
                frames.push(Frame {
                    sequence: seq.clone(),
                    id: id.clone(),
                    folder: folder.clone(),
                });
            }
            if ids.len() != labelled {
                bail!(
                    "{}: {} .bin inputs but {labelled} .label files",
                    dir.display(),
                    ids.len()
                );
            }
        }
        if frames.is_empty() {
            bail!(
                "no frames in {} for sequences {sequences:?}",
                root.join(kitti::SEQUENCES).display()
            );
        }
        // The release signature on the first frames of every sequence (`.bin` and `.invalid`).
        let mut sig = voxel::ReleaseSignature::default();
        for seq in sequences {
            for f in frames.iter().filter(|f| &f.sequence == seq).take(4) {
                sig.observe_files(&[f.path("bin"), f.path("invalid")], dims);
            }
        }
        let notice = sig.notice(release, &format!("frames of {}", root.display()));
        Ok(Dataset {
            root: root.to_path_buf(),
            dims,
            release,
            frames,
            mix_start: None,
            notice,
        })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Voxel count per class (0..19) of the valid 1:1 voxels of `frames` (each counted once).
    pub fn class_counts(&self, frames: &[Frame]) -> Result<[u64; NUM_CLASSES]> {
        let mut counts = [0u64; NUM_CLASSES];
        let mut seen = std::collections::HashSet::new();
        for f in frames.iter().filter(|f| seen.insert(f.path("label"))) {
            let mut raw = voxel::read_labels_raw(&f.path("label"), self.dims)?;
            self.release.to_v11(&mut raw);
            let mut invalid = voxel::read_packed(&f.path("invalid"), self.dims)?;
            self.release.to_v11(&mut invalid);
            for (&r, &i) in raw.iter().zip(&invalid) {
                let c = labels::remap(r);
                if i == 0 && (c as usize) < NUM_CLASSES {
                    counts[c as usize] += 1;
                }
            }
        }
        Ok(counts)
    }

    /// Reads one frame. Coarse labels come from `.label_1_X` / `.invalid_1_X` when present; otherwise
    /// they are majority-pooled from 1:1 and cached beside the inputs (when the directory is writable).
    pub fn load(&self, index: usize) -> Result<Sample> {
        let frame = &self.frames[index];
        let dims = self.dims;
        let occupancy = voxel::read_occupancy(&frame.path("bin"), dims, self.release)?;
        let mut raw = voxel::read_labels_raw(&frame.path("label"), dims)?;
        self.release.to_v11(&mut raw);
        let mut invalid = voxel::read_packed(&frame.path("invalid"), dims)?;
        self.release.to_v11(&mut invalid);
        let mut fine = labels::remap_slice(&raw);
        for (l, &inv) in fine.iter_mut().zip(&invalid) {
            if inv != 0 {
                *l = IGNORE_LABEL;
            }
        }
        let mut all = vec![];
        for scale in &Scale::ALL[1..] {
            all.push(self.coarse(frame, &fine, *scale)?);
        }
        all.insert(0, fine);
        Ok(Sample {
            dims,
            occupancy,
            labels: all,
        })
    }

    /// A frame's input at `layers` LiDAR layers ([`super::layers`]), when the dataset has it.
    pub fn load_layers(&self, index: usize, layers: usize) -> Result<Option<Vec<u8>>> {
        let p = self.frames[index].path(&super::layers::variant_ext(layers));
        if !p.is_file() {
            return Ok(None);
        }
        Ok(Some(voxel::read_occupancy(&p, self.dims, self.release)?))
    }

    fn coarse(&self, frame: &Frame, fine: &[u8], scale: Scale) -> Result<Vec<u8>> {
        let cdims = self.dims.at(scale)?;
        let lp = frame.scaled("label", scale);
        let ip = frame.scaled("invalid", scale);
        // Coarse files are v1.1 grids; a v1.0 dataset is pooled from its (shifted-back) 1:1 labels instead.
        let v11 = self.release == Release::V1_1;
        if v11 && lp.is_file() && ip.is_file() {
            let mut l = voxel::read_labels_remapped(&lp, cdims)?;
            let inv = voxel::read_packed(&ip, cdims)?;
            for (l, &i) in l.iter_mut().zip(&inv) {
                if i != 0 {
                    *l = IGNORE_LABEL;
                }
            }
            return Ok(l);
        }
        let pooled = pooling::pool_labels(fine, self.dims, scale)?;
        let invalid: Vec<u8> = pooled.iter().map(|&l| (l == IGNORE_LABEL) as u8).collect();
        if !v11 {
            return Ok(pooled);
        }
        let cached = voxel::write_labels_remapped(&lp, &pooled, cdims)
            .and_then(|_| voxel::write_packed(&ip, &invalid, cdims));
        if let Err(e) = cached {
            if !CACHE_WARNED.swap(true, Ordering::Relaxed) {
                eprintln!("warning: cannot cache pooled labels ({e:#}); pooling them on every load instead");
            }
        }
        Ok(pooled)
    }
}
