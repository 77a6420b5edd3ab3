//! Synthetic SemanticKITTI-style data: procedural street scenes ([`scene`]) scanned by a simulated
//! HDL-64E ([`lidar`]), written in KITTI-odometry layout and then labelled by the same SSC label builder
//! as real data ([`crate::ssc_labels`]).
//!
//! Written per sequence in the SemanticKITTI tree ([`lmsc_runtime::kitti`]): scans, per-point labels,
//! `poses.txt` (camera frame, like KITTI), `calib.txt` (`Tr`, KITTI sequence 00's value), `times.txt`
//! and the SSC voxel files.

pub mod geom;
pub mod lidar;
pub mod pose;
pub mod random;
pub mod scene;
pub mod world;

use crate::ssc_labels::{self, SscOptions};
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use lidar::LidarConfig;
use lmsc_runtime::formats::poses::{write_calib, write_poses, Calib, Mat4};
use lmsc_runtime::formats::velodyne::{write_point_labels, write_scan};
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::{GridDims, VOXEL_SIZE};
use lmsc_runtime::kitti;
use lmsc_runtime::voxelize::SensorPose;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// KITTI odometry sequence 00's velodyne-to-camera transform: synthetic poses are written through it,
/// so the label builder's `Tr^-1 P Tr` conversion is exercised exactly as on real data.
pub const KITTI_TR: Mat4 = [
    [
        4.276802385584e-04,
        -9.999672484946e-01,
        -8.084491683471e-03,
        -1.198459927713e-02,
    ],
    [
        -7.210626507497e-03,
        8.081198471645e-03,
        -9.999413164504e-01,
        -5.403984729748e-02,
    ],
    [
        9.999738645903e-01,
        4.859485810390e-04,
        -7.206933692422e-03,
        -2.921968648686e-01,
    ],
    [0.0, 0.0, 0.0, 1.0],
];

/// Seconds between scans (a 10 Hz LiDAR).
pub const SCAN_PERIOD: f64 = 0.1;

#[derive(Clone, Debug)]
pub struct SynthOptions {
    pub sequences: usize,
    pub frames_per_sequence: usize,
    /// 64, 32, 16 or 8 beams.
    pub beams: usize,
    pub seed: u64,
    /// Grid of the SSC labels; the street cross-section narrows with it (object sizes do not).
    pub grid: GridDims,
    /// LiDAR settings other than `beams` (which overrides `lidar.beams`).
    pub lidar: LidarConfig,
    /// Run the SSC label builder on each sequence.
    pub ssc_labels: bool,
    /// Worker threads; 0 = one per available core.
    pub threads: usize,
    /// Simulate only the scans this shard owns ([`lmsc_runtime::shard`]); each scan depends on its
    /// own seed only, so shards together write exactly the unsharded tree.
    pub shard: lmsc_runtime::shard::Shard,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            sequences: 1,
            frames_per_sequence: 100,
            beams: 64,
            seed: 0,
            grid: GridDims::SEMANTIC_KITTI,
            lidar: LidarConfig::default(),
            ssc_labels: true,
            threads: 0,
            shard: Default::default(),
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct SequenceSummary {
    pub dir: PathBuf,
    pub frames: usize,
    pub mean_points: f64,
    pub scan_seconds: f64,
    pub ssc: Option<ssc_labels::Summary>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub out_root: PathBuf,
    pub sequences: Vec<SequenceSummary>,
    /// Simulated scans per second of wall time (all threads), excluding label building.
    pub scans_per_second: f64,
    pub seconds: f64,
}

/// Per-scan seed: independent of scheduling, so output is byte-identical for any thread count.
fn scan_seed(seed: u64, seq: usize, frame: usize) -> u64 {
    let mut z = seed ^ ((seq as u64) << 32 | frame as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^ (z >> 29)
}

/// Camera-frame poses `P_t = Tr V_t Tr^-1` from the sensor's world poses `L_t` (`V_t = L_0^-1 L_t`),
/// composed as the runtime's rigid transforms.
fn camera_poses(sensor: &[SensorPose]) -> Result<Vec<Mat4>> {
    let Some(first) = sensor.first() else {
        return Ok(Vec::new());
    };
    let l0_inv = first.inverse();
    let tr = SensorPose::from_matrix(KITTI_TR).context("KITTI_TR is not a rigid transform")?;
    let tr_inv = tr.inverse();
    Ok(sensor
        .iter()
        .map(|l| tr.compose(&l0_inv.compose(l)).compose(&tr_inv).matrix())
        .collect())
}

fn progress_bar(len: usize, show: bool, msg: String) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} scans, {elapsed} (eta {eta})")
    {
        b.set_style(style);
    }
    b.set_message(msg);
    b
}

