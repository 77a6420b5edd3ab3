//! `trainer export` end to end through the binary: ONNX graphs + manifest, a scale subset, the
//! reference-named state dict, and a clear error for a scale the model lacks.

use lmsc_runtime::grid::GridDims;
use lmsc_trainer::export::Manifest;
use lmsc_trainer::model::{ModelConfig, Net, Variant};
use lmsc_trainer::train::checkpoint::{self, CheckpointMeta, FORMAT};
use std::path::Path;
use std::process::Command;

fn checkpoint(dir: &Path, variant: Variant) -> std::path::PathBuf {
    tch::manual_seed(0);
    let cfg = ModelConfig {
        grid: GridDims::new(16, 16, 8),
        num_classes: 20,
        variant,
    };
    let net = Net::new(cfg, tch::Device::Cpu).unwrap();
    let path = dir.join("ck.safetensors");
    let meta = CheckpointMeta {
        format: FORMAT,
        model: cfg,
        epoch: 7,
        lr: 1e-3,
        best_miou: 0.25,
        best_epoch: 6,
        run: serde_json::json!({"data": "test"}),
        fusion: Default::default(),
    };
    checkpoint::save(&net, &path, &meta, &[]).unwrap();
    path
}

fn trainer(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_trainer"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn export_writes_graphs_manifest_and_state_dict() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), Variant::Multiscale);
    let out = dir.path().join("models");
    let ck_s = ck.to_str().unwrap();
    let o = trainer(&[
        "export",
        "--checkpoint",
        ck_s,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: Manifest =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    let scales: Vec<&str> = m.graphs.iter().map(|g| g.scale.as_str()).collect();
    assert_eq!(scales, ["1_8", "1_4", "1_2", "1_1"]);
    assert_eq!(m.model, "LMSCNet");
    assert_eq!(m.grid_dims, [16, 16, 8]);
    for g in &m.graphs {
        assert!(out.join(&g.file).is_file(), "{}", g.file.display());
        assert_eq!(g.sha256.as_deref().map(str::len), Some(64));
    }

    let sub = dir.path().join("sub");
    let o = trainer(&[
        "export",
        "--checkpoint",
        ck_s,
        "--out",
        sub.to_str().unwrap(),
        "--scales",
        "1_1,1_8",
        "--conv3d",
        "native",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: Manifest =
        serde_json::from_slice(&std::fs::read(sub.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m.graphs.len(), 2);
    assert_eq!(m.conv3d.as_deref(), Some("native"));

    let sd_dir = dir.path().join("sd");
    let o = trainer(&[
        "export",
        "--checkpoint",
        ck_s,
        "--out",
        sd_dir.to_str().unwrap(),
        "--format",
        "torch-state-dict",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let tensors = checkpoint::read_tensors(&sd_dir.join("ck.state_dict.safetensors")).unwrap();
    let nbt = &tensors["seg_head_1_8.bn2.2.num_batches_tracked"];
    assert_eq!(nbt.kind(), tch::Kind::Int64);
    assert!(nbt.size().is_empty());
    assert!(tensors.contains_key("Encoder_block1.0.weight"));
}

#[test]
fn export_refuses_a_scale_the_model_lacks() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), Variant::SingleScale);
    let out = dir.path().join("models");
    let o = trainer(&[
        "export",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--scales",
        "1_2",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("LMSCNet-SS has no 1_2 output"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is created for a refused export");
}

/// `--calibrate` writes activation ranges for the runtime's int8 trunk into every graph's lmsc.native;
/// a path without frames is refused before anything is written.
#[test]
fn export_calibrates_from_frames() {
    use lmsc_runtime::formats::voxel::write_packed;
    use protobuf::Message;
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), Variant::Multiscale);
    let frames = dir.path().join("seq").join("voxels");
    std::fs::create_dir_all(&frames).unwrap();
    let d = GridDims::new(16, 16, 8);
    for f in 0..3usize {
        let occ: Vec<u8> = (0..d.len())
            .map(|i| u8::from((i * 7 + f) % 23 == 0))
            .collect();
        write_packed(&frames.join(format!("{:06}.bin", f)), &occ, d).unwrap();
    }
    let out = dir.path().join("models");
    let o = trainer(&[
        "export",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--calibrate",
        dir.path().join("seq").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("from 3 calibration frames"));
    for scale in ["1_8", "1_1"] {
        let bytes = std::fs::read(out.join(format!("lmsc_{scale}.onnx"))).unwrap();
        let model = onnx_protobuf::ModelProto::parse_from_bytes(&bytes).unwrap();
        let native = model
            .metadata_props
            .iter()
            .find(|p| p.key == lmsc_runtime::native::METADATA_KEY)
            .expect("lmsc.native");
        let spec = lmsc_runtime::native::NativeSpec::parse(&native.value).unwrap();
        assert!(
            spec.ranges.len() >= 10,
            "{scale}: {} ranges",
            spec.ranges.len()
        );
        assert!(spec
            .ranges
            .iter()
            .all(|r| r.min <= r.max && r.max.is_finite()));
        // ReLU outputs never go below zero.
        assert!(spec
            .ranges
            .iter()
            .filter(|r| r.tensor.contains("relu"))
            .all(|r| r.min >= 0.0));
    }

    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let out2 = dir.path().join("models2");
    let o = trainer(&[
        "export",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
        "--calibrate",
        empty.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("calibration"), "{err}");
    assert!(!out2.exists(), "nothing is written for a refused export");
}
