//! The real training and evaluation frames from the shared SemanticKITTI mini set (shared-data group:
//! ignored by a plain `cargo test`, run by `scripts/test.sh` with `-- --ignored` when `../shared` is
//! there; a missing file fails).

use lmsc_runtime::formats::voxel::read_labels_raw;
use lmsc_runtime::grid::GridDims;
use lmsc_trainer::data::real::{density_table, prepare, RealOptions};
use std::path::{Path, PathBuf};

fn shared() -> PathBuf {
    std::env::var_os("LMSC_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
}

#[test]
#[ignore = "shared-data group: needs ../shared/data/semantickitti-mini (scripts/test.sh runs it when present)"]
fn mini_set_makes_dense_training_frames_and_semantickitti_eval_frames() {
    let src = shared().join("data/semantickitti-mini");
    assert!(src.join("unpack.sh").is_file(), "missing {}", src.display());
    let work = tempfile::tempdir().unwrap();
    let real = prepare(&src, work.path(), &RealOptions::default(), false).unwrap();
    assert_eq!(real.sequences.len(), 10);
    assert!(
        !real.sequences.iter().any(|s| s == "08"),
        "08 is the validation split"
    );
    let count = |root: &Path, ext: &str| -> usize {
        real.sequences
            .iter()
            .map(|s| {
                std::fs::read_dir(root.join("sequences").join(s).join("voxels"))
                    .unwrap()
                    .filter(|e| {
                        e.as_ref()
                            .unwrap()
                            .path()
                            .extension()
                            .is_some_and(|x| x == ext)
                    })
                    .count()
            })
            .sum()
    };
    assert_eq!(
        count(&real.train_root, "label"),
        100,
        "every scan is a training anchor"
    );
    assert_eq!(
        count(&real.eval_root, "label"),
        20,
        "frames 0 and 5 of each sequence"
    );
    println!("{}", density_table(&real.density));
    assert_eq!(real.density.len(), 20);
    for d in &real.density {
        let official = d
            .official
            .expect("the mini set has the official .invalid of frames 0 and 5");
        // Fewer scans than the official 71 see less: the known share is below the official one, except
        // where the official aggregate's extra occupied voxels hide more than our 10 scans do (09).
        assert!(d.future_only < official + 0.06, "{d:?}");
        if d.frame == "000000" {
            // No scan before frame 0: its training and evaluation targets are the same.
            assert_eq!(d.occupied_past_and_future, d.occupied_future_only, "{d:?}");
        } else {
            assert!(d.occupied_past_and_future > d.occupied_future_only, "{d:?}");
        }
    }
    let dims = GridDims::SEMANTIC_KITTI;
    let f0 = |root: &Path| {
        read_labels_raw(&root.join("sequences/00/voxels/000000.label"), dims).unwrap()
    };
    assert_eq!(f0(&real.train_root), f0(&real.eval_root));
    // A second call reuses the finished frames.
    let again = prepare(&src, work.path(), &RealOptions::default(), false).unwrap();
    assert_eq!(again.sequences, real.sequences);
}
