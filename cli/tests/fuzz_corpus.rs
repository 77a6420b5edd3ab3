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

#[test]
fn every_fuzz_target_has_an_entry_and_a_corpus() {
    let names: Vec<&str> = lmsc_runtime::fuzzing::TARGETS
        .iter()
        .chain(lmsc_cli::fuzzing::TARGETS)
        .map(|(n, _)| *n)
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
