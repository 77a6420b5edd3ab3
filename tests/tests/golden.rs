//! Golden tests: the exported ONNX graphs, run through `lmsc_runtime::engine` (ONNX Runtime), against the
//! tch eval-mode forward of the same weights, at every scale, on a small grid.
//! Full-size figures: `cargo run --release -p lmsc-tests --example golden_full`.

use lmsc_runtime::engine::{Engine, EngineOptions, Kernels, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::native::simd::Isa;
use lmsc_tests::{
    argmax_classes, briefly_train, observed_classes, occupancy, random_net, tch_logits, Agreement,
};
use lmsc_trainer::export::{export_net, Conv3dLowering, ExportOptions, LowerOptions, Provenance};
use lmsc_trainer::model::{Net, Variant};

const GRID: GridDims = GridDims::new(32, 32, 16);

fn lowerings() -> [LowerOptions; 3] {
    [
        LowerOptions {
            conv3d: Conv3dLowering::Native,
            z_group: None,
        },
        LowerOptions {
            conv3d: Conv3dLowering::AsConv2d,
            z_group: None,
        },
        // One z slice per 2D convolution: the plain three-slice gather.
        LowerOptions {
            conv3d: Conv3dLowering::AsConv2d,
            z_group: Some(1),
        },
    ]
}

/// Exports `net` with `lower`, runs every scale through the engine and compares with tch.
fn assert_golden(net: &Net, lower: LowerOptions, what: &str) {
    assert_golden_on(net, GRID, lower, what)
}

/// [`assert_golden`] on another grid.
fn assert_golden_on(net: &Net, grid: GridDims, lower: LowerOptions, what: &str) {
    let dir = tempfile::tempdir().unwrap();
    let opts = ExportOptions {
        lower,
        ..Default::default()
    };
    let manifest = export_net(net, &Provenance::default(), dir.path(), &opts).unwrap();
    let (x, mut occ) = occupancy(2, grid, 0.01, 11).unwrap();
    // The second frame keeps its voxels in one corner, like a scan's clustered returns: the native
    // encoder kernel then takes its constant path over most of the plane.
    for ((b, gx, gy, _), v) in occ.indexed_iter_mut() {
        if b == 1 && (gx >= 10 || gy >= 12) {
            *v = 0;
        }
    }
    let x = tch::Tensor::from_slice(occ.as_slice().unwrap())
        .view([2, grid.x as i64, grid.y as i64, grid.z as i64])
        .to_kind(x.kind());
    for kernels in [Kernels::Native, Kernels::Onnx] {
        let engine = Engine::open_with(
            dir.path(),
            &EngineOptions {
                threads: Some(1),
                kernels,
                ..Default::default()
            },
        )
        .unwrap();
        let mut scales = engine.scales();
        scales.sort();
        let mut expected_scales = net.graph.scales();
        expected_scales.sort();
        assert_eq!(scales, expected_scales, "{what}: manifest {manifest:?}");

        for scale in scales {
            // The native path must really run where the CPU allows it, not fall back silently.
            let info = engine.info(scale).unwrap();
            let expect_native = kernels == Kernels::Native && !Isa::detect().is_portable();
            assert_eq!(
                info.native_isa.is_some(),
                expect_native,
                "{what} {scale}: kernels {kernels}"
            );
            if expect_native {
                // The decoder runs natively below 1:8 (where the encoder reaches the head) when every
                // map is even for the Winograd tiles; ORT runs it otherwise.
                let mut want = vec!["stem", "winograd-encoder"];
                if scale != Scale::S1_8 && grid.x.is_multiple_of(16) && grid.y.is_multiple_of(16) {
                    want.push("decoder");
                }
                if scale == Scale::S1_1 && !net.fusion().is_identity() {
                    want.push("fused-heads");
                }
                want.push("head");
                assert_eq!(
                    info.native_kernels, want,
                    "{what} {scale}: a freshly exported graph runs every native kernel"
                );
            }
            let expected = tch_logits(net, &x, scale).unwrap();
            let c = engine.complete(occ.view(), scale, Want::LOGITS).unwrap();
            let got = c.logits.as_ref().unwrap();
            let a = Agreement::of(expected.view(), got.view()).unwrap();
            assert!(
                a.passes(),
                "{what}, {lower:?}, {kernels}, scale {scale}: {a}"
            );
            assert_eq!(
                c.labels,
                observed_classes(got.view(), occ.view()),
                "{what} {kernels} {scale}: labels are not the arg-max of the logits under the \
                 observed-voxel rule"
            );
            // Labels alone (the fast path) must be the same labels.
            let l = engine.complete(occ.view(), scale, Want::LABELS).unwrap();
            assert_eq!(
                l.labels, c.labels,
                "{what} {kernels} {scale}: labels-only call differs"
            );
        }
    }
}

#[test]
fn random_init_matches_tch_at_every_scale() {
    let net = random_net(GRID, Variant::Multiscale, 1).unwrap();
    for lower in lowerings() {
        assert_golden(&net, lower, "random init");
    }
}

/// 24 x 24: the 1:8 maps are 3 x 3, too odd for 2x2 Winograd tiles, so the native chain stops after
/// `Encoder_block3` and ORT runs from there.
#[test]
fn a_chain_that_stops_early_still_matches_tch() {
    let grid = GridDims::new(24, 24, 16);
    let net = random_net(grid, Variant::Multiscale, 4).unwrap();
    assert_golden_on(&net, grid, lowerings()[1], "24x24 grid");
}

#[test]
fn briefly_trained_matches_tch_at_every_scale() {
    let net = random_net(GRID, Variant::Multiscale, 2).unwrap();
    briefly_train(&net, 3, 2, 20).unwrap();
    // Training must have moved the BatchNorm statistics, or BN folding is not being tested.
    let var = net.param("seg_head_1_1.bn2.1.running_var").unwrap();
    assert!((var - 1.0).abs().max().double_value(&[]) > 1e-3);
    for lower in lowerings() {
        assert_golden(&net, lower, "briefly trained");
    }
}

/// The 1:1 graph with the 1:2 and 1:4 heads' log-probabilities fused in: the Reshape-Expand
/// upsampling and LogSoftmax in ORT, the fused arg-max of the native head (with a decoder that has
/// three outputs on 32 x 32, an ORT trunk that has three on 24 x 24), all against tch; and with the
/// 1:8 head's as well (the 1:4 head then gated by it on the native path).
#[test]
fn fused_coarse_heads_match_tch() {
    use lmsc_trainer::model::Fusion;
    let two = [(Scale::S1_2, 1.5), (Scale::S1_4, 0.5)];
    let three = [(Scale::S1_2, 1.5), (Scale::S1_4, 0.5), (Scale::S1_8, 0.75)];
    for (grid, seed, terms) in [
        (GRID, 6, &two[..]),
        (GridDims::new(24, 24, 16), 7, &two[..]),
        (GRID, 8, &three[..]),
    ] {
        let mut net = random_net(grid, Variant::Multiscale, seed).unwrap();
        briefly_train(&net, 2, 2, 30).unwrap();
        net.set_fusion(Fusion::new(terms)).unwrap();
        // The fusion, and its last term, must change the 1:1 output, or the test compares nothing new.
        let (x, _) = occupancy(1, grid, 0.02, 3).unwrap();
        let fused = tch_logits(&net, &x, Scale::S1_1).unwrap();
        let with = |terms: &[(Scale, f32)]| {
            let mut p = random_net(grid, Variant::Multiscale, seed).unwrap();
            p.vs.copy(&net.vs).unwrap();
            p.set_fusion(Fusion::new(terms)).unwrap();
            argmax_classes(tch_logits(&p, &x, Scale::S1_1).unwrap().view())
        };
        let fused = argmax_classes(fused.view());
        assert_ne!(fused, with(&[]));
        assert_ne!(fused, with(&terms[..terms.len() - 1]));
        for lower in &lowerings()[..2] {
            assert_golden_on(&net, grid, *lower, &format!("fused {terms:?}, {grid}"));
        }
    }
}

#[test]
fn single_scale_model_exports_only_1_1() {
    let net = random_net(GRID, Variant::SingleScale, 3).unwrap();
    briefly_train(&net, 2, 1, 30).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let m = export_net(
        &net,
        &Provenance::default(),
        dir.path(),
        &ExportOptions::default(),
    )
    .unwrap();
    assert_eq!(m.model, "LMSCNet-SS");
    assert_eq!(m.graphs.len(), 1);
    assert_eq!(m.graphs[0].scale, Scale::S1_1.name());
    assert_golden(&net, LowerOptions::default(), "single scale");
}

/// The int8 trunk (`Kernels::NativeInt8`) from calibrated ranges: close to tch, not equal (the tiny
/// random net has many near-ties, hence the loose arg-max bound). Its error is
/// bounded by the uint8 step of each activation range; a wrong scale or zero point gives errors of the
/// order of the logits themselves.
#[test]
fn int8_trunk_stays_close_to_tch() {
    if Isa::detect().is_portable() {
        eprintln!("no AVX2+FMA: the native path (and so the int8 trunk) does not run on this CPU");
        return;
    }
    let net = random_net(GRID, Variant::Multiscale, 3).unwrap();
    briefly_train(&net, 3, 2, 21).unwrap();
    let (x, occ) = occupancy(2, GRID, 0.01, 12).unwrap();
    let (calib, _) = occupancy(4, GRID, 0.01, 13).unwrap();
    let calibration = lmsc_trainer::export::Calibration::measure(&net, &calib, 2).unwrap();

    let plain = tempfile::tempdir().unwrap();
    export_net(
        &net,
        &Provenance::default(),
        plain.path(),
        &ExportOptions::default(),
    )
    .unwrap();
    let err = Engine::open_with(
        plain.path(),
        &EngineOptions {
            kernels: Kernels::NativeInt8,
            ..Default::default()
        },
    )
    .expect_err("an uncalibrated graph cannot run an int8 trunk");
    assert!(format!("{err:#}").contains("--calibrate"), "{err:#}");

    let dir = tempfile::tempdir().unwrap();
    let opts = ExportOptions {
        calibration: Some(calibration),
        ..Default::default()
    };
    export_net(&net, &Provenance::default(), dir.path(), &opts).unwrap();
    // Every layer in int8, whatever the exporter chose to keep in float: the rounding under test.
    let engine = Engine::open_with(
        dir.path(),
        &EngineOptions {
            threads: Some(1),
            kernels: Kernels::NativeInt8,
            int8_float: Some(Vec::new()),
            ..Default::default()
        },
    )
    .unwrap();
    for scale in engine.scales() {
        let info = engine.info(scale).unwrap();
        assert!(
            info.native_kernels.contains(&"int8-trunk"),
            "{scale}: {:?}",
            info.native_kernels
        );
        assert_eq!(info.int8_float.as_deref(), Some(&[][..]), "{scale}");
        let expected = tch_logits(&net, &x, scale).unwrap();
        let c = engine.complete(occ.view(), scale, Want::LOGITS).unwrap();
        let got = c.logits.as_ref().unwrap();
        let a = Agreement::of(expected.view(), got.view()).unwrap();
        let mean_abs: f64 = expected
            .iter()
            .zip(got.iter())
            .map(|(e, g)| (*e as f64 - *g as f64).abs())
            .sum::<f64>()
            / expected.len() as f64;
        assert!(
            mean_abs <= 0.02 * a.max_abs_logit && a.argmax >= 0.9,
            "{scale}: mean |diff| {mean_abs:.3e}, {a}"
        );
        assert!(
            a.max_abs_diff > 0.0,
            "{scale}: bit-identical to float, so nothing was quantized"
        );
    }
}

/// The manifest's sha256 of the graph at `scale` (what `tuning.json` entries are keyed by).
fn graph_sha(m: &lmsc_trainer::export::Manifest, scale: Scale) -> String {
    m.graphs
        .iter()
        .find(|g| g.scale == scale.name())
        .and_then(|g| g.sha256.clone())
        .expect("the exporter records every graph's sha256")
}

/// Exports `net` with activation ranges (and so the measured int8 float layers) from `frames` random
/// calibration grids; the directory, its manifest and the grids.
fn export_calibrated(
    net: &Net,
    frames: usize,
    seed: i64,
) -> (
    tempfile::TempDir,
    lmsc_trainer::export::Manifest,
    ndarray::Array4<u8>,
) {
    let (calib, _) = occupancy(frames, GRID, 0.01, seed).unwrap();
    let calibration = lmsc_trainer::export::Calibration::measure(net, &calib, 2).unwrap();
    let grids = calibration.grids.clone();
    let dir = tempfile::tempdir().unwrap();
    let opts = ExportOptions {
        calibration: Some(calibration),
        ..Default::default()
    };
    let m = export_net(net, &Provenance::default(), dir.path(), &opts).unwrap();
    (dir, m, grids)
}

/// The exporter's measured choice of float layers ([`lmsc_trainer::export::int8_float`]): each graph
/// records one, the engine uses it, and with it int8 keeps at least the target share of labels equal to
/// float on the calibration grids it was measured on.
#[test]
fn int8_float_layers_chosen_at_export_hold_the_target() {
    if Isa::detect().is_portable() {
        eprintln!(
            "NOT exercised: no AVX2+FMA, so the native path (and the int8 trunk) does not run here"
        );
        return;
    }
    let net = random_net(GRID, Variant::Multiscale, 5).unwrap();
    briefly_train(&net, 3, 2, 23).unwrap();
    let (dir, _, grids) = export_calibrated(&net, 4, 14);
    let open = |kernels| {
        Engine::open_with(
            dir.path(),
            &EngineOptions {
                threads: Some(1),
                kernels,
                ..Default::default()
            },
        )
        .unwrap()
    };
    let (float, int8) = (open(Kernels::Native), open(Kernels::NativeInt8));
    let mut rounded = false;
    for scale in int8.scales() {
        let layers = int8.info(scale).unwrap().int8_float.clone();
        let layers = layers.unwrap_or_else(|| panic!("{scale}: no int8 trunk"));
        let a = float.complete(grids.view(), scale, Want::LOGITS).unwrap();
        let b = int8.complete(grids.view(), scale, Want::LOGITS).unwrap();
        let same = a
            .labels
            .iter()
            .zip(b.labels.iter())
            .filter(|(x, y)| x == y)
            .count() as f64
            / a.labels.len() as f64;
        eprintln!(
            "{scale}: float layers {layers:?}, {:.3}% equal",
            100.0 * same
        );
        assert!(
            same >= lmsc_trainer::export::int8_float::TARGET,
            "{scale}: {:.3}% with {layers:?}",
            100.0 * same
        );
        rounded |= a.logits != b.logits;
    }
    // Some layer was left to int8 somewhere; all in float would pass the target trivially.
    assert!(rounded, "every graph kept its whole trunk in float");
}

/// `--kernels auto` runs the int8 trunk exactly where `tuning.json` records it winning on this host
/// for that graph, float elsewhere and for any graph or CPU it does not name.
#[test]
fn auto_runs_what_the_tuning_file_measured_for_this_host() {
    use lmsc_runtime::engine::tuning::{cpu_model, Entry, Tuning};
    if Isa::detect().is_portable() {
        eprintln!(
            "NOT exercised: no AVX2+FMA, so the native path (and the int8 trunk) does not run here"
        );
        return;
    }
    let net = random_net(GRID, Variant::Multiscale, 6).unwrap();
    let (dir, m, _) = export_calibrated(&net, 2, 15);
    let kernels_at = |scale: Scale| {
        let e = Engine::open_with(
            dir.path(),
            &EngineOptions {
                threads: Some(1),
                kernels: Kernels::Auto,
                ..Default::default()
            },
        )
        .unwrap();
        e.info(scale)
            .unwrap()
            .native_kernels
            .contains(&"int8-trunk")
    };
    // No tuning file: float everywhere.
    assert!(!Scale::ALL.iter().any(|&s| kernels_at(s)));
    let sha = |scale: Scale| graph_sha(&m, scale);
    let isa = Isa::detect().name().to_string();
    let mut t = Tuning::default();
    t.record(Entry::new(
        cpu_model(),
        isa.clone(),
        1,
        Scale::S1_4,
        sha(Scale::S1_4),
        &[0.8, 0.85],
    ));
    t.record(Entry::new(
        cpu_model(),
        isa.clone(),
        1,
        Scale::S1_8,
        sha(Scale::S1_8),
        &[0.9, 1.01],
    ));
    // Another CPU's win, and a win recorded for a graph that is not this one.
    t.record(Entry::new(
        "another CPU".into(),
        isa.clone(),
        1,
        Scale::S1_2,
        sha(Scale::S1_2),
        &[0.5],
    ));
    t.record(Entry::new(
        cpu_model(),
        isa,
        1,
        Scale::S1_1,
        "0".repeat(64),
        &[0.5],
    ));
    t.write(dir.path()).unwrap();
    let got: Vec<bool> = Scale::ALL.iter().map(|&s| kernels_at(s)).collect();
    assert_eq!(
        got,
        [false, false, true, false],
        "int8 at 1:1, 1:2, 1:4, 1:8"
    );
}

/// The float path runs the encoder blocks as Winograd convolutions unless `tuning.json` records ORT
/// beating them in every round on this host for that graph; the labels do not depend on it.
#[test]
fn native_leaves_the_encoder_to_ort_only_where_the_tuning_file_measured_it_faster() {
    use lmsc_runtime::engine::tuning::{cpu_model, Entry, Tuning};
    if Isa::detect().is_portable() {
        eprintln!("NOT exercised: no AVX2+FMA, so the native path does not run here");
        return;
    }
    let net = random_net(GRID, Variant::Multiscale, 7).unwrap();
    let (dir, m, _) = export_calibrated(&net, 2, 16);
    let open = || {
        Engine::open_with(
            dir.path(),
            &EngineOptions {
                threads: Some(1),
                ..Default::default()
            },
        )
        .unwrap()
    };
    let winograd = |e: &Engine, s: Scale| {
        e.info(s)
            .unwrap()
            .native_kernels
            .contains(&"winograd-encoder")
    };
    let before = open();
    assert!(Scale::ALL.iter().all(|&s| winograd(&before, s)));
    let sha = |scale: Scale| graph_sha(&m, scale);
    let isa = Isa::detect().name().to_string();
    let mut t = Tuning::default();
    let entry = |scale: Scale, encoder: &[f64]| {
        Entry::new(cpu_model(), isa.clone(), 1, scale, sha(scale), &[1.0]).with_encoder(encoder)
    };
    t.record(entry(Scale::S1_4, &[1.1, 1.2]));
    t.record(entry(Scale::S1_8, &[0.9, 1.2]));
    t.write(dir.path()).unwrap();
    let after = open();
    let got: Vec<bool> = Scale::ALL.iter().map(|&s| winograd(&after, s)).collect();
    assert_eq!(
        got,
        [true, true, false, true],
        "Winograd at 1:1, 1:2, 1:4, 1:8"
    );
    let (_, occ) = occupancy(1, GRID, 0.02, 3).unwrap();
    for s in Scale::ALL {
        let a = before.complete(occ.view(), s, Want::LABELS).unwrap();
        let b = after.complete(occ.view(), s, Want::LABELS).unwrap();
        assert_eq!(a.labels, b.labels, "{s}: the encoder's path moved labels");
    }
}

/// The observed-voxel rule is one rule in three places: the native head's fused arg-max and the ONNX
/// Runtime path (the engine's default) give the labels of the runtime's `relabel_observed` on the raw
/// labels and logits, which equal the trainer's `observed_labels` on the same logits, at every scale;
/// and no voxel the scan hit is left empty.
#[test]
fn observed_rule_agrees_between_trainer_and_runtime() {
    use lmsc_runtime::observed::relabel_observed_batch;
    use lmsc_trainer::train::evaluate::{observed_labels, to_u8};
    let net = random_net(GRID, Variant::Multiscale, 3).unwrap();
    let dir = tempfile::tempdir().unwrap();
    export_net(
        &net,
        &Provenance::default(),
        dir.path(),
        &ExportOptions::default(),
    )
    .unwrap();
    let (x, occ) = occupancy(2, GRID, 0.05, 5).unwrap();
    let open = |kernels, observed| {
        Engine::open_with(
            dir.path(),
            &EngineOptions {
                threads: Some(1),
                kernels,
                observed,
                ..Default::default()
            },
        )
        .unwrap()
    };
    let raw = open(Kernels::Onnx, false);
    let ruled = [open(Kernels::Onnx, true), open(Kernels::Native, true)];
    let mut changed_total = 0;
    for scale in raw.scales() {
        let c = raw.complete(occ.view(), scale, Want::LOGITS).unwrap();
        let logits = c.logits.unwrap();
        assert_eq!(c.labels, argmax_classes(logits.view()), "{scale}: rule off");
        let mut labels = c.labels.clone();
        changed_total +=
            relabel_observed_batch(labels.view_mut(), logits.view(), occ.view()).unwrap();
        let shape: Vec<i64> = logits.shape().iter().map(|&d| d as i64).collect();
        let t = tch::Tensor::from_slice(logits.as_slice().unwrap()).view(shape.as_slice());
        let ours = to_u8(&observed_labels(&t, &x, scale).unwrap()).unwrap();
        assert_eq!(
            labels.iter().copied().collect::<Vec<_>>(),
            ours,
            "{scale}: the trainer's and the runtime's observed labels differ"
        );
        for engine in &ruled {
            let path = match engine.info(scale).unwrap().native_isa {
                Some(_) => "native",
                None => "onnx",
            };
            // Labels alone: the native head applies the rule without being asked for logits.
            let got = engine.complete(occ.view(), scale, Want::LABELS).unwrap();
            assert_eq!(
                got.labels, labels,
                "{scale} {path}: the engine's rule differs"
            );
        }
        let s = scale.factor();
        for ((b, gx, gy, gz), &v) in occ.indexed_iter() {
            if v == 1 {
                assert_ne!(
                    labels[[b, gx / s, gy / s, gz / s]],
                    0,
                    "{scale}: a hit voxel stayed empty"
                );
            }
        }
    }
    // A random network calls about one voxel in 20 empty, hit ones among them: the rule must change some.
    assert!(
        changed_total > 0,
        "the rule changed nothing: the test would not see it broken"
    );
}
