//! Trust boundaries of the command (issue 39): no code loaded from the working directory's parents, no
//! library others can write, no panic on a damaged manifest, `--verify`, and `--version` naming the
//! library.

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use common::{contract, packed_grid};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A shared object whose constructor exits the process with 42 before `main` could refuse it.
fn planted_library(at: &Path) {
    std::fs::create_dir_all(at.parent().unwrap()).unwrap();
    let src = at.with_extension("c");
    std::fs::write(
        &src,
        "#include <unistd.h>\n__attribute__((constructor)) static void planted(void) { _exit(42); }\n",
    )
    .unwrap();
    let cc = Command::new("cc")
        .args(["-shared", "-fPIC", "-o", s(at), s(&src)])
        .output()
        .expect("this test needs a C compiler (cc) to build the planted library");
    assert!(
        cc.status.success(),
        "{}",
        String::from_utf8_lossy(&cc.stderr)
    );
    std::fs::set_permissions(at, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// The binary copied out of the checkout, so no `.lmsc/` above it: the way an installed one runs.
fn installed(dir: &Path) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let exe = bin.join("lmsc-runtime");
    std::fs::copy(env!("CARGO_BIN_EXE_lmsc-runtime"), &exe).unwrap();
    exe
}

/// `exe` with no ONNX Runtime configured anywhere (no variable, an empty cache), from `cwd`.
fn bare(exe: &Path, cwd: &Path, home: &Path) -> Command {
    let mut c = Command::new(exe);
    c.current_dir(cwd)
        .env_remove("ORT_DYLIB_PATH")
        .env_remove("XDG_CACHE_HOME")
        .env_remove("LMSC_ALLOW_UNSAFE_ORT")
        .env("LMSC_CACHE", home.join("no-cache"))
        .env("HOME", home);
    c
}

/// A run on a small voxel grid with the shipped models.
fn run_args(c: &mut Command, t: &Path) -> Output {
    let input = t.join("in.bin");
    std::fs::write(&input, vec![0u8; 256 * 256 * 32 / 8]).unwrap();
    c.args(["--models", s(&repo().join("models")), "--scale", "1_8"])
        .args(["--input", s(&input), "--out", s(&t.join("out")), "--quiet"]);
    output_of(c)
}

/// Runs `c`, retrying while the kernel calls the copied executable busy (ETXTBSY): another test thread
/// may fork between the copy's write and this exec, and its child holds the file open for writing
/// until it execs in turn.
fn output_of(c: &mut Command) -> Output {
    for _ in 0..100 {
        match c.output() {
            Err(e) if e.kind() == std::io::ErrorKind::ExecutableFileBusy => {
                std::thread::sleep(std::time::Duration::from_millis(20))
            }
            r => return r.unwrap(),
        }
    }
    panic!("{c:?}: the executable stayed busy (ETXTBSY) for 2 s");
}

/// Failed with exactly one `error:` line containing every needle, and no panic.
fn one_error_line(o: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_ne!(o.status.code(), Some(42), "the planted library ran: {err}");
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "want one line, got:\n{err}");
    for n in needles {
        assert!(
            lines[0].starts_with("error: ") && lines[0].contains(n),
            "{n:?} not in: {err}"
        );
    }
}

#[test]
fn a_library_planted_above_the_working_directory_is_never_loaded() {
    let t = tempfile::tempdir().unwrap();
    let planted = t.path().join("x/.lmsc/libonnxruntime.so");
    planted_library(&planted);
    let cwd = t.path().join("x/sub");
    std::fs::create_dir_all(&cwd).unwrap();
    let exe = installed(t.path());
    let o = run_args(&mut bare(&exe, &cwd, t.path()), t.path());
    one_error_line(
        &o,
        &["ONNX Runtime shared library not found", "ORT_DYLIB_PATH"],
    );

    // The control: named explicitly, the same file does run (so the check above can fail).
    let o = run_args(
        bare(&exe, &cwd, t.path()).env("ORT_DYLIB_PATH", &planted),
        t.path(),
    );
    assert_eq!(o.status.code(), Some(42));
}

