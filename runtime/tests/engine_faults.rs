//! Graphs that lie about themselves, and one engine shared by several threads.
//!
//! A graph whose `lmsc.*` metadata names another grid, scale or class count than its tensors must give a
//! clear error (at open when the shapes show it, at the first call when they are symbolic), never output
//! of the wrong shape or meaning.

#[path = "common/graph_meta.rs"]
mod graph_meta;

use lmsc_runtime::engine::{Engine, EngineOptions, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use ndarray::Array4;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn options() -> EngineOptions {
    EngineOptions {
        threads: Some(1),
        ..Default::default()
    }
}

/// Writes `graph` with the metadata `edits` applied as `dir/lmsc_1_2.onnx`.
fn lying_graph(dir: &Path, graph: &str, edits: &[(&str, &str)]) -> PathBuf {
    let mut model = std::fs::read(fixtures().join(graph)).unwrap();
    for (k, v) in edits {
        model = graph_meta::with_key(&model, k, Some(v));
    }
    let path = dir.join("lmsc_1_2.onnx");
    std::fs::write(&path, model).unwrap();
    path
}

fn open_err(path: &Path) -> String {
    format!("{:#}", Engine::open_with(path, &options()).unwrap_err())
}

/// 19 entries of each class table, so only the tensor shapes contradict `lmsc.num_classes = 19`.
fn nineteen_classes() -> [(&'static str, String); 4] {
    let names: Vec<String> = (0..19).map(|i| format!("c{i}")).collect();
    [
        ("lmsc.num_classes", "19".to_string()),
        ("lmsc.class_names", serde_json::to_string(&names).unwrap()),
        (
            "lmsc.class_colors",
            serde_json::to_string(&vec![[1u8, 2, 3]; 19]).unwrap(),
        ),
        (
            "lmsc.inverse_learning_map",
            serde_json::to_string(&(0..19u16).collect::<Vec<_>>()).unwrap(),
        ),
    ]
}

#[test]
fn metadata_rewrite_keeps_an_honest_graph_working() {
    // The rewriter itself: re-setting a key to its own value must give a graph that opens and runs.
    let dir = tempfile::tempdir().unwrap();
    let p = lying_graph(
        dir.path(),
        "contract/lmsc_1_2.onnx",
        &[("lmsc.num_classes", "20")],
    );
    let e = Engine::open_with(&p, &options()).unwrap();
    let c = e
        .complete(
            Array4::zeros((1, 16, 16, 8)).view(),
            Scale::S1_2,
            Want::LABELS,
        )
        .unwrap();
    assert_eq!(c.labels.shape(), &[1, 8, 8, 4]);
}

#[test]
fn another_grid_than_the_input_shape_is_refused_at_open() {
    let dir = tempfile::tempdir().unwrap();
    let p = lying_graph(
        dir.path(),
        "contract/lmsc_1_2.onnx",
        &[
            ("lmsc.grid_dims", "32x32x8"),
            ("lmsc.output_dims", "16x16x4"),
        ],
    );
    let err = open_err(&p);
    assert!(
        err.contains("lmsc_1_2.onnx: `occupancy` has shape")
            && err.contains("expected [N, 32, 32, 8]"),
        "{err}"
    );
    // Output dims that do not follow from the grid and scale.
    let p = lying_graph(
        dir.path(),
        "contract/lmsc_1_2.onnx",
        &[("lmsc.output_dims", "4x4x2")],
    );
    let err = open_err(&p);
    assert!(
        err.contains("lmsc.output_dims 4x4x2 does not match grid 16x16x8 at scale 1_2"),
        "{err}"
    );
}

#[test]
fn another_class_count_than_the_logits_is_refused_at_open() {
    let dir = tempfile::tempdir().unwrap();
    let edits = nineteen_classes();
    let edits: Vec<(&str, &str)> = edits.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let p = lying_graph(dir.path(), "contract/lmsc_1_2.onnx", &edits);
    let err = open_err(&p);
    assert!(
        err.contains("`logits` has shape") && err.contains("expected [N, 19, 8, 8, 4]"),
        "{err}"
    );
    // The count alone, with tables of 20: the tables disagree first.
    let p = lying_graph(
        dir.path(),
        "contract/lmsc_1_2.onnx",
        &[("lmsc.num_classes", "19")],
    );
    let err = open_err(&p);
    assert!(
        err.contains("lmsc.class_names has 20 entries but lmsc.num_classes is 19"),
        "{err}"
    );
}

#[test]
fn a_manifest_that_disagrees_with_its_graphs_is_refused() {
    let src = fixtures().join("contract");
    let manifest = std::fs::read_to_string(src.join("manifest.json")).unwrap();
    for (from, to, needle) in [
        (
            "\"num_classes\": 20",
            "\"num_classes\": 19",
            "manifest num_classes 19 but lmsc_1_8.onnx has 20",
        ),
        (
            "16,\n    16,\n    8",
            "32,\n    32,\n    8",
            "manifest grid_dims 32x32x8 but the graphs expect 16x16x8",
        ),
    ] {
        assert!(
            manifest.contains(from),
            "fixture manifest changed: {manifest}"
        );
        let dir = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let p = e.unwrap().path();
            std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
        }
        std::fs::write(dir.path().join("manifest.json"), manifest.replace(from, to)).unwrap();
        let err = open_err(dir.path());
        assert!(err.contains(needle), "{err}");
    }
}

#[test]
fn symbolic_axes_with_honest_metadata_work() {
    let e = Engine::open_with(fixtures().join("dynamic_axes.onnx"), &options()).unwrap();
    assert_eq!(e.grid(), GridDims::new(16, 16, 8));
    let c = e
        .complete(
            Array4::zeros((2, 16, 16, 8)).view(),
            Scale::S1_2,
            Want::LOGITS,
        )
        .unwrap();
    assert_eq!(c.labels.shape(), &[2, 8, 8, 4]);
    assert_eq!(c.logits.unwrap().shape(), &[2, 20, 8, 8, 4]);
}

#[test]
fn symbolic_axes_with_a_lying_grid_fail_on_the_first_call() {
    let dir = tempfile::tempdir().unwrap();
    // The shapes cannot show this lie, so the graph opens; a real 16x16x8 scan is then refused by name.
    let p = lying_graph(
        dir.path(),
        "dynamic_axes.onnx",
        &[
            ("lmsc.grid_dims", "32x32x8"),
            ("lmsc.output_dims", "16x16x4"),
        ],
    );
    let e = Engine::open_with(&p, &options()).unwrap();
    let err = format!(
        "{:#}",
        e.complete(
            Array4::zeros((1, 16, 16, 8)).view(),
            Scale::S1_2,
            Want::LABELS
        )
        .unwrap_err()
    );
    assert_eq!(err, "input grid 16x16x8 but lmsc_1_2.onnx expects 32x32x8");
    // A lying scale: the graph really halves the grid, the metadata says it quarters it (on a grid the
    // declared output z of 4 allows). ONNX Runtime cannot run it, and the error names the graph.
    let p = lying_graph(
        dir.path(),
        "dynamic_axes.onnx",
        &[
            ("lmsc.scale", "1_4"),
            ("lmsc.grid_dims", "16x16x16"),
            ("lmsc.output_dims", "4x4x4"),
        ],
    );
    let e = Engine::open_with(&p, &options()).unwrap();
    for want in [Want::LABELS, Want::LOGITS] {
        let err = format!(
            "{:#}",
            e.complete(Array4::zeros((1, 16, 16, 16)).view(), Scale::S1_4, want)
                .unwrap_err()
        );
        assert!(
            err.starts_with("lmsc_1_2.onnx failed on a 1x16x16x16 batch"),
            "{err}"
        );
    }
}

#[test]
fn a_grid_too_large_to_allocate_is_refused_at_open() {
    let dir = tempfile::tempdir().unwrap();
    for (grid, out) in [
        ("4096x4096x512", "2048x2048x256"),
        ("4294967296x4294967296x8", "2147483648x2147483648x4"),
        ("0x0x0", "0x0x0"),
    ] {
        let p = lying_graph(
            dir.path(),
            "dynamic_axes.onnx",
            &[("lmsc.grid_dims", grid), ("lmsc.output_dims", out)],
        );
        let err = open_err(&p);
        assert!(
            err.contains(&format!("metadata lmsc.grid_dims=\"{grid}\" is malformed"))
                && err.contains("at most"),
            "{grid}: {err}"
        );
    }
}

#[test]
fn a_non_finite_grid_origin_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = lying_graph(
        dir.path(),
        "contract/lmsc_1_2.onnx",
        &[("lmsc.grid_origin", "[1e39, 0, 0]")],
    );
    let err = open_err(&p);
    assert!(
        err.contains("lmsc.grid_origin") && err.contains("finite"),
        "{err}"
    );
}

