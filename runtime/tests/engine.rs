//! Engine tests on the tiny contract graphs in tests/fixtures (16x16x8 grid, written by make_contract_graph.py).

use lmsc_runtime::engine::{Engine, EngineOptions, Optimization, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use ndarray::{Array3, Array4, Axis};
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn contract() -> PathBuf {
    fixtures().join("contract")
}

const GRID: GridDims = GridDims::new(16, 16, 8);

/// Seeded sparse occupancy (xorshift), a few percent occupied so every scale sees structure.
fn occupancy(n: usize, seed: u64) -> Array4<u8> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    Array4::from_shape_fn((n, GRID.x, GRID.y, GRID.z), |_| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        u8::from(s % 100 < 6)
    })
}

#[test]
fn engine_is_send_and_sync() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Engine>();
}

#[test]
fn opens_a_single_file() {
    let e = Engine::open(contract().join("lmsc_1_4.onnx")).unwrap();
    assert_eq!(e.scales(), vec![Scale::S1_4]);
    assert_eq!(e.grid(), GRID);
    let info = e.info(Scale::S1_4).unwrap();
    assert_eq!(info.output, GridDims::new(4, 4, 2));
    assert_eq!(info.num_classes, 20);
    assert_eq!(info.inverse_learning_map[1], 10);
    assert_eq!(info.class_colors[1], [100, 150, 245]);
    assert_eq!(info.model, "LMSCNet");
}

#[test]
fn opens_a_models_dir_and_picks_the_graph_for_each_scale() {
    let e = Engine::open(contract()).unwrap();
    assert_eq!(e.scales(), Scale::ALL.to_vec());
    assert_eq!(e.manifest().unwrap().num_classes, 20);
    let occ = occupancy(1, 3);
    for s in Scale::ALL {
        let info = e.info(s).unwrap();
        // Early exit: the 1:8 request runs the 1:8 graph, not the full network.
        assert_eq!(
            info.path.file_name().unwrap().to_str().unwrap(),
            format!("lmsc_{s}.onnx")
        );
        let c = e.complete(occ.view(), s, Want::LABELS).unwrap();
        let d = GRID.at(s).unwrap();
        assert_eq!(c.labels.shape(), &[1, d.x, d.y, d.z]);
        assert_eq!(c.dims, d);
    }
}

#[test]
fn filtered_open_loads_only_requested_scales() {
    let opts = EngineOptions {
        scales: Some(vec![Scale::S1_8]),
        ..Default::default()
    };
    let e = Engine::open_with(contract(), &opts).unwrap();
    assert_eq!(e.scales(), vec![Scale::S1_8]);
    let err = format!("{:#}", e.info(Scale::S1_1).unwrap_err());
    assert!(err.contains("not loaded"), "{err}");
}

#[test]
fn missing_scale_lists_available_ones() {
    let e = Engine::open(contract().join("lmsc_1_2.onnx")).unwrap();
    let occ = occupancy(1, 1);
    let err = format!(
        "{:#}",
        e.complete(occ.view(), Scale::S1_1, Want::LABELS)
            .unwrap_err()
    );
    assert!(
        err.contains("no graph for scale 1_1") && err.contains("available scales: 1_2"),
        "{err}"
    );
}

#[test]
fn foreign_graph_is_rejected_with_the_missing_key() {
    let err = format!(
        "{:#}",
        Engine::open(fixtures().join("not_lmsc.onnx")).unwrap_err()
    );
    assert!(
        err.contains("not_lmsc.onnx is not an LMSC graph: metadata key lmsc."),
        "{err}"
    );
}

#[test]
fn wrong_input_dtype_is_rejected() {
    let err = format!(
        "{:#}",
        Engine::open(fixtures().join("float_input.onnx")).unwrap_err()
    );
    assert!(
        err.contains("`occupancy` has element type") && err.contains("expected"),
        "{err}"
    );
}

