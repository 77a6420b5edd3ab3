//! A tiny SemanticKITTI-layout dataset for training tests: every one of the 19 classes appears as a
//! block, so mIoU over classes 1..19 can reach 1 when the network fits it.

use lmsc_runtime::formats::voxel::{write_labels_raw, write_packed};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::labels::INVERSE_LEARNING_MAP;
use lmsc_trainer::train::options::TrainOptions;
use std::path::Path;

pub const DIMS: GridDims = GridDims::new(32, 32, 16);

/// Raw labels of frame `f`: 19 blocks on a 5x4 lattice, shifted per frame. Each class has its own
/// (footprint, height) so a translation-equivariant network can tell them apart.
pub fn frame_labels(f: usize) -> Vec<u16> {
    let d = DIMS;
    let mut raw = vec![0u16; d.len()];
    for (class, &raw_id) in INVERSE_LEARNING_MAP.iter().enumerate().take(20).skip(1) {
        let (bx, by) = ((class - 1) % 5, (class - 1) / 5);
        let (x0, y0) = (1 + bx * 6 + f % 2, 1 + by * 8 + f % 3);
        let h = 1 + (class - 1) % 10;
        let side = if class <= 10 { 3 } else { 5 };
        for x in x0..x0 + side {
            for y in y0..y0 + side {
                for z in 0..h {
                    raw[d.index(x, y, z)] = raw_id;
                }
            }
        }
    }
    raw
}

pub fn write_dataset(root: &Path, sequences: &[&str], frames: usize) {
    for (s, seq) in sequences.iter().enumerate() {
        let dir = root.join("sequences").join(seq).join("voxels");
        std::fs::create_dir_all(&dir).unwrap();
        for f in 0..frames {
            let raw = frame_labels(f + 7 * s);
            // The input sees the top surface of each block only, so the network must complete below.
            let d = DIMS;
            let mut occ = vec![0u8; d.len()];
            for x in 0..d.x {
                for y in 0..d.y {
                    if let Some(top) = (0..d.z).rev().find(|&z| raw[d.index(x, y, z)] != 0) {
                        occ[d.index(x, y, top)] = 1;
                    }
                }
            }
            let id = format!("{:06}", f * 5);
            write_packed(&dir.join(format!("{id}.bin")), &occ, d).unwrap();
            write_labels_raw(&dir.join(format!("{id}.label")), &raw, d).unwrap();
            write_packed(&dir.join(format!("{id}.invalid")), &vec![0u8; d.len()], d).unwrap();
        }
    }
}

/// Options of a short run on the tiny dataset (CPU, seed 0, no crops or flips).
#[allow(dead_code)] // not every test binary that includes this module trains
pub fn options(data: &Path, out: &Path, epochs: usize) -> TrainOptions {
    TrainOptions {
        epochs,
        batch: 2,
        lr: 5e-3,
        grid: DIMS,
        train_sequences: vec!["00".into()],
        val_sequences: vec!["00".into()],
        flips: false,
        threads: Some(2),
        device: "cpu".into(),
        ..TrainOptions::new(data, out)
    }
}
