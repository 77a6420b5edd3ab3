//! A graph opens only as the exporter wrote it. `manifest.json` records each graph's sha256, checked at
//! open. The native kernels' weights are one model with the graph: `lmsc.native` holds a copy (BatchNorm-
//! folded, z-unfolded) that the engine checks against the graph's initializers at load. An edit to
//! either copy is refused with one clear error; `--kernels onnx` still opens the graph. A head the
//! kernels cannot serve falls back to ONNX Runtime with a notice.

#[path = "common/graph_meta.rs"]
mod graph_meta;

use lmsc_runtime::engine::{Engine, EngineOptions, Kernels};
use lmsc_runtime::native::simd::Isa;
use lmsc_runtime::native::{Blob, NativeSpec, METADATA_KEY};
use protobuf::Message;
use std::path::{Path, PathBuf};

fn golden(scale: &str) -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("../tests/fixtures/golden/lmsc_{scale}.onnx"));
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn open(path: &Path, kernels: Kernels) -> anyhow::Result<Engine> {
    Ok(Engine::open_with(
        path,
        &EngineOptions {
            threads: Some(1),
            kernels,
            ..Default::default()
        },
    )?)
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// The graph with `edit` applied to its parsed `lmsc.native`.
fn with_spec(model: &[u8], edit: impl FnOnce(&mut NativeSpec)) -> Vec<u8> {
    let mut spec = NativeSpec::parse(&graph_meta::key(model, METADATA_KEY).unwrap()).unwrap();
    edit(&mut spec);
    graph_meta::with_key(
        model,
        METADATA_KEY,
        Some(&serde_json::to_string(&spec).unwrap()),
    )
}

/// `blob` with `delta` added to weight `i`.
fn nudged(blob: &Blob, i: usize, delta: f32, what: &str) -> Blob {
    let mut w = blob.decode(what).unwrap();
    w.weight[i] += delta;
    Blob::encode(&w.shape, &w.weight, &w.bias)
}

/// The graph with `delta` added to element `i` of the initializer whose name starts with `prefix`.
fn with_initializer(model: &[u8], prefix: &str, i: usize, delta: f32) -> Vec<u8> {
    let mut m = onnx_protobuf::ModelProto::parse_from_bytes(model).unwrap();
    let t = m
        .graph
        .as_mut()
        .unwrap()
        .initializer
        .iter_mut()
        .find(|t| t.name.starts_with(prefix))
        .unwrap_or_else(|| panic!("no initializer {prefix}*"));
    if t.float_data.is_empty() {
        let b = &mut t.raw_data[4 * i..4 * i + 4];
        let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]) + delta;
        b.copy_from_slice(&v.to_le_bytes());
    } else {
        t.float_data[i] += delta;
    }
    m.write_to_bytes().unwrap()
}

/// Without AVX2 the engine never builds the native plan, so there is nothing to check.
fn native_cpu() -> bool {
    let ok = !Isa::detect().is_portable();
    if !ok {
        eprintln!("NOT exercised: this CPU has no AVX2+FMA, so the native kernels (and their weight check) never load");
    }
    ok
}

#[test]
fn the_committed_models_pass_the_weight_check_at_every_scale() {
    if !native_cpu() {
        return;
    }
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models");
    let engine = open(&dir, Kernels::Native).unwrap();
    assert_eq!(engine.scales().len(), 4);
    for g in engine.graphs() {
        assert!(g.native_isa.is_some(), "{:?} did not load natively", g.path);
        assert!(g.notice.is_none(), "{:?}", g.notice);
    }
}