#[test]
fn missing_path_is_a_clear_error() {
    let e = Engine::open(fixtures().join("nope.onnx")).unwrap_err();
    assert!(matches!(e, lmsc_runtime::Error::ModelNotFound(_)), "{e:?}");
    let err = format!("{e:#}");
    assert!(
        err.contains("nope.onnx") && err.contains("no such file"),
        "{err}"
    );
}

#[test]
fn shape_mismatch_names_both_grids() {
    let e = Engine::open(contract().join("lmsc_1_1.onnx")).unwrap();
    let small = Array4::<u8>::zeros((1, 8, 8, 8));
    let err = format!(
        "{:#}",
        e.complete(small.view(), Scale::S1_1, Want::LABELS)
            .unwrap_err()
    );
    assert_eq!(err, "input grid 8x8x8 but lmsc_1_1.onnx expects 16x16x8");
}

#[test]
fn non_binary_occupancy_is_rejected() {
    let e = Engine::open(contract().join("lmsc_1_1.onnx")).unwrap();
    let mut occ = occupancy(1, 2);
    occ[[0, 1, 2, 3]] = 7;
    let err = format!(
        "{:#}",
        e.complete(occ.view(), Scale::S1_1, Want::LABELS)
            .unwrap_err()
    );
    assert!(err.contains("found 7"), "{err}");
}

#[test]
fn labels_equal_argmax_of_logits_and_probabilities_sum_to_one() {
    let e = Engine::open(contract()).unwrap();
    let occ = occupancy(2, 11);
    for s in Scale::ALL {
        let only = e.complete(occ.view(), s, Want::LABELS).unwrap();
        assert!(only.logits.is_none() && only.probabilities.is_none());
        let full = e
            .complete(occ.view(), s, Want::LOGITS | Want::PROBABILITIES)
            .unwrap();
        assert_eq!(only.labels, full.labels, "scale {s}");
        let logits = full.logits.as_ref().unwrap();
        let probs = full.probabilities.as_ref().unwrap();
        for (i, (l, p)) in logits
            .lanes(Axis(1))
            .into_iter()
            .zip(probs.lanes(Axis(1)))
            .enumerate()
        {
            // Lowest index wins ties, as in the graph's ArgMax.
            let mut best = 0;
            for c in 1..l.len() {
                if l[c] > l[best] {
                    best = c;
                }
            }
            let label = full.labels.as_slice().unwrap()[i];
            assert_eq!(label as usize, best, "scale {s} voxel {i}");
            let sum: f32 = p.sum();
            assert!((sum - 1.0).abs() < 1e-4, "probabilities sum to {sum}");
            let pbest = (0..p.len()).fold(0, |b, c| if p[c] > p[b] { c } else { b });
            assert_eq!(pbest, best);
        }
    }
}

#[test]
fn labels_depend_on_the_input() {
    let e = Engine::open(contract().join("lmsc_1_1.onnx")).unwrap();
    let empty = e
        .complete(
            Array4::zeros((1, 16, 16, 8)).view(),
            Scale::S1_1,
            Want::LABELS,
        )
        .unwrap();
    let dense = e
        .complete(occupancy(1, 5).view(), Scale::S1_1, Want::LABELS)
        .unwrap();
    assert!(empty.labels.iter().all(|&c| c == 0));
    assert!(dense.labels.iter().any(|&c| c != 0));
}

#[test]
fn batch_equals_single_samples_and_non_contiguous_input_works() {
    let e = Engine::open(contract().join("lmsc_1_2.onnx")).unwrap();
    let occ = occupancy(3, 21);
    let batch = e.complete(occ.view(), Scale::S1_2, Want::LABELS).unwrap();
    assert_eq!(batch.len(), 3);
    for i in 0..3 {
        let one: Array3<u8> = occ.index_axis(Axis(0), i).to_owned();
        let single = e
            .complete_one(one.view(), Scale::S1_2, Want::LABELS)
            .unwrap();
        assert_eq!(single.labels_of(0).unwrap(), batch.labels_of(i).unwrap());
    }
    // Reversed batch order: a strided view that must be made contiguous before ORT sees it.
    let rev = occ.slice(ndarray::s![..;-1, .., .., ..]);
    let r = e.complete(rev, Scale::S1_2, Want::LABELS).unwrap();
    assert_eq!(r.labels_of(0).unwrap(), batch.labels_of(2).unwrap());
    assert!(batch.labels_of(3).is_err());
}