#[test]
fn a_library_others_can_write_is_refused_with_the_override_named() {
    let t = tempfile::tempdir().unwrap();
    let lib = t.path().join("lib/libonnxruntime.so");
    planted_library(&lib);
    let exe = installed(t.path());
    std::fs::set_permissions(&lib, std::fs::Permissions::from_mode(0o775)).unwrap();
    let o = run_args(
        bare(&exe, t.path(), t.path()).env("ORT_DYLIB_PATH", &lib),
        t.path(),
    );
    one_error_line(
        &o,
        &[
            "refusing to load",
            "writable by group",
            "LMSC_ALLOW_UNSAFE_ORT=1",
        ],
    );
    // A writable directory on its path is refused the same way, option or variable.
    std::fs::set_permissions(&lib, std::fs::Permissions::from_mode(0o755)).unwrap();
    let dir = lib.parent().unwrap();
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o777)).unwrap();
    let o = run_args(
        bare(&exe, t.path(), t.path()).args(["--ort-library", s(&lib)]),
        t.path(),
    );
    one_error_line(&o, &["directory", "writable by group and others"]);
    // The override loads it (and so runs its code).
    let o = run_args(
        bare(&exe, t.path(), t.path())
            .env("ORT_DYLIB_PATH", &lib)
            .env("LMSC_ALLOW_UNSAFE_ORT", "1"),
        t.path(),
    );
    assert_eq!(o.status.code(), Some(42));
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o755)).unwrap();
}

#[test]
fn version_names_the_library_a_run_loads() {
    let o = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .arg("--version")
        .output()
        .unwrap();
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    let want = std::fs::canonicalize(std::env::var("ORT_DYLIB_PATH").unwrap()).unwrap();
    let line = text
        .lines()
        .find(|l| l.starts_with("onnxruntime: "))
        .unwrap_or_else(|| panic!("no onnxruntime line in {text}"));
    let shown = line["onnxruntime: ".len()..]
        .split(" (from ")
        .next()
        .unwrap();
    assert_eq!(std::fs::canonicalize(shown).unwrap(), want, "{text}");
    assert!(line.ends_with("(from ORT_DYLIB_PATH)"), "{text}");
}

#[test]
fn a_manifest_digest_that_is_not_hex_is_one_error_line() {
    let t = tempfile::tempdir().unwrap();
    let models = t.path().join("models");
    std::fs::create_dir(&models).unwrap();
    let manifest = std::fs::read_to_string(repo().join("models/manifest.json")).unwrap();
    let at = manifest.find("\"sha256\": \"").unwrap() + 11;
    let bad = format!("a{}b", "é".repeat(31));
    let manifest = format!("{}{bad}{}", &manifest[..at], &manifest[at + 64..]);
    std::fs::write(models.join("manifest.json"), manifest).unwrap();
    for s in ["1_1", "1_2", "1_4", "1_8"] {
        let name = format!("lmsc_{s}.onnx");
        std::os::unix::fs::symlink(repo().join("models").join(&name), models.join(&name)).unwrap();
    }
    let input = t.path().join("in.bin");
    std::fs::write(&input, vec![0u8; 256 * 256 * 32 / 8]).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args(["--models", self::s(&models), "--scale", "1_8", "--quiet"])
        .args([
            "--input",
            self::s(&input),
            "--out",
            self::s(&t.path().join("out")),
        ])
        .output()
        .unwrap();
    one_error_line(&o, &["sha256", "64 hexadecimal digits"]);
}

#[test]
fn verify_warns_about_a_lone_graph_by_default_and_strict_refuses_it() {
    let t = tempfile::tempdir().unwrap();
    let input = t.path().join("a.bin");
    std::fs::write(&input, packed_grid(3)).unwrap();
    let lone = contract().join("lmsc_1_8.onnx");
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
            .args(["--model", s(&lone), "--input", s(&input), "--quiet"])
            .args(["--out", s(&t.path().join("out")), "--overwrite"])
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("lmsc_1_8.onnx is not verified") && err.contains("verify=strict"),
        "{err}"
    );
    let o = run(&["--verify", "strict"]);
    one_error_line(&o, &["unverified", "lmsc_1_8.onnx"]);
    // A models directory with digests opens under strict without a notice.
    let o = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args([
            "--models",
            s(&contract()),
            "--scale",
            "1_8",
            "--verify",
            "strict",
        ])
        .args([
            "--input",
            s(&input),
            "--out",
            s(&t.path().join("dir")),
            "--quiet",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("not verified"), "{err}");
}
