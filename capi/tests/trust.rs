//! Trust boundaries of the C API (issue 39): options of another ABI refused before their fields are
//! read, a damaged manifest is an open error (not a panic), unverified graphs refused by default, the
//! loaded library named, and no library loaded from above the working directory.

mod common;

use lmsc::*;
use std::ffi::{CStr, CString};
use std::path::Path;
use std::process::{Command, Output};
use std::ptr::{null, null_mut};

fn last_error() -> String {
    unsafe { CStr::from_ptr(lmsc_last_error()) }
        .to_string_lossy()
        .into_owned()
}

/// Opens `dir` with `options`; the code and message, the engine freed.
fn open(dir: &Path, options: *const LmscEngineOptions) -> (i32, String) {
    let dir = CString::new(dir.to_str().unwrap()).unwrap();
    let mut e = null_mut();
    let code = unsafe { lmsc_engine_open(dir.as_ptr(), options, &mut e) };
    let msg = last_error();
    assert_eq!(code == LMSC_OK, !e.is_null());
    unsafe { lmsc_engine_free(e) };
    (code, msg)
}

#[test]
fn options_of_another_abi_are_refused_before_their_fields_are_read() {
    let dir = common::contract();
    // An ABI 1/2 caller's 32-byte struct: only its first word may be read.
    #[repr(C, align(8))]
    struct Old([u32; 8]);
    let old = Old([32, 2, 1, 0, 0, 1, 0, 0]);
    let (code, msg) = open(&dir, (&old as *const Old).cast());
    assert_eq!(code, LMSC_ERROR_INVALID_ARGUMENT, "{msg}");
    assert!(
        msg.contains("ABI 1 and 2") && msg.contains("lmsc.h"),
        "{msg}"
    );

    let mut o = lmsc_engine_options_default();
    assert_eq!(o.abi_version, LMSC_ABI_VERSION);
    assert_eq!(
        o.verify, LMSC_VERIFY_STRICT,
        "unverified graphs are refused by default"
    );
    o.abi_version = 2;
    let (code, msg) = open(&dir, &o);
    assert_eq!(code, LMSC_ERROR_INVALID_ARGUMENT, "{msg}");
    assert!(msg.contains("abi_version is 2"), "{msg}");

    let mut o = lmsc_engine_options_default();
    o.verify = 7;
    let (code, msg) = open(&dir, &o);
    assert_eq!(code, LMSC_ERROR_INVALID_ARGUMENT, "{msg}");
    assert!(msg.contains("options.verify 7"), "{msg}");

    let mut o = lmsc_engine_options_default();
    assert_eq!(o.gate, LMSC_GATE_AUTO);
    o.gate = 3;
    let (code, msg) = open(&dir, &o);
    assert_eq!(code, LMSC_ERROR_INVALID_ARGUMENT, "{msg}");
    assert!(msg.contains("options.gate 3"), "{msg}");
}

/// ABI 3's 40-byte struct, laid out as an ABI 3 `lmsc.h` declared it (no `gate`).
#[repr(C)]
struct OptionsV3 {
    struct_size: u32,
    abi_version: u32,
    threads: u32,
    sessions_per_graph: u32,
    kernels: u32,
    scales_mask: u32,
    observed: u32,
    verify: u32,
    ort_library: *const std::ffi::c_char,
}

fn v3(abi_version: u32, verify: u32) -> OptionsV3 {
    OptionsV3 {
        struct_size: std::mem::size_of::<OptionsV3>() as u32,
        abi_version,
        threads: 1,
        sessions_per_graph: 1,
        kernels: LMSC_KERNELS_ONNX,
        scales_mask: 0,
        observed: 1,
        verify,
        ort_library: null(),
    }
}

#[test]
fn an_abi_3_caller_still_opens_and_mixed_size_and_version_are_refused() {
    assert_eq!(std::mem::size_of::<OptionsV3>(), 40);
    assert_eq!(std::mem::size_of::<LmscEngineOptions>(), 48);
    let dir = common::contract();
    let (code, msg) = open(
        &dir,
        (&v3(3, LMSC_VERIFY_STRICT) as *const OptionsV3).cast(),
    );
    assert_eq!(code, LMSC_OK, "{msg}");
    // Its fields are read, not defaulted: verify = warn opens a lone graph, strict does not.
    let lone = dir.join("lmsc_1_8.onnx");
    let (code, msg) = open(&lone, (&v3(3, LMSC_VERIFY_WARN) as *const OptionsV3).cast());
    assert_eq!(code, LMSC_OK, "{msg}");
    let (code, msg) = open(
        &lone,
        (&v3(3, LMSC_VERIFY_STRICT) as *const OptionsV3).cast(),
    );
    assert_eq!(code, LMSC_ERROR_OPEN, "{msg}");
    // A 40-byte struct that claims ABI 4 would have its gate read past the caller's memory.
    let (code, msg) = open(&dir, (&v3(LMSC_ABI_VERSION, 0) as *const OptionsV3).cast());
    assert_eq!(code, LMSC_ERROR_INVALID_ARGUMENT, "{msg}");
    assert!(msg.contains("struct_size 40"), "{msg}");
    let mut o = lmsc_engine_options_default();
    o.abi_version = 3;
    let (code, msg) = open(&dir, &o);
    assert_eq!(code, LMSC_ERROR_INVALID_ARGUMENT, "{msg}");
    assert!(
        msg.contains("abi_version is 3 with struct_size 48"),
        "{msg}"
    );
}

