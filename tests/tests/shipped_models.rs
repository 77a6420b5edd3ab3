//! The committed `models/` at full size (256x256x32), every scale, on the two real fixture scans and one
//! simulated scan: the native kernels against ONNX Runtime end to end (labels >= 99.99% equal, logits
//! within the golden tolerance), the int8 trunk against float (labels >= 99.8% equal), and `auto` running
//! exactly the path it says it chose. The golden
//! tests check the same paths on a tiny network; this is what a user runs.

use lmsc_runtime::engine::{Completion, Engine, EngineOptions, Gate, Kernels, Want};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::{GridDims, Scale};
use lmsc_runtime::native::simd::Isa;
use lmsc_runtime::voxelize::voxelize;
use ndarray::Array3;
use std::io::Read;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The shipped models with `kernels`; the 1:1 head ungated (the exact path every kernel must agree on)
/// unless `gate` says otherwise.
fn open_gated(kernels: Kernels, gate: Gate) -> Engine {
    Engine::open_with(
        root().join("models"),
        &EngineOptions {
            kernels,
            gate,
            ..Default::default()
        },
    )
    .unwrap_or_else(|e| panic!("models/ with --kernels {kernels} --gate {gate:?}: {e:#}"))
}

fn open(kernels: Kernels) -> Engine {
    open_gated(kernels, Gate::Off)
}

fn grid_of(points: &[[f32; 4]]) -> Array3<u8> {
    let v = voxelize(points, None, GridDims::SEMANTIC_KITTI).unwrap();
    Array3::from_shape_vec((v.dims.x, v.dims.y, v.dims.z), v.grid).unwrap()
}

fn real_scan(name: &str) -> Vec<[f32; 4]> {
    let gz = root().join(format!(
        "runtime/tests/fixtures/semantickitti/{name}.bin.gz"
    ));
    let mut bytes = Vec::new();
    flate2::read::GzDecoder::new(std::fs::File::open(&gz).unwrap())
        .read_to_end(&mut bytes)
        .unwrap();
    let tmp = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(tmp.path(), &bytes).unwrap();
    read_scan(tmp.path()).unwrap()
}

fn simulated_scan(dir: &Path) -> Vec<[f32; 4]> {
    let opts = lmsc_datagen::synth::SynthOptions {
        sequences: 1,
        frames_per_sequence: 1,
        seed: 7,
        ssc_labels: false,
        ..Default::default()
    };
    lmsc_datagen::synth::generate(dir, &opts, false).unwrap();
    read_scan(&dir.join("sequences/00/velodyne/000000.bin")).unwrap()
}

fn share_equal(a: &Completion, b: &Completion) -> f64 {
    let same = a
        .labels
        .iter()
        .zip(b.labels.iter())
        .filter(|(x, y)| x == y)
        .count();
    same as f64 / a.labels.len() as f64
}

