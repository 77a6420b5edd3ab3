//! Replays the bag readers' committed fuzz corpus (fuzz/corpus/bag_*/) through `lmsc_cli::fuzzing`,
//! the functions the fuzz targets call, on the stable toolchain; and checks that every fuzz target
//! calls an entry of the runtime's or the CLI's list, so targets and replay cannot drift apart.

use std::path::{Path, PathBuf};

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

#[test]
fn every_bag_target_replays_its_corpus() {
    for (name, entry) in lmsc_cli::fuzzing::TARGETS {
        let dir = fuzz_dir().join("corpus").join(name);
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            let file = e.unwrap().path();
            let data = std::fs::read(&file).unwrap();
            entry(&data).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            n += 1;
        }
        assert!(n > 0, "{}: no seeds", dir.display());
    }
}

/// Targets whose entry lives in a crate this one does not depend on, and the test there that
/// replays their corpus (and checks the target calls that entry).
const ELSEWHERE: &[(&str, &str)] = &[("capi_pointcloud2", "capi/tests/fuzz_corpus.rs")];

#[test]
fn every_fuzz_target_has_an_entry_and_a_corpus() {
    for (name, test) in ELSEWHERE {
        let path = fuzz_dir().join("..").join(test);
        let text = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{name}: its replay test {}: {e}", path.display()));
        assert!(
            text.contains(&format!("fuzz/corpus/{name}")),
            "{test} does not replay {name}"
        );
    }
    let names: Vec<&str> = lmsc_runtime::fuzzing::TARGETS
        .iter()
        .chain(lmsc_cli::fuzzing::TARGETS)
        .map(|(n, _)| *n)
        .chain(ELSEWHERE.iter().map(|(n, _)| *n))
        .collect();
    let mut found = 0;
    for e in std::fs::read_dir(fuzz_dir().join("fuzz_targets")).unwrap() {
        let path = e.unwrap().path();
        let name = path.file_stem().unwrap().to_str().unwrap().to_string();
        assert!(
            names.contains(&name.as_str()),
            "fuzz target {name} has no entry in a TARGETS list"
        );
        assert!(
            fuzz_dir().join("corpus").join(&name).is_dir(),
            "fuzz target {name} has no corpus"
        );
        found += 1;
    }
    assert_eq!(found, names.len(), "an entry without its fuzz target");
}

/// The `bag_mcap` fuzz target's first finding: a 5 KB file whose schema or channel record declares a
/// string of ~2.2 GB, which `mcap::parse_record` reserved before reading. The reader now slices
/// those records itself and refuses the short string in its own words.
#[test]
fn mcap_string_longer_than_its_record_is_refused_unallocated() {
    let file = fuzz_dir().join("corpus/bag_mcap/oom_string_length.mcap");
    let data: std::sync::Arc<[u8]> = std::fs::read(&file).unwrap().into();
    let err = lmsc_cli::bag::Bag::from_bytes(Path::new("oom.mcap"), data, None, false).unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("oom.mcap is damaged or cut short") && msg.contains("cut short)"),
        "{msg}"
    );
}

/// The `bag_ros1` fuzz target's finding: a 7 KB bag whose chunk header declares ~4 GiB uncompressed,
/// which the `rosbag` crate reserved before decompressing. The reader now refuses it first.
#[test]
fn ros1_chunk_larger_than_its_cap_is_refused_unallocated() {
    let file = fuzz_dir().join("corpus/bag_ros1/oom_chunk_size.bag");
    let err = lmsc_cli::bag::Bag::open(&file, None, false).unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("oom_chunk_size.bag is damaged")
            && msg.contains("more than 256 per stored byte"),
        "{msg}"
    );
}