/// Seeded sparse occupancy.
fn occupancy(n: usize, seed: u64, g: GridDims) -> Array4<u8> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    Array4::from_shape_fn((n, g.x, g.y, g.z), |_| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        u8::from(s % 100 < 8)
    })
}

/// Four threads, each on its own input, cycling through every scale with logits and probabilities: the
/// same bits as the sequential results, with one session per graph (calls queue) and with two.
fn four_threads_match_sequential(models: &Path) {
    for sessions in [1, 2] {
        let opts = EngineOptions {
            sessions_per_graph: sessions,
            threads: Some(1),
            ..Default::default()
        };
        let e = Engine::open_with(models, &opts).unwrap();
        let scales = e.scales();
        let inputs: Vec<Array4<u8>> = (0..4).map(|i| occupancy(1, 40 + i, e.grid())).collect();
        let want = Want::LOGITS | Want::PROBABILITIES;
        let sequential: Vec<Vec<_>> = inputs
            .iter()
            .map(|o| {
                scales
                    .iter()
                    .map(|&s| e.complete(o.view(), s, want).unwrap())
                    .collect()
            })
            .collect();
        let parallel: Vec<Vec<_>> = std::thread::scope(|scope| {
            let handles: Vec<_> = inputs
                .iter()
                .enumerate()
                .map(|(t, o)| {
                    let (e, scales) = (&e, &scales);
                    scope.spawn(move || {
                        let mut out: Vec<Option<_>> = vec![None; scales.len()];
                        // Each thread starts at another scale, so different graphs run at once too.
                        for round in 0..3 * scales.len() {
                            let i = (t + round) % scales.len();
                            out[i] = Some(e.complete(o.view(), scales[i], want).unwrap());
                        }
                        out.into_iter().map(Option::unwrap).collect::<Vec<_>>()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (t, (s, p)) in sequential.iter().zip(&parallel).enumerate() {
            for (a, b) in s.iter().zip(p) {
                assert_eq!(a.labels, b.labels, "thread {t} scale {}", a.scale);
                assert_eq!(a.logits, b.logits, "thread {t} scale {}", a.scale);
                assert_eq!(
                    a.probabilities, b.probabilities,
                    "thread {t} scale {}",
                    a.scale
                );
            }
        }
    }
}

#[test]
fn four_threads_at_every_scale_match_sequential_contract_graphs() {
    four_threads_match_sequential(&fixtures().join("contract"));
}

/// The same on real exported LMSCNet graphs (the golden fixture: trainer export of a briefly trained
/// network on 16x16x8).
#[test]
fn four_threads_at_every_scale_match_sequential_exported_graphs() {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/golden");
    assert!(
        golden.join("manifest.json").is_file(),
        "missing {}",
        golden.display()
    );
    four_threads_match_sequential(&golden);
}

/// A graph whose `lmsc.native` description is broken: a clear error naming the fix, and the ORT path
/// (`Kernels::Onnx`) still opens it.
#[test]
fn broken_native_description_is_refused_with_a_way_out() {
    use lmsc_runtime::engine::Kernels;
    let dir = tempfile::tempdir().unwrap();
    let golden = "../../../tests/fixtures/golden/lmsc_1_8.onnx";
    let honest = std::fs::read(fixtures().join(golden)).unwrap();
    let spec =
        graph_meta::key(&honest, "lmsc.native").expect("the golden graphs carry lmsc.native");
    let missing_tensor = spec.replacen("\"input\":\"", "\"input\":\"no-such-tensor", 1);
    assert_ne!(missing_tensor, spec);
    for (value, expected) in [
        ("{not json", "not a valid kernel description"),
        (missing_tensor.as_str(), "no node produces tensor"),
    ] {
        let path = lying_graph(dir.path(), golden, &[("lmsc.native", value)]);
        let err = open_err(&path);
        assert!(
            err.contains(expected) && err.contains("lmsc_1_2.onnx"),
            "{err}"
        );
        let ort = Engine::open_with(
            &path,
            &EngineOptions {
                kernels: Kernels::Onnx,
                ..options()
            },
        )
        .unwrap();
        let occ = Array4::<u8>::zeros((1, 16, 16, 8));
        ort.complete(occ.view(), Scale::S1_8, Want::LABELS).unwrap();
    }
}