/// Generates `opts.sequences` sequences under `out_root/sequences/` and labels them.
pub fn generate(out_root: &Path, opts: &SynthOptions, progress: bool) -> Result<Summary> {
    let start = Instant::now();
    let lidar = LidarConfig {
        beams: opts.beams,
        ..opts.lidar.clone()
    };
    lidar.validate()?;
    if opts.sequences == 0 || opts.sequences > 100 {
        bail!("sequences must be 1..=100 (got {})", opts.sequences);
    }
    if opts.frames_per_sequence == 0 || opts.frames_per_sequence > 100_000 {
        bail!(
            "frames per sequence must be 1..=100000 (got {})",
            opts.frames_per_sequence
        );
    }
    ssc_labels::raycast::check_dims(opts.grid)?;
    if opts.ssc_labels && opts.shard.count() > 1 {
        bail!(
            "a sharded synth cannot build SSC labels: each frame's labels read 70 later scans that \
             other shards simulate; run synth --shard without labels on every shard, then \
             `trainer ssc-labels --shard` once all scans exist"
        );
    }
    let threads = match opts.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        t => t,
    };
    let layout = scene::Layout::for_grid_half_width(opts.grid.y as f64 * VOXEL_SIZE as f64 / 2.0);
    let mut sequences = Vec::new();
    let mut scan_time = 0.0;
    let mut scans = 0usize;
    for seq in 0..opts.sequences {
        let name = kitti::sequence_folder(seq);
        let tree = kitti::Sequence::in_root(out_root, &name);
        let dir = tree.dir().to_path_buf();
        for sub in [tree.velodyne(), tree.labels()] {
            std::fs::create_dir_all(&sub)
                .with_context(|| format!("cannot create {}", sub.display()))?;
        }
        let t0 = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        rng.set_stream(seq as u64);
        let duration = (opts.frames_per_sequence + 10) as f64 * SCAN_PERIOD;
        let scene = scene::generate(&mut rng, layout, duration);
        let n = opts.frames_per_sequence;
        let poses: Vec<pose::EgoPose> = (0..n)
            .map(|f| scene.ego_pose_at(f as f64 * SCAN_PERIOD))
            .collect();

        let bar = progress_bar(n, progress, format!("synth {}", dir.display()));
        let next = AtomicUsize::new(0);
        let failed = AtomicBool::new(false);
        let points = Mutex::new(0usize);
        let errors: Mutex<Vec<anyhow::Error>> = Mutex::new(Vec::new());
        std::thread::scope(|s| {
            for _ in 0..threads.min(n) {
                s.spawn(|| loop {
                    let f = next.fetch_add(1, Ordering::Relaxed);
                    if f >= n || failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let frame = kitti::frame_name(f);
                    if !opts.shard.owns(&name, &frame) {
                        bar.inc(1);
                        continue;
                    }
                    let t = f as f64 * SCAN_PERIOD;
                    let sc = lidar::scan(
                        &scene.world,
                        &poses[f],
                        t,
                        &lidar,
                        scan_seed(opts.seed, seq, f),
                    );
                    let res = write_scan(&tree.scan(&frame), &sc.points)
                        .and_then(|_| write_point_labels(&tree.point_labels(&frame), &sc.labels));
                    match res {
                        Ok(()) => {
                            if let Ok(mut p) = points.lock() {
                                *p += sc.points.len();
                            }
                            bar.inc(1);
                        }
                        Err(e) => {
                            failed.store(true, Ordering::Relaxed);
                            if let Ok(mut errs) = errors.lock() {
                                errs.push(anyhow::Error::from(e));
                            }
                        }
                    }
                });
            }
        });
        bar.finish_and_clear();
        if let Some(e) = errors
            .into_inner()
            .map_err(|_| anyhow::anyhow!("a scan worker panicked"))?
            .pop()
        {
            return Err(e.context(format!("writing sequence {}", dir.display())));
        }
        let sensor = poses
            .iter()
            .map(pose::EgoPose::sensor_to_world)
            .collect::<lmsc_runtime::Result<Vec<_>>>()?;
        write_poses(&tree.poses(), &camera_poses(&sensor)?)?;
        write_calib(&tree.calib(), &Calib { tr: KITTI_TR })?;
        let times: String = (0..n)
            .map(|f| format!("{:e}\n", f as f64 * SCAN_PERIOD))
            .collect();
        write_atomic(&tree.times(), times.as_bytes())?;
        let scan_seconds = t0.elapsed().as_secs_f64();
        scan_time += scan_seconds;
        scans += n;
        let total_points = points
            .into_inner()
            .map_err(|_| anyhow::anyhow!("a scan worker panicked"))?;

        let ssc = if opts.ssc_labels {
            let ssc_opts = SscOptions {
                grid: opts.grid,
                threads: opts.threads,
                ..Default::default()
            };
            Some(ssc_labels::build_sequence(&dir, &ssc_opts, progress)?)
        } else {
            None
        };
        sequences.push(SequenceSummary {
            dir,
            frames: n,
            mean_points: total_points as f64
                / (0..n)
                    .filter(|&f| opts.shard.owns(&name, &kitti::frame_name(f)))
                    .count()
                    .max(1) as f64,
            scan_seconds,
            ssc,
        });
    }
    Ok(Summary {
        out_root: out_root.to_path_buf(),
        sequences,
        scans_per_second: scans as f64 / scan_time.max(1e-9),
        seconds: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The label builder's conversion recovers the sensor motion: LiDAR t in LiDAR 0's frame.
    #[test]
    fn camera_poses_round_trip_through_tr() {
        let a = pose::EgoPose {
            position: [10.0, 5.0, 1.73],
            yaw: 0.3,
            pitch: 0.01,
            roll: -0.02,
        };
        let b = pose::EgoPose {
            position: [12.0, 6.0, 1.8],
            yaw: 0.35,
            pitch: 0.015,
            roll: 0.01,
        };
        let (la, lb) = (a.sensor_to_world().unwrap(), b.sensor_to_world().unwrap());
        let cam = camera_poses(&[la, lb]).unwrap();
        let v = ssc_labels::pose::velodyne_poses(&cam, &KITTI_TR).unwrap();
        // Expected: L_a^-1 L_b.
        let want = la.inverse().compose(&lb).matrix();
        for i in 0..3 {
            for j in 0..4 {
                assert!(
                    (v[1][i][j] as f64 - want[i][j]).abs() < 1e-4,
                    "{i},{j}: {:?} vs {want:?}",
                    v[1]
                );
            }
        }
        assert!((cam[0][0][0] - 1.0).abs() < 1e-6 && cam[0][0][3].abs() < 1e-6);
        // The world pose's rotation and position are what the rigid transform holds.
        let m = la.matrix();
        let r = a.rotation();
        for i in 0..3 {
            assert_eq!(&m[i][..3], &r[i][..]);
            assert_eq!(m[i][3], a.position[i]);
        }
    }
}
