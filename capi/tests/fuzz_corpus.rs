//! Replays the committed corpus of the fuzz target `capi_pointcloud2` (fuzz/corpus/) through the
//! entry it calls, on the stable toolchain: the C side of `lmsc_complete_points` must take every
//! seed and every past crash input without a panic.

use lmsc::fuzzing::pointcloud2;
use std::path::{Path, PathBuf};

fn corpus() -> Vec<(PathBuf, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/capi_pointcloud2");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e} (the committed corpus)", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{}: no seeds", dir.display());
    files
        .into_iter()
        .map(|f| {
            let data = std::fs::read(&f).unwrap();
            (f, data)
        })
        .collect()
}

#[test]
fn the_fuzz_target_calls_this_entry() {
    let target =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/fuzz_targets/capi_pointcloud2.rs");
    let text = std::fs::read_to_string(&target).unwrap();
    assert!(text.contains("lmsc::fuzzing::pointcloud2("));
}

/// The seeds are real clouds the C entry accepts (points of a SemanticKITTI scan), so the fuzzer
/// starts past the checks; the posed one goes through the pose and lands elsewhere.
#[test]
fn every_seed_replays_and_the_real_ones_voxelize() {
    let mut accepted = Vec::new();
    for (file, data) in corpus() {
        if let Some(stats) = pointcloud2(&data) {
            accepted.push((file.file_name().unwrap().to_owned(), stats));
        }
    }
    let get = |name: &str| {
        accepted
            .iter()
            .find(|(f, _)| f.to_str() == Some(name))
            .map(|(_, s)| *s)
            .unwrap_or_else(|| panic!("{name} was refused"))
    };
    let plain = get("xyzi_f32.bin");
    let posed = get("xyzi_posed.bin");
    assert_eq!(plain.points, 32);
    assert!(plain.kept > 0, "{plain:?}");
    assert_eq!(posed.points, 32);
    assert_ne!(
        (plain.kept, plain.occupied, plain.dropped_outside_grid),
        (posed.kept, posed.occupied, posed.dropped_outside_grid),
        "the pose changed nothing"
    );
    assert!(get("xyz_be.bin").kept > 0);
}

/// Inputs a C caller could hand over that the checks must refuse (each would be refused by the
/// real `lmsc_complete_points` with a message): a field name that is not UTF-8, no x field, a
/// pose that is not rigid, data shorter than `row_step * height`.
#[test]
fn hostile_clouds_are_refused() {
    let (_, seed) = corpus()
        .into_iter()
        .find(|(f, _)| f.ends_with("xyzi_f32.bin"))
        .unwrap();
    let mut bad_name = seed.clone();
    bad_name[2] = 0xff; // the first field's name, "x"
    assert!(pointcloud2(&bad_name).is_none());
    let mut no_x = seed.clone();
    no_x[2] = b'w';
    assert!(pointcloud2(&no_x).is_none());
    let (_, posed) = corpus()
        .into_iter()
        .find(|(f, _)| f.ends_with("xyzi_posed.bin"))
        .unwrap();
    let mut skewed = posed.clone();
    // The pose's first double (a rotation entry): after the count byte, 4 fields of a length
    // byte, the name and 9 bytes each, and the 17 header bytes.
    let at = 1 + 4 * (1 + 9) + "xyzintensity".len() + 17;
    skewed[at..at + 8].copy_from_slice(&3.0f64.to_le_bytes());
    assert!(pointcloud2(&skewed).is_none());
    let short = &seed[..seed.len() - 1];
    assert!(pointcloud2(short).is_none());
}
