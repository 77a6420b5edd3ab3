//! Reference checkpoints both ways: trainer weights -> reference-named state dict (safetensors) -> a .pth
//! written by PyTorch like the reference code's -> scripts/convert_reference_checkpoint.py -> trainer
//! checkpoint -> ONNX. The round trip must give exactly the same graph outputs as exporting the
//! original checkpoint.

use lmsc_runtime::engine::{Engine, EngineOptions, Want};
use lmsc_runtime::grid::GridDims;
use lmsc_tests::{briefly_train, occupancy, random_net};
use lmsc_trainer::export::{export_checkpoint, export_state_dict, ExportOptions};
use lmsc_trainer::model::Variant;
use lmsc_trainer::train::checkpoint::{self, CheckpointMeta, FORMAT};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const GRID: GridDims = GridDims::new(32, 32, 16);

fn python() -> PathBuf {
    PathBuf::from(std::env::var_os("LMSC_PYTHON").expect(
        "LMSC_PYTHON is not set: run through cargo (.cargo/config.toml sets it) after scripts/setup.sh",
    ))
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn py(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new(python());
    for a in args {
        c.arg(a);
    }
    c.output().expect("running the venv python")
}

fn assert_ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn reference_pth_round_trip_gives_identical_graphs_and_bad_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let net = random_net(GRID, Variant::Multiscale, 5).unwrap();
    briefly_train(&net, 2, 2, 50).unwrap();
    let orig = d.join("orig.safetensors");
    let meta = CheckpointMeta {
        format: FORMAT,
        model: net.config,
        epoch: 3,
        lr: 1e-3,
        best_miou: 0.0,
        best_epoch: 0,
        run: serde_json::json!({"test": "round trip"}),
        fusion: Default::default(),
    };
    checkpoint::save(&net, &orig, &meta, &[]).unwrap();

    let sd = export_state_dict(&orig, d).unwrap();
    let (pth, broken) = (d.join("reference.pth"), d.join("broken.pth"));
    let helper = repo().join("tests/python/state_dict_to_pth.py");
    assert_ok(
        &py(&[&helper, &sd, &pth, &"16", &broken]),
        "state_dict_to_pth.py",
    );
    let converted = d.join("converted.safetensors");
    let convert = repo().join("scripts/convert_reference_checkpoint.py");
    assert_ok(
        &py(&[&convert, &pth, &converted, &"--grid", &"32x32x16"]),
        "convert_reference_checkpoint.py",
    );
    let cmeta = checkpoint::read_meta(&converted).unwrap();
    assert_eq!(cmeta.model, net.config);
    assert_eq!(cmeta.epoch, 3, "startEpoch 4 means 3 epochs done");
    assert_eq!(cmeta.lr, 0.0005);

    let a = d.join("models_orig");
    let b = d.join("models_converted");
    export_checkpoint(&orig, &a, &ExportOptions::default()).unwrap();
    export_checkpoint(&converted, &b, &ExportOptions::default()).unwrap();
    let opts = EngineOptions {
        threads: Some(1),
        ..Default::default()
    };
    let (ea, eb) = (
        Engine::open_with(&a, &opts).unwrap(),
        Engine::open_with(&b, &opts).unwrap(),
    );
    let (_, occ) = occupancy(1, GRID, 0.02, 3).unwrap();
    assert_eq!(ea.scales().len(), 4);
    for scale in ea.scales() {
        let ca = ea.complete(occ.view(), scale, Want::LOGITS).unwrap();
        let cb = eb.complete(occ.view(), scale, Want::LOGITS).unwrap();
        assert_eq!(
            ca.logits, cb.logits,
            "scale {scale}: logits differ after the round trip"
        );
        assert_eq!(ca.labels, cb.labels);
    }

    // Refusals: a missing key, the wrong grid height, the wrong variant. None leaves a file behind.
    let out = d.join("out.safetensors");
    let refused = |args: &[&dyn AsRef<std::ffi::OsStr>], needle: &str| {
        let o = py(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(needle),
            "{needle}: {err}"
        );
        assert!(
            !out.exists(),
            "a failed conversion must not leave a checkpoint behind"
        );
    };
    refused(
        &[&convert, &broken, &out, &"--grid", &"32x32x16"],
        "missing seg_head_1_1.conv0.weight",
    );
    refused(&[&convert, &pth, &out, &"--grid", &"32x32x32"], "height");
    refused(
        &[
            &convert,
            &pth,
            &out,
            &"--variant",
            &"LMSCNet-SS",
            &"--grid",
            &"32x32x16",
        ],
        "unexpected key seg_head_1_2",
    );
}
