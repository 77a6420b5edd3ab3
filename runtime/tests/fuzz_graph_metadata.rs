//! ONNX metadata as outside data: the contract graphs with their `lmsc.*` entries removed, replaced by
//! hostile strings, mutated, or duplicated, opened through [`Engine`]. A graph must either be refused with
//! an error, or open with a description that is true of the graph, and then complete a grid correctly.
//!
//! `cargo test -p lmsc-runtime --test fuzz_graph_metadata -- --nocapture` prints the figures.

#[path = "common/graph_meta.rs"]
mod graph_meta;
#[path = "common/hostile.rs"]
mod hostile;

use hostile::{cases, mutate, runner, Mutation, Tally};
use lmsc_runtime::engine::{Engine, EngineOptions, Optimization, Want};
use lmsc_runtime::grid::{GridDims, Scale};
use ndarray::Array4;
use proptest::prelude::*;
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn options() -> EngineOptions {
    EngineOptions {
        threads: Some(1),
        optimization: Optimization::Disable,
        ..Default::default()
    }
}

/// Values that break some key's parser, or are almost right, plus ones aimed at `key` in particular.
fn hostile_value(key: &str) -> BoxedStrategy<String> {
    let generic = [
        "",
        " ",
        "1",
        "0",
        "-1",
        "NaN",
        "inf",
        "1e39",
        "99999999999999999999",
        "[]",
        "{}",
        "null",
        "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[",
        "\"LMSCNet\"",
    ];
    let aimed: &[&str] = match key {
        "lmsc.format" => &["2", "01", "1.0", " 1"],
        "lmsc.scale" => &["1_1", "1_3", "1_16", "1:2", "2", "8"],
        "lmsc.grid_dims" | "lmsc.output_dims" => &[
            "16x16x8",
            "16,16,8",
            " 16x16x8 ",
            "32x32x8",
            "16x16x16",
            "8x8x4",
            "16x16x4",
            "0x0x0",
            "2x2x2",
            "16x16",
            "16x16x8x1",
            "-16x16x8",
            "x",
            "4294967296x4294967296x8",
            "18446744073709551615x1x1",
            "4096x4096x512",
        ],
        "lmsc.voxel_size" => &["-0.2", "1e-45", "3.4e39", "0.2m", "0.4"],
        "lmsc.grid_origin" => &[
            "[0, -25.6, -2]",
            "[1e39, 0, 0]",
            "[NaN, 0, 0]",
            "[0, 0]",
            "[0, 0, 0, 0]",
            "[\"0\", 0, 0]",
        ],
        "lmsc.num_classes" => &["19", "21", "2", "255", "256", "20.0", "1e1"],
        "lmsc.class_colors" => &["[[256, 0, 0]]", "[[0, 0]]", "[[-1, 0, 0]]"],
        "lmsc.inverse_learning_map" => &["[65536]", "[-1]", "[0.5]"],
        _ => &["[\"a\"]", "{\"seed\": 1}"],
    };
    let arrays = prop_oneof![
        prop::collection::vec(0u32..300, 0..25).prop_map(|v| serde_json::to_string(&v).unwrap()),
        prop::collection::vec("\\PC{0,6}", 18..22).prop_map(|v| serde_json::to_string(&v).unwrap()),
        prop::collection::vec(prop::array::uniform3(0u16..300), 18..22)
            .prop_map(|v| serde_json::to_string(&v).unwrap()),
    ];
    prop_oneof![
        3 => prop::sample::select(aimed.to_vec()).prop_map(str::to_string),
        2 => prop::sample::select(generic.to_vec()).prop_map(str::to_string),
        1 => "\\PC{0,24}",
        1 => arrays,
    ]
    .boxed()
}

#[derive(Clone, Debug)]
enum Edit {
    Remove(usize),
    Set(usize, String),
    Mutate(usize, Vec<Mutation>),
    /// A second entry for an existing key.
    Duplicate(usize, String),
    /// `lmsc.grid_dims` and `lmsc.output_dims` changed together, consistently for scale 1:2.
    Grid(usize, usize, usize),
}

fn edits(keys: Vec<String>) -> impl Strategy<Value = Vec<Edit>> {
    let n = keys.len();
    let m = prop_oneof![
        any::<usize>().prop_map(Mutation::Truncate),
        prop::collection::vec(any::<u8>(), 1..4).prop_map(Mutation::Extend),
        (any::<usize>(), 0u8..8).prop_map(|(p, b)| Mutation::FlipBit(p, b)),
        (
            any::<usize>(),
            prop::collection::vec(prop::sample::select(b"0123456789x,[]-.eE ".to_vec()), 1..4)
        )
            .prop_map(|(p, v)| Mutation::Insert(p, v)),
    ];
    let keyed = move |dup: bool| {
        let keys = keys.clone();
        (0..n).prop_flat_map(move |k| {
            hostile_value(&keys[k]).prop_map(move |v| {
                if dup {
                    Edit::Duplicate(k, v)
                } else {
                    Edit::Set(k, v)
                }
            })
        })
    };
    let side = prop::sample::select(vec![0usize, 2, 8, 16, 32, 64, 4096, 1 << 20, 1 << 32]);
    let edit = prop_oneof![
        1 => (0..n).prop_map(Edit::Remove),
        4 => keyed(false),
        2 => (0..n, prop::collection::vec(m, 1..4)).prop_map(|(k, m)| Edit::Mutate(k, m)),
        1 => keyed(true),
        2 => (side.clone(), side.clone(), side).prop_map(|(x, y, z)| Edit::Grid(x, y, z)),
    ];
    prop::collection::vec(edit, 1..4)
}

