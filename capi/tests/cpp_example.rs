//! Builds `examples/cpp/lmsc_node.cpp` with the system C++ compiler against `include/lmsc.h` (and
//! `include/lmsc_node.hpp`, shared with ros/lmsc_node) and the cdylib cargo just built, runs it on a
//! real fixture scan laid out as a padded PointCloud2, and checks that its labels equal the Rust
//! engine's byte for byte at the scale its deadline logic chose. Also checks that the header compiles
//! as strict C99, and the C++ helpers header on its own.
//!
//! The compiler is `$CXX` (default `g++`) and `$CC` (default `gcc`); a missing one fails the test.

mod common;

use lmsc_runtime::engine::{Engine, EngineOptions, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::voxelize::voxelize;
use ndarray::ArrayView3;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Where cargo put the `liblmsc.so` of this build: `deps/` beside this test (what `cargo test` builds),
/// else `target/<profile>` (what `cargo build` uplifts).
fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let deps = exe.parent().unwrap().to_path_buf();
    let found = [deps.clone(), deps.parent().unwrap().to_path_buf()]
        .into_iter()
        .find(|d| d.join("liblmsc.so").is_file());
    found.unwrap_or_else(|| panic!("no liblmsc.so in {} or its parent", deps.display()))
}

/// `liblmsc.a` of this build (same places as the cdylib).
fn static_lib() -> PathBuf {
    let a = lib_dir().join("liblmsc.a");
    assert!(a.is_file(), "no {}", a.display());
    a
}

fn run(cmd: &mut Command) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e} (is a C/C++ compiler installed?)"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{text}",
        out.status
    );
    text
}

fn include() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("include")
}

#[test]
fn header_is_strict_c99() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("use.c");
    std::fs::write(
        &src,
        "#include \"lmsc.h\"\nint main(void) { LmscEngineOptions o = lmsc_engine_options_default(); \
         return (int)o.threads + (lmsc_abi_version() == LMSC_ABI_VERSION ? 0 : 1); }\n",
    )
    .unwrap();
    let cc = std::env::var("CC").unwrap_or_else(|_| "gcc".into());
    let lib = lib_dir();
    run(Command::new(&cc)
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"])
        .arg("-I")
        .arg(include())
        .arg(&src)
        .arg("-L")
        .arg(&lib)
        .arg("-llmsc")
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-o")
        .arg(dir.path().join("use")));
    // LD_LIBRARY_PATH at this build's library: cargo's own names target/PROFILE first, where a reused
    // checkout may keep an older liblmsc.so (a RUNPATH loses to it).
    let status = Command::new(dir.path().join("use"))
        .env("LD_LIBRARY_PATH", &lib)
        .status()
        .unwrap();
    assert!(status.success(), "the C program found an ABI mismatch");
}

/// `include/lmsc_node.hpp` (the anytime scale choice and PointCloud2 borrowing that the example and
/// ros/lmsc_node share) on its own, under the example's strict flags: `tests/cpp/node_helpers.cpp` checks
/// the scale sequence for known latencies, which the example's run on a real scan cannot pin down.
#[test]
fn node_helpers_header_chooses_scales_as_documented() {
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("node_helpers");
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "g++".into());
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cpp/node_helpers.cpp");
    run(Command::new(&cxx)
        .args(["-std=c++17", "-Wall", "-Wextra", "-Werror", "-pedantic"])
        .arg("-I")
        .arg(include())
        .arg(&src)
        .arg("-o")
        .arg(&exe));
    let out = run(&mut Command::new(&exe));
    assert!(out.contains("node helpers: ok"), "{out}");
}

