//! What runs is what was verified (issue 39): digests checked before they are used, ONNX Runtime fed the
//! hashed bytes (never the path again), the optimized cache keyed and checked by content, and
//! unverified graphs opened with a notice or refused under `Verify::Strict`.

#[path = "common/mod.rs"]
mod common;
#[path = "common/graph_meta.rs"]
mod graph_meta;

use common::contract;
use lmsc_runtime::engine::{Engine, EngineOptions, Optimization, Verify};
use lmsc_runtime::Error;
use std::path::Path;

fn strict() -> EngineOptions {
    EngineOptions {
        verify: Verify::Strict,
        ..Default::default()
    }
}

/// A models directory with the contract graphs linked in and `manifest` as its manifest.
fn models_with_manifest(manifest: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for s in ["1_1", "1_2", "1_4", "1_8"] {
        let name = format!("lmsc_{s}.onnx");
        std::os::unix::fs::symlink(contract().join(&name), dir.path().join(&name)).unwrap();
    }
    std::fs::write(dir.path().join("manifest.json"), manifest).unwrap();
    dir
}

fn contract_manifest() -> String {
    std::fs::read_to_string(contract().join("manifest.json")).unwrap()
}

/// The first recorded digest of the contract manifest replaced by `digest`.
fn with_digest(digest: &str) -> String {
    let m = contract_manifest();
    let at = m
        .find("\"sha256\": \"")
        .expect("the fixture manifest records digests")
        + 11;
    format!("{}{digest}{}", &m[..at], &m[at + 64..])
}

#[test]
fn a_digest_that_is_not_hex_is_refused_without_a_panic() {
    let bad = format!("a{}b", "é".repeat(31));
    for digest in [bad.as_str(), "abc", &"g".repeat(64), &"a".repeat(65)] {
        let dir = models_with_manifest(&with_digest(digest));
        let err = Engine::open(dir.path()).unwrap_err();
        assert!(matches!(err, Error::ModelRejected(_)), "{err:?}");
        let msg = err.to_string();
        assert!(
            msg.contains("sha256") && msg.contains("64 hexadecimal digits"),
            "{msg}"
        );
    }
    // A valid digest of other bytes: refused as a mismatch, naming both digests' starts.
    let dir = models_with_manifest(&with_digest(&"0".repeat(64)));
    let msg = Engine::open(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("does not match") && msg.contains("000000000000..."),
        "{msg}"
    );
}

#[test]
fn strict_refuses_what_no_digest_vouches_for_and_warn_says_so() {
    // Every contract graph has its digest: strict opens the directory, nothing to notice.
    let e = Engine::open_with(contract(), &strict()).unwrap();
    assert!(e.graphs().all(|g| g.verified
        && !g
            .notice
            .as_deref()
            .unwrap_or_default()
            .contains("not verified")));
    assert!(e.graphs().all(|g| g.sha256.len() == 64));

    let lone = contract().join("lmsc_1_8.onnx");
    let err = Engine::open_with(&lone, &strict()).unwrap_err();
    assert!(matches!(err, Error::ModelRejected(_)), "{err:?}");
    assert!(err.to_string().contains("unverified"), "{err}");
    let e = Engine::open(&lone).unwrap();
    let info = e.graphs().next().unwrap();
    assert!(!info.verified);
    let notice = info.notice.clone().unwrap_or_default();
    assert!(notice.contains("not verified"), "{notice}");

    // A manifest without digests.
    let mut m: serde_json::Value = serde_json::from_str(&contract_manifest()).unwrap();
    for g in m["graphs"].as_array_mut().unwrap() {
        g.as_object_mut().unwrap().remove("sha256");
    }
    let plain = serde_json::to_string_pretty(&m).unwrap();
    let dir = models_with_manifest(&plain);
    let err = Engine::open_with(dir.path(), &strict()).unwrap_err();
    assert!(err.to_string().contains("records no sha256"), "{err}");
    assert!(Engine::open(dir.path()).is_ok());

    // Skipping the checks cannot be strict at the same time.
    let opts = EngineOptions {
        verify_checksums: false,
        ..strict()
    };
    assert!(matches!(
        Engine::open_with(contract(), &opts),
        Err(Error::InvalidInput(_))
    ));
}

