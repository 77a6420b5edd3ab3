//! Layer dropout that starts late (`--layer-drop-from`): the epochs before it load exactly what a
//! run without dropout loads, random crops and flips included, and from it on the fewer-layer inputs
//! come in.

mod common;

use common::{write_dataset, DIMS};
use lmsc_runtime::formats::voxel::{write_packed, Release};
use lmsc_trainer::data::dataset::{Dataset, Sample};
use lmsc_trainer::data::layers::{variant_ext, LAYER_COUNTS};
use lmsc_trainer::data::loader::{EpochLoader, LoaderOptions};
use lmsc_trainer::data::sensor::SensorAugment;
use std::sync::Arc;

fn epoch(ds: &Arc<Dataset>, sensor: SensorAugment, epoch: usize) -> Vec<Sample> {
    let opts = LoaderOptions {
        shuffle: true,
        flips: true,
        crop: Some(16),
        crop_candidates: 2,
        sensor,
        seed: 5,
        ..LoaderOptions::default()
    };
    EpochLoader::new(ds.clone(), opts, epoch)
        .flat_map(|b| b.unwrap())
        .collect()
}

#[test]
fn late_layer_dropout_leaves_the_earlier_epochs_as_they_were() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path(), &["00"], 4);
    // Every fewer-layer input is full (a return in every voxel), which no real input is, so a sample
    // that read one shows it whatever its crop and flip.
    let voxels = tmp.path().join("sequences/00/voxels");
    let marker = vec![1u8; DIMS.len()];
    for f in 0..4 {
        for &n in LAYER_COUNTS.iter() {
            let p = voxels.join(format!("{:06}.{}", f * 5, variant_ext(n)));
            write_packed(&p, &marker, DIMS).unwrap();
        }
    }
    let ds = Arc::new(Dataset::open(tmp.path(), &["00".to_string()], DIMS, Release::V1_1).unwrap());
    let none = SensorAugment::default();
    let late = SensorAugment {
        layer_drop: 1.0,
        layer_drop_from: 3,
        ..none
    };
    let full = |s: &[Sample]| {
        s.iter()
            .filter(|x| x.occupancy.iter().all(|&v| v == 1))
            .count()
    };
    for e in [1, 2] {
        let (a, b) = (epoch(&ds, none, e), epoch(&ds, late, e));
        assert_eq!(a.len(), 4);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.occupancy, y.occupancy, "epoch {e}");
            assert_eq!(x.labels, y.labels, "epoch {e}");
        }
        assert_eq!(full(&b), 0, "epoch {e} read a fewer-layer input");
    }
    for e in [3, 4] {
        assert_eq!(
            full(&epoch(&ds, late, e)),
            4,
            "epoch {e}: every sample drops layers"
        );
    }
}