#[test]
fn four_threads_at_once_match_sequential_results() {
    for sessions in [1, 2] {
        let opts = EngineOptions {
            sessions_per_graph: sessions,
            threads: Some(1),
            ..Default::default()
        };
        let e = Engine::open_with(contract(), &opts).unwrap();
        let inputs: Vec<Array4<u8>> = (0..4).map(|i| occupancy(1, 100 + i)).collect();
        let sequential: Vec<_> = inputs
            .iter()
            .map(|o| e.complete(o.view(), Scale::S1_1, Want::LOGITS).unwrap())
            .collect();
        let parallel: Vec<_> = std::thread::scope(|scope| {
            let handles: Vec<_> = inputs
                .iter()
                .map(|o| {
                    let e = &e;
                    scope.spawn(move || {
                        let mut last = None;
                        for _ in 0..5 {
                            last = Some(e.complete(o.view(), Scale::S1_1, Want::LOGITS).unwrap());
                        }
                        last.unwrap()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (s, p) in sequential.iter().zip(&parallel) {
            assert_eq!(s.labels, p.labels);
            assert_eq!(s.logits, p.logits);
        }
    }
}

#[test]
fn optimization_levels_agree_and_the_cache_is_reused() {
    let occ = occupancy(1, 9);
    let reference = Engine::open(contract().join("lmsc_1_1.onnx"))
        .unwrap()
        .complete(occ.view(), Scale::S1_1, Want::LOGITS)
        .unwrap();
    let cache = tempfile::tempdir().unwrap();
    for level in Optimization::ALL_LEVELS {
        for round in 0..2 {
            let opts = EngineOptions {
                optimization: level,
                optimized_cache_dir: Some(cache.path().to_path_buf()),
                ..Default::default()
            };
            let e = Engine::open_with(contract().join("lmsc_1_1.onnx"), &opts).unwrap();
            // The cached copy keeps the metadata, or opening it would have failed.
            assert_eq!(e.info(Scale::S1_1).unwrap().scale, Scale::S1_1);
            let c = e.complete(occ.view(), Scale::S1_1, Want::LOGITS).unwrap();
            assert_eq!(c.labels, reference.labels, "{level} round {round}");
            let (a, b) = (c.logits.unwrap(), reference.logits.clone().unwrap());
            let max_diff = a
                .iter()
                .zip(b.iter())
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(max_diff < 1e-4, "{level}: logits differ by {max_diff}");
        }
    }
    // One cache file and its digest per level, no temporary files left.
    let names: Vec<String> = std::fs::read_dir(cache.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 8, "{names:?}");
    assert!(names.iter().all(|n| n.starts_with("lmsc_1_1.")
        && (n.ends_with(".opt.onnx") || n.ends_with(".opt.onnx.sha256"))));
}

#[test]
fn directory_without_manifest_uses_every_graph() {
    let dir = tempfile::tempdir().unwrap();
    for s in ["1_2", "1_8"] {
        let name = format!("lmsc_{s}.onnx");
        std::fs::copy(contract().join(&name), dir.path().join(&name)).unwrap();
    }
    let e = Engine::open(dir.path()).unwrap();
    assert_eq!(e.scales(), vec![Scale::S1_2, Scale::S1_8]);
    assert!(e.manifest().is_none());
}

#[test]
fn manifest_that_lies_about_a_scale_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        contract().join("lmsc_1_4.onnx"),
        dir.path().join("lmsc_1_4.onnx"),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("manifest.json"),
        r#"{"format":1,"model":"LMSCNet","grid_dims":[16,16,8],"num_classes":20,
            "graphs":[{"scale":"1_2","file":"lmsc_1_4.onnx","params":1}]}"#,
    )
    .unwrap();
    let err = format!("{:#}", Engine::open(dir.path()).unwrap_err());
    assert!(err.contains("lists lmsc_1_4.onnx as scale 1_2"), "{err}");
    std::fs::write(
        dir.path().join("manifest.json"),
        r#"{"format":1,"model":"LMSCNet","grid_dims":[16,16,8],"num_classes":20,
            "graphs":[{"scale":"1_4","file":"gone.onnx"}]}"#,
    )
    .unwrap();
    let err = format!("{:#}", Engine::open(dir.path()).unwrap_err());
    assert!(err.contains("gone.onnx but that file is missing"), "{err}");
}

#[test]
fn missing_ort_library_says_how_to_fix_it() {
    let err = format!(
        "{:#}",
        lmsc_runtime::engine::find_ort_library(Some(std::path::Path::new(
            "/nonexistent/libonnxruntime.so"
        )))
        .unwrap_err()
    );
    assert!(
        err.contains("scripts/setup.sh") && err.contains("ORT_DYLIB_PATH"),
        "{err}"
    );
}

/// The flip average is the arg-max of the mean of a pass on the grid and the mirrored-back pass on
/// its y mirror, and so is itself mirror-equivariant; with the observed rule, no hit voxel is empty.
#[test]
fn flip_average_is_the_mean_of_both_passes_and_mirror_equivariant() {
    use ndarray::{s, Zip};
    let raw = EngineOptions {
        observed: false,
        ..Default::default()
    };
    let e = Engine::open_with(contract(), &raw).unwrap();
    let occ = occupancy(1, 11).index_axis(Axis(0), 0).to_owned();
    let mirror = occ.slice(s![.., ..;-1, ..]).to_owned();
    for scale in [Scale::S1_1, Scale::S1_4] {
        let a = e.complete_one(occ.view(), scale, Want::LOGITS).unwrap();
        let b = e.complete_one(mirror.view(), scale, Want::LOGITS).unwrap();
        let (la, lb) = (a.logits.unwrap(), b.logits.unwrap());
        let mut mean = la.clone();
        Zip::from(&mut mean)
            .and(&lb.slice(s![.., .., .., ..;-1, ..]))
            .for_each(|m, &v| *m = 0.5 * (*m + v));
        let t = e
            .complete_flip_averaged(occ.view(), scale, Want::LOGITS)
            .unwrap();
        assert_eq!(t.logits.as_ref().unwrap(), &mean, "{scale}");
        let dims = t.labels.shape().to_vec();
        for x in 0..dims[1] {
            for y in 0..dims[2] {
                for z in 0..dims[3] {
                    let l: Vec<f32> = (0..mean.shape()[1])
                        .map(|c| mean[[0, c, x, y, z]])
                        .collect();
                    let best = (0..l.len()).fold(0, |b, c| if l[c] > l[b] { c } else { b });
                    assert_eq!(
                        t.labels[[0, x, y, z]] as usize,
                        best,
                        "{scale} ({x},{y},{z})"
                    );
                }
            }
        }
        let tm = e
            .complete_flip_averaged(mirror.view(), scale, Want::LABELS)
            .unwrap();
        assert!(tm.logits.is_none());
        assert_eq!(tm.labels, t.labels.slice(s![.., .., ..;-1, ..]), "{scale}");
    }
    // The observed rule on the averaged logits: a 1:1 voxel the scan hit is never empty.
    let e = Engine::open(contract()).unwrap();
    let t = e
        .complete_flip_averaged(occ.view(), Scale::S1_1, Want::LABELS)
        .unwrap();
    for ((x, y, z), &o) in occ.indexed_iter() {
        if o != 0 {
            assert_ne!(
                t.labels[[0, x, y, z]],
                0,
                "hit voxel ({x},{y},{z}) came out empty"
            );
        }
    }
}
