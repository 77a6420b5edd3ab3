//! Smoke test of `lmsc-runtime bench` on the tiny contract graphs: it runs, measures each requested scale in
//! a child process and emits well-formed records. No timing is asserted (figures come from real runs).

use std::path::PathBuf;
use std::process::Command;

#[test]
fn bench_emits_one_record_per_scale_and_explains_a_skipped_comparison() {
    let models =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/fixtures/contract");
    let out = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args([
            "bench",
            "--models",
            models.to_str().unwrap(),
            "--scales",
            "1_4,1_8",
        ])
        .args([
            "--iters",
            "2",
            "--threads",
            "1",
            "--json",
            "--density",
            "0.1",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let records: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let scales: Vec<&str> = records
        .iter()
        .filter(|r| r["kind"] == "scale")
        .map(|r| r["scale"].as_str().unwrap())
        .collect();
    // Each scale on both paths (native first); these contract graphs predate `lmsc.native`, so both
    // report ONNX Runtime end to end.
    assert_eq!(scales, ["1_4", "1_4", "1_8", "1_8"]);
    let kernels: Vec<&str> = records
        .iter()
        .filter(|r| r["kind"] == "scale")
        .map(|r| r["kernels"].as_str().unwrap())
        .collect();
    assert_eq!(kernels, ["onnx"; 4]);
    for r in records.iter().filter(|r| r["kind"] == "scale") {
        assert_eq!(r["threads"], 1);
        assert!(r["p50_ms"].as_f64().unwrap() > 0.0);
        assert!(r["min_ms"].as_f64().unwrap() <= r["p50_ms"].as_f64().unwrap());
        // ~10% of the 2,048 voxels of the 16x16x8 grid, seeded.
        let occ = r["occupied"].as_u64().unwrap();
        assert!((150..=260).contains(&occ), "{occ}");
        if cfg!(target_os = "linux") {
            assert!(r["peak_rss_mib"].as_f64().unwrap() > 1.0);
        }
    }
    // Every figure names the machine it came from.
    let host = records
        .iter()
        .find(|r| r["kind"] == "host")
        .expect("a host record");
    assert!(
        !host["cpu"].as_str().unwrap().is_empty() && host["logical_cores"].as_u64().unwrap() >= 1
    );
    assert_eq!(
        host["isa"].as_str().unwrap(),
        lmsc_runtime::native::simd::Isa::detect().name()
    );
    // The fixture manifest names no checkpoint, so the libtorch comparison must say why it was skipped.
    assert!(records.iter().any(|r| r["kind"] == "note"
        && r["text"]
            .as_str()
            .unwrap()
            .contains("libtorch comparison skipped")));

    let bad = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args([
            "bench",
            "--models",
            models.to_str().unwrap(),
            "--grid",
            "8x8x8",
            "--iters",
            "1",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("expects input grid 16x16x8"),
        "{err}"
    );
}

/// `--input FILE` times that frame: the records count its voxels, and a file of the wrong size is one
/// clear error.
#[test]
fn bench_times_a_given_frame() {
    let models =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/fixtures/contract");
    let dir = tempfile::tempdir().unwrap();
    let d = lmsc_runtime::grid::GridDims::new(16, 16, 8);
    let occ: Vec<u8> = (0..d.len()).map(|i| u8::from(i % 64 == 3)).collect();
    let frame = dir.path().join("frame.npy");
    lmsc_runtime::formats::npy::write_npy(&frame, &occ, &[16, 16, 8]).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args([
            "bench",
            "--models",
            models.to_str().unwrap(),
            "--scales",
            "1_8",
        ])
        .args([
            "--iters",
            "1",
            "--threads",
            "1",
            "--json",
            "--kernels",
            "native",
        ])
        .arg("--input")
        .arg(&frame)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let records: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let scale: Vec<&serde_json::Value> = records.iter().filter(|r| r["kind"] == "scale").collect();
    assert_eq!(scale.len(), 1);
    assert_eq!(scale[0]["occupied"], 2048 / 64);

    let bad = dir.path().join("short.bin");
    std::fs::write(&bad, [0u8; 100]).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args([
            "bench",
            "--models",
            models.to_str().unwrap(),
            "--scales",
            "1_8",
        ])
        .args(["--iters", "1", "--input"])
        .arg(&bad)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("short.bin"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// `--peer --rounds 2` on the committed models at 1:8: each round times the native path and the peer
/// (the same checkpoint through PyTorch's torch.onnx, in onnxruntime-python), and the table gives the
/// ratio over the rounds. Needs the project venv (scripts/setup.sh, as the test command runs it).
#[test]
fn bench_times_the_pytorch_peer_in_every_round() {
    let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models");
    let out = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
        .args([
            "bench",
            "--models",
            models.to_str().unwrap(),
            "--scales",
            "1_8",
        ])
        .args([
            "--kernels",
            "native",
            "--iters",
            "1",
            "--threads",
            "2",
            "--peer",
            "--rounds",
            "2",
        ])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Rows: scale, round, graph, kernels, ...; alternating native and peer within each round.
    let rows: Vec<(String, String)> = table
        .lines()
        .filter(|l| l.starts_with("1_8 "))
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (f[1].to_string(), f[3].to_string())
        })
        .collect();
    let want: Vec<(String, String)> = [
        ("1", "native"),
        ("1", "peer:"),
        ("2", "native"),
        ("2", "peer:"),
    ]
    .iter()
    .map(|(r, k)| (r.to_string(), k.to_string()))
    .collect();
    assert_eq!(rows, want, "{table}");
    assert!(
        table.contains("1_8: native kernels / the PyTorch user's torch.onnx + ORT")
            && table.contains("over 2 round(s)")
            && table.contains("stages at 1_8, native (")
            && table.starts_with("CPU: "),
        "{table}"
    );
}