#[test]
fn a_manifest_digest_that_is_not_hex_is_an_open_error() {
    let t = tempfile::tempdir().unwrap();
    let src = common::contract();
    for s in ["1_1", "1_2", "1_4", "1_8"] {
        let name = format!("lmsc_{s}.onnx");
        std::os::unix::fs::symlink(src.join(&name), t.path().join(&name)).unwrap();
    }
    let m = std::fs::read_to_string(src.join("manifest.json")).unwrap();
    let at = m.find("\"sha256\": \"").unwrap() + 11;
    let m = format!("{}a{}b{}", &m[..at], "é".repeat(31), &m[at + 64..]);
    std::fs::write(t.path().join("manifest.json"), m).unwrap();
    let (code, msg) = open(t.path(), null());
    assert_eq!(code, LMSC_ERROR_OPEN, "{msg}");
    assert!(!msg.contains("internal error"), "{msg}");
    assert!(
        msg.contains("64 hexadecimal digits") && !msg.contains('\n'),
        "{msg}"
    );
}

#[test]
fn unverified_graphs_are_refused_unless_asked_and_the_library_is_named() {
    let lone = common::contract().join("lmsc_1_8.onnx");
    let (code, msg) = open(&lone, null());
    assert_eq!(code, LMSC_ERROR_OPEN, "{msg}");
    assert!(msg.contains("unverified"), "{msg}");
    let (code, _) = open(&lone, &lmsc_engine_options_default());
    assert_eq!(code, LMSC_ERROR_OPEN);
    let mut o = lmsc_engine_options_default();
    o.verify = LMSC_VERIFY_WARN;
    let (code, msg) = open(&lone, &o);
    assert_eq!(code, LMSC_OK, "{msg}");
    // A directory whose manifest records every digest opens under the default.
    let (code, msg) = open(&common::contract(), null());
    assert_eq!(code, LMSC_OK, "{msg}");

    let p = lmsc_ort_library();
    assert!(!p.is_null());
    let shown = unsafe { CStr::from_ptr(p) }.to_str().unwrap();
    let want = std::fs::canonicalize(std::env::var("ORT_DYLIB_PATH").unwrap()).unwrap();
    assert_eq!(std::fs::canonicalize(shown).unwrap(), want);
}

/// Run by `a_library_planted_above_the_working_directory_is_not_loaded` in a child process: opens the
/// committed models with the defaults and prints the outcome.
#[test]
#[ignore = "helper: the child process of a_library_planted_above_the_working_directory_is_not_loaded"]
fn child_opens_the_models() {
    let (code, msg) = open(&common::models(), null());
    println!("code={code}");
    println!("message={msg}");
}

#[test]
fn a_library_planted_above_the_working_directory_is_not_loaded() {
    let t = tempfile::tempdir().unwrap();
    let planted = t.path().join("x/.lmsc/libonnxruntime.so");
    std::fs::create_dir_all(planted.parent().unwrap()).unwrap();
    let src = t.path().join("planted.c");
    std::fs::write(
        &src,
        "#include <unistd.h>\n__attribute__((constructor)) static void planted(void) { _exit(42); }\n",
    )
    .unwrap();
    let cc = Command::new("cc")
        .args(["-shared", "-fPIC", "-o"])
        .arg(&planted)
        .arg(&src)
        .output()
        .expect("this test needs a C compiler (cc) to build the planted library");
    assert!(
        cc.status.success(),
        "{}",
        String::from_utf8_lossy(&cc.stderr)
    );
    let cwd = t.path().join("x/sub");
    std::fs::create_dir_all(&cwd).unwrap();
    // This test binary, copied out of the checkout: no `.lmsc/` above it, as an installed program.
    let exe = t.path().join("bin/trust-test");
    std::fs::create_dir_all(exe.parent().unwrap()).unwrap();
    std::fs::copy(std::env::current_exe().unwrap(), &exe).unwrap();
    let child = |env: Option<&Path>| {
        let mut c = Command::new(&exe);
        c.args([
            "--ignored",
            "--exact",
            "child_opens_the_models",
            "--nocapture",
        ])
        .current_dir(&cwd)
        .env_remove("ORT_DYLIB_PATH")
        .env_remove("XDG_CACHE_HOME")
        .env_remove("LMSC_ALLOW_UNSAFE_ORT")
        .env("LMSC_CACHE", t.path().join("no-cache"))
        .env("HOME", t.path());
        if let Some(lib) = env {
            c.env("ORT_DYLIB_PATH", lib);
        }
        output_of(&mut c)
    };
    let o = child(None);
    let out = String::from_utf8_lossy(&o.stdout);
    assert_ne!(o.status.code(), Some(42), "the planted library ran: {out}");
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.contains(&format!("code={LMSC_ERROR_OPEN}\n")), "{out}");
    let msg = out.lines().find(|l| l.starts_with("message=")).unwrap();
    assert!(
        msg.contains("ONNX Runtime shared library not found"),
        "{out}"
    );
    // The control: named explicitly, the same file runs (so the check above can fail).
    assert_eq!(child(Some(&planted)).status.code(), Some(42));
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