/// A graph path that gives its bytes to one reader only (a FIFO written once): opening succeeds only
/// when the engine reads the file once and ONNX Runtime gets those bytes; a second open of the path
/// would read a foreign graph and fail.
#[test]
fn the_graph_is_read_once_and_onnx_runtime_gets_those_bytes() {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    use std::sync::atomic::{AtomicBool, Ordering};
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("lmsc_1_8.onnx");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let graph = std::fs::read(contract().join("lmsc_1_8.onnx")).unwrap();
    let foreign = std::fs::read(contract().parent().unwrap().join("not_lmsc.onnx")).unwrap();
    let stop = AtomicBool::new(false);
    let reopened = AtomicBool::new(false);
    std::thread::scope(|s| {
        s.spawn(|| {
            let writer = || {
                std::fs::OpenOptions::new()
                    .write(true)
                    .custom_flags(libc::O_NONBLOCK)
                    .open(&fifo)
            };
            // Blocks until the engine opens the path for reading.
            std::fs::OpenOptions::new()
                .write(true)
                .open(&fifo)
                .unwrap()
                .write_all(&graph)
                .unwrap();
            // Until that reader has closed (a write-open fails with ENXIO without readers); opening
            // and closing at once adds no bytes to what it reads.
            while !stop.load(Ordering::Relaxed) && writer().is_ok() {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            // Any later reader gets another graph.
            while !stop.load(Ordering::Relaxed) {
                if let Ok(mut w) = writer() {
                    reopened.store(true, Ordering::Relaxed);
                    let _ = w.write_all(&foreign);
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        });
        // Two sessions, ONNX Runtime end to end: reading the path per session would read it twice.
        let opts = EngineOptions {
            sessions_per_graph: 2,
            kernels: lmsc_runtime::engine::Kernels::Onnx,
            ..Default::default()
        };
        let opened = Engine::open_with(&fifo, &opts);
        stop.store(true, Ordering::Relaxed);
        let e = opened.unwrap();
        assert_eq!(
            e.graphs().next().unwrap().sha256,
            lmsc_runtime::manifest::sha256_hex(&graph)
        );
    });
    assert!(
        !reopened.load(Ordering::Relaxed),
        "the graph path was opened twice"
    );
}

fn cache_files(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn the_optimized_cache_is_keyed_by_content_and_checked_on_load() {
    let cache = tempfile::tempdir().unwrap();
    let src = tempfile::tempdir().unwrap();
    let graph = src.path().join("lmsc_1_2.onnx");
    std::fs::copy(contract().join("lmsc_1_2.onnx"), &graph).unwrap();
    let opts = EngineOptions {
        optimization: Optimization::Extended,
        optimized_cache_dir: Some(cache.path().to_path_buf()),
        kernels: lmsc_runtime::engine::Kernels::Onnx,
        ..Default::default()
    };
    let occ = ndarray::Array4::from_shape_fn((1, 16, 16, 8), |(_, x, y, z)| {
        u8::from((x * 7 + y * 3 + z) % 13 == 0)
    });
    let run = |e: &Engine| {
        e.complete(
            occ.view(),
            lmsc_runtime::grid::Scale::S1_2,
            Default::default(),
        )
        .unwrap()
        .labels
    };
    let first = Engine::open_with(&graph, &opts).unwrap();
    let want = run(&first);
    let digest = first.graphs().next().unwrap().sha256.clone();
    let names = cache_files(cache.path());
    let entry = format!("lmsc_1_2.extended.{digest}.opt.onnx");
    assert_eq!(names, [entry.clone(), format!("{entry}.sha256")]);

    // A damaged entry is not used: it is rebuilt, and the results stay the graph's.
    let cached = cache.path().join(&entry);
    let mut bytes = std::fs::read(&cached).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&cached, &bytes).unwrap();
    let again = Engine::open_with(&graph, &opts).unwrap();
    assert_eq!(run(&again), want);
    let rebuilt = std::fs::read(&cached).unwrap();
    let stored = std::fs::read_to_string(cache.path().join(format!("{entry}.sha256"))).unwrap();
    assert_eq!(lmsc_runtime::manifest::sha256_hex(&rebuilt), stored.trim());

    // Other bytes under the same name: another key, never the old entry.
    let edited = graph_meta::with_key(&std::fs::read(&graph).unwrap(), "note", Some("edited"));
    std::fs::write(&graph, edited).unwrap();
    let e = Engine::open_with(&graph, &opts).unwrap();
    assert_ne!(e.graphs().next().unwrap().sha256, digest);
    assert_eq!(cache_files(cache.path()).len(), 4);
}
