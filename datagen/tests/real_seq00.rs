//! The label builder on real SemanticKITTI data (sequence 00, scans 0-9 of the shared fixture) against the
//! official v1.0 voxel files. Part of the shared-data group: ignored by a plain `cargo test`, run by
//! `scripts/test.sh` (`-- --ignored`) when `../shared` is there, where a missing file fails.
//!
//! Only 10 scans exist here, so frame 0 aggregates 9 future scans (not 70) and frame 5 only 4: the input
//! `.bin` depends on the anchor scan alone and must match; `.invalid` / `.occluded` are compared and
//! reported, with bounds that follow from the shorter window (fewer view points => more invalid).

use lmsc_datagen::ssc_labels::{build_sequence, SscOptions};
use lmsc_runtime::formats::voxel::{read_packed, Release};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti;
use std::path::{Path, PathBuf};

fn shared() -> PathBuf {
    std::env::var_os("LMSC_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
}

/// The shared fixture's sequence 00.
fn seq00() -> kitti::Sequence {
    kitti::Sequence::in_root(&shared().join("data/semantickitti-mini"), "00")
}

/// Copies the 10 labelled scans, calib and the first 10 poses into a fresh sequence dir.
fn copy_inputs(src: &kitti::Sequence, dst: &kitti::Sequence) {
    for (from, to) in [
        (src.velodyne(), dst.velodyne()),
        (src.labels(), dst.labels()),
    ] {
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(&from).unwrap() {
            let p = e.unwrap().path();
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
    std::fs::copy(src.calib(), dst.calib()).unwrap();
    let poses = std::fs::read_to_string(src.poses()).unwrap();
    let first: Vec<&str> = poses.lines().take(10).collect();
    std::fs::write(dst.poses(), first.join("\n") + "\n").unwrap();
}

struct Cmp {
    ours: usize,
    /// Set in ours but not in the official file.
    ours_only: usize,
    official: usize,
    iou: f64,
    agreement: f64,
}

fn compare(ours: &[u8], official: &[u8]) -> Cmp {
    let (mut inter, mut uni, mut same, mut ours_only) = (0usize, 0usize, 0usize, 0usize);
    for (&a, &b) in ours.iter().zip(official) {
        let (a, b) = (a != 0, b != 0);
        ours_only += (a && !b) as usize;
        inter += (a && b) as usize;
        uni += (a || b) as usize;
        same += (a == b) as usize;
    }
    Cmp {
        ours: ours.iter().filter(|&&v| v != 0).count(),
        ours_only,
        official: official.iter().filter(|&&v| v != 0).count(),
        iou: inter as f64 / uni.max(1) as f64,
        agreement: same as f64 / ours.len() as f64,
    }
}

#[test]
#[ignore = "shared-data group: needs ../shared/data/semantickitti-mini (scripts/test.sh runs it when present)"]
fn seq00_matches_official_files() {
    let src = seq00();
    assert!(
        src.scan("000000").is_file(),
        "missing fixture {}",
        src.dir().display()
    );
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("00");
    copy_inputs(&src, &kitti::Sequence::at(&seq));

    // v1.0 output carries the same one-voxel shift as the official files, so they compare as stored.
    let opts = SscOptions {
        release: Release::V1_0,
        threads: 2,
        ..Default::default()
    };
    let summary = build_sequence(&seq, &opts, false).unwrap();
    assert_eq!(summary.frames, vec![0, 5]);
    println!(
        "label builder: {} frames in {:.2} s on {} threads, {:.3} s per frame (one thread each; \
         frame 0 has 9 future scans, frame 5 has 4)",
        summary.frames.len(),
        summary.seconds,
        summary.threads,
        summary.seconds_per_frame
    );

    let dims = GridDims::SEMANTIC_KITTI;
    for frame in ["000000", "000005"] {
        let get =
            |dir: &Path, ext: &str| read_packed(&kitti::frame_file(dir, frame, ext), dims).unwrap();
        let out = summary.out_dir.as_path();
        let official = src.voxels();
        let bin = compare(&get(out, "bin"), &get(&official, "bin"));
        let occ = compare(&get(out, "occluded"), &get(&official, "occluded"));
        let inv = compare(&get(out, "invalid"), &get(&official, "invalid"));
        for (name, c) in [("bin", &bin), ("occluded", &occ), ("invalid", &inv)] {
            println!(
                "frame {frame} .{name:<8}: ours {:>8}  official {:>8}  ours-only {:>7}  IoU {:.4}  \
                 agreement {:.4}",
                c.ours, c.official, c.ours_only, c.iou, c.agreement
            );
        }
        assert!(
            bin.iou >= 0.98,
            "frame {frame}: input IoU {:.4} < 0.98",
            bin.iou
        );
        // Fewer future view points can only leave more voxels unobserved (and fewer aggregated points
        // means fewer occupied occluders): the official invalid set is then mostly inside ours.
        assert!(
            inv.ours >= inv.official,
            "frame {frame}: fewer invalid voxels than the 70-scan official"
        );
        assert!(inv.iou >= 0.5, "frame {frame}: invalid IoU {:.4}", inv.iou);
        // A subset of the 71 scans has a subset of the occupied voxels, so with exact tracing our
        // occluded set would lie inside the official one; the shared-ray shell pass is not monotone and
        // leaves a few hundred exceptions (voxelizer.md §12.6: 630 for this 10-scan aggregate, vs 3,070
        // for exact tracing).
        assert!(
            occ.ours <= occ.official,
            "frame {frame}: more occluded than the 71-scan official"
        );
        assert!(
            occ.ours_only < 1500,
            "frame {frame}: {} occluded voxels outside the official set",
            occ.ours_only
        );
    }
}

/// The shell pass on the anchor scan alone: ~477 voxels occluded here but not in the official file
/// (voxelizer.md §12.6), where exact per-voxel tracing gives 1,832.
#[test]
#[ignore = "shared-data group: needs ../shared/data/semantickitti-mini (scripts/test.sh runs it when present)"]
fn seq00_single_scan_shell_pass() {
    use lmsc_datagen::ssc_labels::sequence::LabelledScan;
    use lmsc_datagen::ssc_labels::{pose, FrameBuilder, InputRule, WindowScan};
    use lmsc_runtime::formats::velodyne::{read_point_labels, read_scan};
    let src = seq00();
    let pts = read_scan(&src.scan("000000")).unwrap();
    let labels = read_point_labels(&src.point_labels("000000"), pts.len()).unwrap();
    let scan = LabelledScan::new(&pts, &labels).unwrap();
    let dims = GridDims::SEMANTIC_KITTI;
    let mut b = FrameBuilder::new(dims, InputRule::MajorityLabelled).unwrap();
    let anchor = WindowScan {
        scan: &scan,
        to_anchor: pose::IDENTITY,
    };
    let v = b.build(&anchor, &[]);
    let official = lmsc_runtime::formats::voxel::read_occupancy(
        &src.voxel_file("000000", "occluded"),
        dims,
        Release::V1_0,
    )
    .unwrap();
    let c = compare(&v.occluded, &official);
    println!(
        "single scan: occluded {} (official {}), {} outside the official set",
        c.ours, c.official, c.ours_only
    );
    assert!(
        c.ours_only > 0 && c.ours_only < 1000,
        "{} occluded voxels outside the official set",
        c.ours_only
    );
}