fn apply(base: &[(String, String)], edits: &[Edit]) -> Vec<(String, String)> {
    let mut meta = base.to_vec();
    for e in edits {
        match e {
            Edit::Remove(k) => meta[*k].1 = "\u{0}remove".into(),
            Edit::Set(k, v) => meta[*k].1 = v.clone(),
            Edit::Mutate(k, m) => {
                let bytes = mutate(meta[*k].1.clone().into_bytes(), m);
                meta[*k].1 = String::from_utf8_lossy(&bytes).into_owned();
            }
            Edit::Duplicate(k, v) => meta.push((base[*k].0.clone(), v.clone())),
            Edit::Grid(x, y, z) => {
                for (key, f) in [("lmsc.grid_dims", 1), ("lmsc.output_dims", 2)] {
                    if let Some(e) = meta.iter_mut().find(|(k, _)| k == key) {
                        e.1 = format!("{}x{}x{}", x / f, y / f, z / f);
                    }
                }
            }
        }
    }
    meta.retain(|(_, v)| v != "\u{0}remove");
    meta
}

/// Fuzzes the metadata of `graph` (a 1:2 contract graph on the 16x16x8 grid). Static graphs must open only
/// with their true description; graphs with symbolic axes may open with another grid, but then have to
/// complete a grid of that size with outputs of the declared shape and classes, or fail cleanly.
fn fuzz_metadata(graph: &str, cases: u32, static_shapes: bool) {
    let model = std::fs::read(fixture(graph)).unwrap();
    let (rest, base) = graph_meta::split(&model);
    assert!(base.iter().filter(|(k, _)| k.starts_with("lmsc.")).count() >= 11);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lmsc_1_2.onnx");
    let tally = Tally::default();
    let completed = std::sync::atomic::AtomicUsize::new(0);
    runner(cases)
        .run(
            &edits(base.iter().map(|e| e.0.clone()).collect()),
            |edits| {
                hostile::write_case(&path, &graph_meta::join(&rest, &apply(&base, &edits)));
                let r = Engine::open_with(&path, &options());
                tally.record(&r)?;
                let Ok(engine) = r else { return Ok(()) };
                let info = engine.info(Scale::S1_2).unwrap();
                prop_assert_eq!(info.scale, Scale::S1_2);
                prop_assert!(info.voxel_size.is_finite() && info.voxel_size > 0.0);
                prop_assert!(info.grid_origin.iter().all(|v| v.is_finite()));
                prop_assert_eq!(info.num_classes, 20);
                prop_assert_eq!(info.class_names.len(), 20);
                prop_assert_eq!(info.class_colors.len(), 20);
                prop_assert_eq!(info.inverse_learning_map.len(), 20);
                prop_assert_eq!(Some(info.output), info.grid.at(Scale::S1_2).ok());
                if static_shapes {
                    prop_assert_eq!(info.grid, GridDims::new(16, 16, 8));
                }
                prop_assert!(!info.grid.is_empty());
                if info.grid.len() > 64 * 64 * 64 {
                    return Ok(());
                }
                let g = info.grid;
                let zeros = Array4::<u8>::zeros((1, g.x, g.y, g.z));
                match engine.complete(zeros.view(), Scale::S1_2, Want::LOGITS) {
                    Ok(c) => {
                        let o = info.output;
                        prop_assert_eq!(c.labels.shape(), &[1, o.x, o.y, o.z]);
                        prop_assert!(c.labels.iter().all(|&l| (l as usize) < info.num_classes));
                        completed.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                    Err(e) => {
                        let msg = format!("{e:#}");
                        prop_assert!(!msg.is_empty());
                    }
                }
                Ok(())
            },
        )
        .unwrap_or_else(|e| panic!("{graph}: {e}"));
    tally.report(&format!("ONNX lmsc.* metadata ({graph})"), cases);
    eprintln!(
        "  of the accepted {graph} variants, {} completed a grid",
        completed.load(std::sync::atomic::Ordering::Relaxed)
    );
}

#[test]
fn metadata_of_a_static_graph() {
    fuzz_metadata("contract/lmsc_1_2.onnx", cases(600), true);
}

#[test]
fn metadata_of_a_graph_with_symbolic_axes() {
    fuzz_metadata("dynamic_axes.onnx", cases(600), false);
}

/// Not a graph at all, or a graph cut short / bit-flipped: ONNX Runtime's protobuf parser must refuse it
/// and the engine must pass that on as an error.
#[test]
fn graph_files_that_are_not_graphs() {
    let model = std::fs::read(fixture("contract/lmsc_1_2.onnx")).unwrap();
    let strategy = hostile::hostile_bytes(vec![model], 4096);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lmsc_1_2.onnx");
    let tally = Tally::default();
    let cases = cases(400);
    runner(cases)
        .run(&strategy, |bytes| {
            hostile::write_case(&path, &bytes);
            let r = Engine::open_with(&path, &options());
            tally.record(&r)?;
            if let Ok(engine) = r {
                // Only a change the engine cannot see (a weight, a name) may still open; it must run.
                let zeros = Array4::<u8>::zeros((1, 16, 16, 8));
                if let Ok(c) = engine.complete(zeros.view(), Scale::S1_2, Want::LABELS) {
                    prop_assert_eq!(c.labels.shape(), &[1, 8, 8, 4]);
                }
            }
            Ok(())
        })
        .unwrap();
    tally.report("ONNX graph bytes (Engine::open)", cases);
}
