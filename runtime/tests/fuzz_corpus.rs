//! Replays the committed fuzz corpus (fuzz/corpus/TARGET/) through the entry functions the fuzz
//! targets call (`lmsc_runtime::fuzzing`), on the stable toolchain: every seed and every past crash
//! input must come back without a panic. `scripts/fuzz.sh` runs the fuzzer itself (nightly).

use std::path::{Path, PathBuf};

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

fn inputs(target: &str) -> Vec<PathBuf> {
    let dir = fuzz_dir().join("corpus").join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e} (the committed corpus)", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{}: no seeds", dir.display());
    files
}

#[test]
fn every_runtime_target_replays_its_corpus() {
    let mut total = 0;
    for (name, entry) in lmsc_runtime::fuzzing::TARGETS {
        let target = fuzz_dir().join("fuzz_targets").join(format!("{name}.rs"));
        let text = std::fs::read_to_string(&target).unwrap_or_else(|e| {
            panic!(
                "{}: {e}: each entry needs its fuzz target",
                target.display()
            )
        });
        assert!(
            text.contains(&format!("lmsc_runtime::fuzzing::{name}(")),
            "{} does not call lmsc_runtime::fuzzing::{name}",
            target.display()
        );
        for file in inputs(name) {
            let data = std::fs::read(&file).unwrap();
            entry(&data).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            total += 1;
        }
    }
    eprintln!("replayed {total} corpus inputs");
}

/// The seeds are real files the readers accept: the replay exercises the parsers' success paths too.
#[test]
fn real_seeds_parse() {
    let read = |t: &str, f: &str| std::fs::read(fuzz_dir().join("corpus").join(t).join(f)).unwrap();
    let pcd = read("pcd", "binary_compressed.pcd");
    let points = lmsc_runtime::formats::pcd::parse_pcd(&pcd).unwrap();
    assert_eq!(points.len(), 16);
    assert_eq!(
        points,
        lmsc_runtime::formats::pcd::parse_pcd(&read("pcd", "binary.pcd")).unwrap()
    );
    let spec = read("native_spec", "golden_one_branch.json");
    let spec =
        lmsc_runtime::native::NativeSpec::parse(std::str::from_utf8(&spec).unwrap()).unwrap();
    assert!(spec.unsupported().is_none());
}