#[test]
fn an_edited_weight_in_either_copy_is_refused() {
    if !native_cpu() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let model = golden("1_2");
    let intact = write(tmp.path(), "intact.onnx", &model);
    open(&intact, Kernels::Native).expect("the fixture as committed passes");

    let spec = NativeSpec::parse(&graph_meta::key(&model, METADATA_KEY).unwrap()).unwrap();
    let branches = spec.head.conv1.len();
    type Edit = Box<dyn Fn(&mut NativeSpec)>;
    let spec_edits: Vec<(&str, Edit)> = vec![
        (
            "stem.conv",
            Box::new(|s| {
                let st = s.stem.as_mut().unwrap();
                st.conv = nudged(&st.conv, 3, 0.25, "stem");
            }),
        ),
        (
            "stem.next.conv",
            Box::new(|s| {
                let n = s.stem.as_mut().unwrap().next.as_mut().unwrap();
                n.conv = nudged(&n.conv, 7, -0.25, "next");
            }),
        ),
        (
            "head.conv0",
            Box::new(|s| s.head.conv0 = nudged(&s.head.conv0, 13, 0.25, "conv0")),
        ),
        (
            "head.conv2.1",
            Box::new(move |s| {
                let b = &mut s.head.conv2[1.min(branches - 1)];
                *b = nudged(b, 100, 0.25, "conv2");
            }),
        ),
        (
            "head.conv_classes",
            Box::new(|s| s.head.conv_classes = nudged(&s.head.conv_classes, 42, 0.25, "classes")),
        ),
    ];
    for (what, edit) in spec_edits {
        let p = write(tmp.path(), "edited.onnx", &with_spec(&model, edit));
        let err = format!("{:#}", open(&p, Kernels::Native).unwrap_err());
        assert!(
            err.contains("differs from the graph") && err.contains("--kernels onnx"),
            "{what}: {err}"
        );
        open(&p, Kernels::Onnx)
            .unwrap_or_else(|e| panic!("{what}: --kernels onnx must still open: {e:#}"));
    }

    // The same in the graph's initializers: the stem, the encoder, and two z-folded head convs.
    let m = onnx_protobuf::ModelProto::parse_from_bytes(&model).unwrap();
    let name_of = |needle: &str| {
        m.graph
            .initializer
            .iter()
            .find(|t| t.name.contains(needle))
            .map(|t| t.name.clone())
            .unwrap_or_else(|| panic!("no initializer with {needle}"))
    };
    for needle in [
        "Encoder_block1.0.weight",
        "Encoder_block1.2.weight",
        ".conv1.0.weight2d",
        ".conv_classes.bias2d",
    ] {
        let name = name_of(needle);
        let p = write(
            tmp.path(),
            "edited.onnx",
            &with_initializer(&model, &name, 5, 0.25),
        );
        let err = format!("{:#}", open(&p, Kernels::Native).unwrap_err());
        assert!(
            err.contains("differs from the graph") && err.contains(&name),
            "{needle}: {err}"
        );
    }
}

#[test]
fn a_head_the_kernels_cannot_serve_falls_back_to_onnx_runtime_with_a_notice() {
    if !native_cpu() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let model = with_spec(&golden("1_4"), |s| s.head.conv_classes.shape[0] = 19);
    let p = write(tmp.path(), "classes.onnx", &model);
    for kernels in [Kernels::Native, Kernels::NativeInt8] {
        let engine = open(&p, kernels).unwrap_or_else(|e| panic!("{kernels}: {e:#}"));
        let info = engine.graphs().next().unwrap();
        assert!(info.native_isa.is_none(), "{kernels}: ran natively");
        let notice = info.notice.as_deref().unwrap_or_default();
        assert!(
            notice.contains("19 classes") && notice.contains("ONNX Runtime runs the whole graph"),
            "{kernels}: {notice:?}"
        );
    }
}

#[test]
fn a_graph_changed_after_export_is_refused_unless_asked() {
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/golden");
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&src).unwrap().flatten() {
        std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
    }
    let opts = |verify_checksums| EngineOptions {
        threads: Some(1),
        kernels: Kernels::Onnx,
        verify_checksums,
        ..Default::default()
    };
    Engine::open_with(tmp.path(), &opts(true))
        .expect("the fixture as committed matches its manifest");

    // One weight changed: still a valid graph, but not the one the manifest describes.
    let graph = tmp.path().join("lmsc_1_8.onnx");
    let name = onnx_protobuf::ModelProto::parse_from_bytes(&std::fs::read(&graph).unwrap())
        .unwrap()
        .graph
        .initializer
        .iter()
        .find(|t| t.name.contains("weight"))
        .unwrap()
        .name
        .clone();
    let edited = with_initializer(&std::fs::read(&graph).unwrap(), &name, 0, 0.5);
    std::fs::write(&graph, edited).unwrap();
    let err = format!(
        "{:#}",
        Engine::open_with(tmp.path(), &opts(true)).unwrap_err()
    );
    assert!(
        err.contains("lmsc_1_8.onnx")
            && err.contains("does not match the sha256")
            && err.contains("--no-verify"),
        "{err}"
    );
    Engine::open_with(tmp.path(), &opts(false))
        .expect("verify_checksums: false opens the edited graph");
    // A graph cut short is refused the same way, before ONNX Runtime sees it.
    let bytes = std::fs::read(&graph).unwrap();
    std::fs::write(&graph, &bytes[..bytes.len() / 2]).unwrap();
    let err = format!(
        "{:#}",
        Engine::open_with(tmp.path(), &opts(true)).unwrap_err()
    );
    assert!(err.contains("does not match the sha256"), "{err}");
}
