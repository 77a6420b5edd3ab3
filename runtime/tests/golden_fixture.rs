//! The runtime against libtorch without libtorch: tests/fixtures/golden/ holds graphs exported by the
//! trainer from a briefly trained tiny LMSCNet (16x16x8), an input grid and the tch eval-mode logits per
//! scale. Regenerate with `cargo run -p lmsc-tests --example make_golden`.

use lmsc_runtime::engine::{Engine, EngineOptions, Kernels, Want};
use lmsc_runtime::formats::npy::read_npy;
use lmsc_runtime::native::simd::Isa;
use lmsc_runtime::observed::relabel_observed_batch;
use ndarray::{Axis, Ix4, Ix5};
use std::path::PathBuf;

#[test]
fn engine_reproduces_tch_logits_at_every_scale() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/golden");
    for kernels in [Kernels::Native, Kernels::Onnx] {
        check_fixture(&dir, kernels);
    }
}

fn check_fixture(dir: &std::path::Path, kernels: Kernels) {
    let engine = Engine::open_with(
        dir,
        &EngineOptions {
            threads: Some(1),
            kernels,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(engine.scales().len(), 4, "the fixture has all four scales");
    let input = read_npy::<u8>(&dir.join("input.npy"))
        .unwrap()
        .into_dimensionality::<Ix4>()
        .unwrap();
    for scale in engine.scales() {
        let native = engine.info(scale).unwrap().native_isa.is_some();
        assert_eq!(
            native,
            kernels == Kernels::Native && !Isa::detect().is_portable(),
            "scale {scale}, kernels {kernels}: the fixture must carry lmsc.native (regenerate it)"
        );
        let expected = read_npy::<f32>(&dir.join(format!("expected_logits_{scale}.npy")))
            .unwrap()
            .into_dimensionality::<Ix5>()
            .unwrap();
        let c = engine.complete(input.view(), scale, Want::LOGITS).unwrap();
        let got = c.logits.as_ref().unwrap();
        assert_eq!(got.shape(), expected.shape(), "scale {scale}");
        let max_logit = expected.iter().fold(0f32, |m, v| m.max(v.abs()));
        let max_diff = expected
            .iter()
            .zip(got.iter())
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            max_diff <= 1e-4 * (1.0 + max_logit),
            "scale {scale} ({kernels}): max |logit diff| {max_diff} (max |logit| {max_logit})"
        );
        // First index wins ties, as in torch.argmax and the graphs' ArgMax.
        let argmax = |a: &ndarray::Array5<f32>| {
            a.map_axis(Axis(1), |v| {
                (0..v.len()).fold(0usize, |best, i| if v[i] > v[best] { i } else { best }) as u8
            })
        };
        // The engine's labels follow the observed-voxel rule (its default), so the reference does too.
        let observed = |a: &ndarray::Array5<f32>| {
            let mut l = argmax(a);
            relabel_observed_batch(l.view_mut(), a.view(), input.view()).unwrap();
            l
        };
        let reference = observed(&expected);
        let same = reference
            .iter()
            .zip(c.labels.iter())
            .filter(|(a, b)| a == b)
            .count();
        assert!(
            same as f64 >= 0.9999 * reference.len() as f64,
            "scale {scale}: labels agree with tch on {same} of {} voxels",
            reference.len()
        );
        assert_eq!(
            c.labels,
            observed(got),
            "scale {scale}: labels are not the arg-max of the logits under the observed-voxel rule"
        );
    }
}