#[test]
fn cpp_node_example_matches_the_rust_engine_on_a_real_scan() {
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("lmsc_node");
    let lib = lib_dir();
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "g++".into());
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/cpp/lmsc_node.cpp");
    run(Command::new(&cxx)
        .args([
            "-std=c++17",
            "-O1",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
        ])
        .arg("-I")
        .arg(include())
        .arg(&src)
        .arg("-L")
        .arg(&lib)
        .arg("-llmsc")
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-o")
        .arg(&exe));

    let scan_path = dir.path().join("000000.bin");
    std::fs::write(&scan_path, common::scan_bytes("000000")).unwrap();
    let labels_path = dir.path().join("labels.raw");
    // 4 frames at a 300 ms deadline: it starts at 1:8 and moves finer while its estimate fits, so the
    // scale compared below depends on this machine's speed; every scale must match.
    // g++ may write the rpath as a RUNPATH, which LD_LIBRARY_PATH overrides, and cargo's names
    // target/PROFILE too, where an earlier `cargo build` can have left an older liblmsc.so (it made
    // a reused CI checkout load a runtime that could not read the shipped graphs): this build's only.
    let out = run(Command::new(&exe)
        .env("LD_LIBRARY_PATH", &lib)
        .arg(common::models())
        .arg(&scan_path)
        .args(["300", "4"])
        .arg(&labels_path));
    println!("{out}");
    let hostile = out
        .lines()
        .find(|l| l.starts_with("hostile message"))
        .unwrap_or_default();
    assert!(
        hostile.starts_with("hostile message rejected") && hostile.contains("PointCloud2 row_step"),
        "{out}"
    );
    let last = out
        .lines()
        .rfind(|l| l.starts_with("frame "))
        .unwrap_or_else(|| panic!("no frame line in:\n{out}"));
    let factor: usize = last
        .split("scale 1:")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no scale in {last:?}"));
    let scale = Scale::ALL
        .into_iter()
        .find(|s| s.factor() == factor)
        .unwrap();

    let scan = common::scan("000000");
    let input = voxelize(&scan, None, GridDims::SEMANTIC_KITTI).unwrap();
    let opts = EngineOptions {
        threads: Some(2),
        scales: Some(vec![scale]),
        ..EngineOptions::default()
    };
    let engine = Engine::open_with(common::models(), &opts).unwrap();
    let want = engine
        .complete_one(
            ArrayView3::from_shape(engine.grid().shape(), &input.grid).unwrap(),
            scale,
            Want::LABELS,
        )
        .unwrap();
    let want: Vec<u8> = want.labels.iter().copied().collect();
    let got = std::fs::read(&labels_path).unwrap();
    assert_eq!(got.len(), want.len(), "label grid size at {scale}");
    let differ = got.iter().zip(&want).filter(|(a, b)| a != b).count();
    assert_eq!(differ, 0, "{differ} labels differ at {scale}");
    let occupied = want.iter().filter(|&&c| c != 0).count();
    assert!(occupied > 100);
    assert!(
        last.contains(&format!(" {occupied} voxel centres")),
        "{last:?} should report {occupied} centres"
    );
    assert!(
        last.contains(&format!(
            "{} of {} points kept",
            input.stats.kept,
            scan.len()
        )),
        "{last:?}"
    );
}

/// The same program linked against the static library: one frame at a deadline only 1:8 meets, whose
/// labels must again equal the Rust engine's.
#[test]
fn cpp_node_example_links_the_static_library() {
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("lmsc_node_static");
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "g++".into());
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/cpp/lmsc_node.cpp");
    run(Command::new(&cxx)
        .args(["-std=c++17", "-O1"])
        .arg("-I")
        .arg(include())
        .arg(&src)
        .arg(static_lib())
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(&exe));
    let scan_path = dir.path().join("000005.bin");
    std::fs::write(&scan_path, common::scan_bytes("000005")).unwrap();
    let labels_path = dir.path().join("labels.raw");
    let out = run(Command::new(&exe)
        .arg(common::models())
        .arg(&scan_path)
        .args(["1", "1"])
        .arg(&labels_path));
    assert!(out.contains("frame 0: scale 1:8 "), "{out}");
    let input = voxelize(&common::scan("000005"), None, GridDims::SEMANTIC_KITTI).unwrap();
    let opts = EngineOptions {
        threads: Some(2),
        scales: Some(vec![Scale::S1_8]),
        ..EngineOptions::default()
    };
    let engine = Engine::open_with(common::models(), &opts).unwrap();
    let want = engine
        .complete_one(
            ArrayView3::from_shape(engine.grid().shape(), &input.grid).unwrap(),
            Scale::S1_8,
            Want::LABELS,
        )
        .unwrap();
    let want: Vec<u8> = want.labels.iter().copied().collect();
    assert_eq!(std::fs::read(&labels_path).unwrap(), want);
}
