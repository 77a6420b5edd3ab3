//! `scripts/target_dir.sh` is how every script and build file finds cargo's outputs (the ros group's
//! `liblmsc.so` for ros/test/e2e.sh and ros/lmsc_node/CMakeLists.txt, the binaries for scripts/*.py):
//! it must follow `CARGO_TARGET_DIR` to a folder outside the checkout, and find the very build that
//! runs these tests. The last test keeps those files from naming the checkout's own target folder.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap()
}

/// Runs the helper from `cwd` with `args`, `CARGO_TARGET_DIR` set to `target` (or left as this test
/// run has it when `None`); its one line of output as a path.
fn target_dir(cwd: &Path, target: Option<&str>, triple: Option<&str>, args: &[&str]) -> PathBuf {
    let mut cmd = Command::new("bash");
    cmd.arg(repo().join("scripts/target_dir.sh"))
        .args(args)
        .current_dir(cwd);
    if let Some(t) = target {
        cmd.env("CARGO_TARGET_DIR", t)
            .env_remove("CARGO_BUILD_TARGET_DIR");
    }
    match triple {
        Some(t) => cmd.env("CARGO_BUILD_TARGET", t),
        None => cmd.env_remove("CARGO_BUILD_TARGET"),
    };
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run bash: {e}"));
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(stdout.lines().count(), 1, "{cmd:?} printed {stdout:?}");
    PathBuf::from(stdout.trim_end_matches('\n'))
}

#[test]
fn follows_cargo_target_dir_outside_the_checkout() {
    let elsewhere = tempfile::tempdir().unwrap();
    let tgt = elsewhere.path().canonicalize().unwrap().join("tgt");
    assert!(
        !tgt.starts_with(repo()),
        "{} is inside the checkout",
        tgt.display()
    );
    let t = tgt.to_str().unwrap();
    let root = repo();
    // From the checkout root (as scripts/test.sh runs) and from elsewhere: the same answer.
    for cwd in [root.as_path(), elsewhere.path()] {
        assert_eq!(target_dir(cwd, Some(t), None, &[]), tgt);
        // What ros/test/e2e.sh gives CMake after `cargo build -p lmsc-capi`.
        assert_eq!(
            target_dir(cwd, Some(t), None, &["debug"]),
            tgt.join("debug")
        );
        assert_eq!(target_dir(cwd, Some(t), None, &["dev"]), tgt.join("debug"));
        // What ros/lmsc_node/CMakeLists.txt and the python scripts default to.
        assert_eq!(
            target_dir(cwd, Some(t), None, &["release"]),
            tgt.join("release")
        );
        assert_eq!(
            target_dir(cwd, Some(t), Some("x86_64-unknown-linux-gnu"), &["release"]),
            tgt.join("x86_64-unknown-linux-gnu/release")
        );
        // A relative CARGO_TARGET_DIR is cargo's from the checkout root.
        assert_eq!(
            target_dir(cwd, Some("rel/tgt"), None, &["release"]),
            root.join("rel/tgt/release")
        );
    }
}

/// Without an override from here, the helper names the folder this test binary was built in, whatever
/// CARGO_TARGET_DIR (or cargo config) this `cargo test` runs under: `<target>[/<triple>]/<profile>/deps`.
#[test]
fn finds_the_build_running_this_test() {
    let exe = std::env::current_exe().unwrap().canonicalize().unwrap();
    let profile_dir = exe.parent().unwrap().parent().unwrap();
    let profile = profile_dir.file_name().unwrap().to_str().unwrap();
    let target = real(target_dir(&repo(), None, None, &[]));
    assert!(
        exe.starts_with(&target),
        "this test runs from {}, outside the target directory {} that scripts/target_dir.sh names",
        exe.display(),
        target.display()
    );
    let triple = profile_dir
        .parent()
        .filter(|p| *p != target)
        .and_then(|p| p.file_name())
        .map(|t| t.to_str().unwrap().to_owned());
    let got = target_dir(&repo(), None, triple.as_deref(), &[profile]);
    assert_eq!(real(got), profile_dir);
}

/// `p` with symlinks resolved (as `current_exe` has them) where it exists, else as it is.
fn real(p: PathBuf) -> PathBuf {
    p.canonicalize().unwrap_or(p)
}

#[test]
fn rejects_a_bad_profile_with_a_message() {
    for bad in [&["../x"][..], &["a", "b"], &[""]] {
        let out = Command::new("bash")
            .arg(repo().join("scripts/target_dir.sh"))
            .args(bad)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{bad:?}");
        assert!(out.stdout.is_empty(), "{bad:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("target_dir.sh") || err.contains("usage"),
            "{err}"
        );
    }
}

/// Spellings of "the checkout's own target folder" that ignore CARGO_TARGET_DIR.
const FIXED: [&str; 5] = [
    "target/release",
    "target/debug",
    "target/ros",
    "$root/target",
    "./target",
];

fn files_under(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if p.is_dir() {
            // CMake's build folder (ros/lmsc_node/build) and caches are outputs, not sources.
            if !matches!(name.as_str(), "build" | "__pycache__") {
                files_under(&p, out);
            }
        } else if !name.ends_with(".png") {
            out.push(p);
        }
    }
}

/// Every script, build file and doc that points at a build output goes through cargo
/// (scripts/target_dir.sh); one that names the checkout's `target/...` breaks under CARGO_TARGET_DIR.
#[test]
fn no_script_or_build_file_names_the_checkouts_target_folder() {
    let root = repo();
    let mut files = vec![
        root.join("README.md"),
        root.join("ARCHITECTURE.md"),
        root.join(".ci/run"),
    ];
    for d in ["scripts", "ros", "deploy", "capi/examples"] {
        files_under(&root.join(d), &mut files);
    }
    assert!(files.len() > 10, "only {files:?}");
    let mut hits = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f)
            .unwrap_or_else(|e| panic!("cannot read {}: {e}", f.display()));
        for (i, line) in text.lines().enumerate() {
            if FIXED.iter().any(|s| line.contains(s)) {
                hits.push(format!("{}:{}: {line}", f.display(), i + 1));
            }
        }
    }
    assert!(
        hits.is_empty(),
        "these name the checkout's target folder; ask scripts/target_dir.sh instead:\n{}",
        hits.join("\n")
    );
}
