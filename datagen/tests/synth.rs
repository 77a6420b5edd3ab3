//! The generator on tiny settings: determinism, beam subsampling, every class reaching the SSC labels.

use lmsc_datagen::ssc_labels::{build_sequence, SscOptions};
use lmsc_datagen::stats::dataset_stats;
use lmsc_datagen::synth::lidar::LidarConfig;
use lmsc_datagen::synth::{generate, SynthOptions};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::shard::Shard;
use std::collections::BTreeMap;
use std::path::Path;

fn tiny(frames: usize, beams: usize, seed: u64, threads: usize) -> SynthOptions {
    SynthOptions {
        sequences: 1,
        frames_per_sequence: frames,
        beams,
        seed,
        grid: GridDims::new(64, 64, 16),
        lidar: LidarConfig {
            azimuth_steps: 720,
            max_range: 40.0,
            ..Default::default()
        },
        ssc_labels: true,
        threads,
        shard: Shard::ALL,
    }
}

/// Every file under `root` with its bytes, by relative path.
fn tree(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_any_thread_count() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    generate(a.path(), &tiny(6, 16, 7, 1), false).unwrap();
    generate(b.path(), &tiny(6, 16, 7, 2), false).unwrap();
    generate(c.path(), &tiny(6, 16, 8, 2), false).unwrap();
    let (ta, tb, tc) = (tree(a.path()), tree(b.path()), tree(c.path()));
    assert!(ta.contains_key("sequences/00/velodyne/000005.bin"));
    assert!(ta.contains_key("sequences/00/voxels/000005.invalid"));
    assert!(ta.contains_key("sequences/00/poses.txt") && ta.contains_key("sequences/00/calib.txt"));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, v) in &ta {
        assert!(v == &tb[k], "{k} differs between runs with the same seed");
    }
    let scan = "sequences/00/velodyne/000000.bin";
    assert_ne!(
        ta[scan], tc[scan],
        "a different seed should give a different scene"
    );
}

#[test]
fn beam_subsampling_divides_points() {
    let dir = tempfile::tempdir().unwrap();
    let mut counts = Vec::new();
    for beams in [64, 16, 8] {
        let mut o = tiny(1, beams, 3, 2);
        o.ssc_labels = false;
        let s = generate(&dir.path().join(format!("b{beams}")), &o, false).unwrap();
        counts.push(s.sequences[0].mean_points);
    }
    let (r16, r8) = (counts[0] / counts[1], counts[0] / counts[2]);
    println!("points per scan 64/16/8 beams: {counts:?} (ratios {r16:.2}, {r8:.2})");
    assert!((3.2..4.8).contains(&r16), "64/16 beams ratio {r16}");
    assert!((6.0..10.0).contains(&r8), "64/8 beams ratio {r8}");
}

#[test]
fn small_set_has_every_class_and_plausible_density() {
    let dir = tempfile::tempdir().unwrap();
    let opts = tiny(50, 64, 1, 2);
    generate(dir.path(), &opts, false).unwrap();
    let s = dataset_stats(dir.path(), opts.grid).unwrap();
    print!("{}", s.table());
    assert_eq!(s.frames, 10);
    assert!(
        s.missing_classes().is_empty(),
        "missing classes: {:?}",
        s.missing_classes()
    );
    assert!(
        s.input_occupancy.min > 0.0 && s.known_fraction.mean > 0.3 && s.known_fraction.mean < 1.0
    );
}

/// Sharded runs as a job array gives them: three shards of synth (scans only) and then three of the
/// label builder, one after another into one tree, equal the unsharded run byte for byte, and each
/// shard did part of the work.
#[test]
fn three_shards_write_exactly_the_unsharded_tree() {
    let (whole, parts) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut opts = tiny(11, 16, 3, 2);
    generate(whole.path(), &opts, false).unwrap();
    let expected = tree(whole.path());
    assert!(expected.contains_key("sequences/00/voxels/000010.label"));

    opts.ssc_labels = false;
    let err = generate(
        parts.path(),
        &SynthOptions {
            ssc_labels: true,
            shard: Shard::new(0, 3).unwrap(),
            ..opts.clone()
        },
        false,
    )
    .unwrap_err();
    assert!(err.to_string().contains("ssc-labels --shard"), "{err}");
    let mut scans_per_shard = Vec::new();
    for i in 0..3 {
        let before = tree(parts.path()).len();
        let shard = Shard::new(i, 3).unwrap();
        generate(
            parts.path(),
            &SynthOptions {
                shard,
                ..opts.clone()
            },
            false,
        )
        .unwrap();
        scans_per_shard.push(tree(parts.path()).len() - before);
    }
    let seq = parts.path().join("sequences/00");
    for i in 0..3 {
        let o = SscOptions {
            grid: opts.grid,
            shard: Shard::new(i, 3).unwrap(),
            ..Default::default()
        };
        build_sequence(&seq, &o, false).unwrap();
    }
    assert_eq!(tree(parts.path()), expected);
    assert!(
        scans_per_shard.iter().all(|&n| n > 0),
        "{scans_per_shard:?}"
    );
}