#[test]
fn shipped_models_agree_across_kernels_at_full_size() {
    if Isa::detect().is_portable() {
        eprintln!(
            "NOT exercised: this CPU has no AVX2+FMA, so --kernels native runs ONNX Runtime alone"
        );
        return;
    }
    eprintln!("{}", lmsc_runtime::native::simd::coverage_line());
    let sim = tempfile::tempdir().unwrap();
    let frames = [
        ("real 00/000000", grid_of(&real_scan("000000"))),
        ("real 00/000005", grid_of(&real_scan("000005"))),
        ("simulated", grid_of(&simulated_scan(sim.path()))),
    ];
    let (native, onnx, int8, auto, gated) = (
        open(Kernels::Native),
        open(Kernels::Onnx),
        open(Kernels::NativeInt8),
        open(Kernels::Auto),
        open_gated(Kernels::Native, Gate::On),
    );
    let mut failures = Vec::new();
    // The encoder blocks after the first run natively (Winograd) on the float path except where
    // models/tuning.json measured ORT faster on this CPU, so the comparisons below cover the Winograd
    // blocks at full size wherever they run; at least one scale must run them.
    let tuning = lmsc_runtime::engine::tuning::Tuning::read(&root().join("models")).unwrap();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut winograd_somewhere = false;
    for scale in Scale::ALL {
        let kernels = &native.info(scale).unwrap().native_kernels;
        let bytes =
            std::fs::read(root().join(format!("models/lmsc_{}.onnx", scale.name()))).unwrap();
        let ort_measured_faster = tuning
            .entry_for(
                &lmsc_runtime::engine::tuning::cpu_model(),
                Isa::detect().name(),
                threads,
                &lmsc_runtime::manifest::sha256_hex(&bytes),
            )
            .is_some_and(|e| e.encoder_ort);
        let winograd = kernels.contains(&"winograd-encoder");
        winograd_somewhere |= winograd;
        if winograd == ort_measured_faster {
            failures.push(format!(
                "{scale}: the float path runs {kernels:?}, but models/tuning.json says the encoder \
                 blocks belong to {} on this CPU",
                if ort_measured_faster { "ORT" } else { "Winograd" }
            ));
        }
    }
    if !winograd_somewhere {
        failures.push("no scale runs the Winograd encoder blocks: nothing covers them".into());
    }
    for (name, grid) in &frames {
        for scale in Scale::ALL {
            let a = native
                .complete_one(grid.view(), scale, Want::LOGITS)
                .unwrap();
            let b = onnx.complete_one(grid.view(), scale, Want::LOGITS).unwrap();
            let (la, lb) = (a.logits.as_ref().unwrap(), b.logits.as_ref().unwrap());
            let max_logit = lb.iter().fold(0f32, |m, v| m.max(v.abs()));
            let max_diff = la
                .iter()
                .zip(lb.iter())
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            let equal = share_equal(&a, &b);
            let q = int8.complete_one(grid.view(), scale, Want::LABELS).unwrap();
            let int8_equal = share_equal(&q, &a);
            eprintln!(
                "{name} {scale}: native vs onnx labels {:.4}% equal, max |logit diff| {max_diff:.2e} \
                 (max |logit| {max_logit:.1}); int8 vs float {:.3}%",
                100.0 * equal,
                100.0 * int8_equal
            );
            if equal < 0.9999 {
                failures.push(format!("{name} {scale}: native vs onnx labels {equal}"));
            }
            if max_diff > 1e-4 * (1.0 + max_logit) {
                failures.push(format!("{name} {scale}: logits differ by {max_diff}"));
            }
            if int8_equal < 0.998 {
                failures.push(format!("{name} {scale}: int8 vs float labels {int8_equal}"));
            }
            // The gated 1:1 head (issue 41) against the exact one; coarser scales are never gated.
            let g = gated
                .complete_one(grid.view(), scale, Want::LABELS)
                .unwrap();
            let gated_equal = share_equal(&g, &a);
            eprintln!(
                "{name} {scale}: gated vs ungated labels {:.4}%",
                100.0 * gated_equal
            );
            let floor = if scale == Scale::S1_1 { 0.9995 } else { 1.0 };
            if gated_equal < floor {
                failures.push(format!(
                    "{name} {scale}: gated vs ungated labels {gated_equal}"
                ));
            }
            // --kernels auto: exactly the path models/tuning.json records for this CPU (float without one).
            let chosen = auto.complete_one(grid.view(), scale, Want::LABELS).unwrap();
            let tuned = auto
                .info(scale)
                .unwrap()
                .native_kernels
                .contains(&"int8-trunk");
            if name.starts_with("real 00/000000") {
                eprintln!(
                    "--kernels auto at {scale} on this CPU: {}",
                    if tuned { "int8" } else { "float" }
                );
            }
            let (want, what) = if tuned {
                (&q, "native-int8")
            } else {
                (&a, "native")
            };
            if chosen.labels != want.labels {
                failures.push(format!("{name} {scale}: --kernels auto is not {what}"));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// `Engine::warm_up` (a full grid through every scale) leaves no trace: on a real scan each scale then
/// gives bit for bit what a fresh engine gives, gated or not. A gated head that read the warm-up's
/// scratch outside its sets would differ; the gate must have skipped part of the grid for that to
/// mean anything.
#[test]
fn a_warmed_up_engine_gives_what_a_fresh_one_gives() {
    if Isa::detect().is_portable() {
        eprintln!("NOT exercised: this CPU has no AVX2+FMA, so nothing is gated");
        return;
    }
    let grid = grid_of(&real_scan("000005"));
    for gate in [Gate::On, Gate::Off] {
        let (fresh, warmed) = (
            open_gated(Kernels::Native, gate),
            open_gated(Kernels::Native, gate),
        );
        let times = warmed.warm_up().unwrap();
        let scales: Vec<Scale> = times.iter().map(|&(s, _)| s).collect();
        assert_eq!(
            scales,
            warmed.scales(),
            "{gate:?}: one warm-up run per scale"
        );
        for scale in warmed.scales() {
            let want = fresh
                .complete_one(grid.view(), scale, Want::LOGITS)
                .unwrap();
            let got = warmed
                .complete_one(grid.view(), scale, Want::LOGITS)
                .unwrap();
            assert!(got.labels == want.labels, "{gate:?} {scale}: labels differ");
            let bits = |c: &Completion| -> Vec<u32> {
                c.logits
                    .as_ref()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_bits())
                    .collect()
            };
            assert!(bits(&got) == bits(&want), "{gate:?} {scale}: logits differ");
        }
        if gate == Gate::On {
            let [labelled, _] = warmed.last_gate(Scale::S1_1).expect("1:1 was gated");
            assert!(labelled < 0.5, "the gate labelled {labelled} of the grid");
        }
    }
}
