//! The sequence driver: anchors handed to worker threads one at a time, scans loaded once into a shared
//! cache and dropped when no pending frame needs them, a progress bar, and the run's [`Summary`].

use super::frame::{write_frame, FrameBuilder, FrameStats, WindowScan};
use super::sequence::{LabelledScan, Sequence};
use super::{pose, raycast, scan_window, GridFrame, SscOptions};
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use lmsc_runtime::kitti;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// What a run produced.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub sequence: PathBuf,
    pub out_dir: PathBuf,
    pub scans: usize,
    /// Frame indices written, ascending.
    pub frames: Vec<usize>,
    /// Anchors skipped because their future window holds no labelled point.
    pub skipped: Vec<usize>,
    pub threads: usize,
    pub seconds: f64,
    /// Mean wall time of one frame on one thread (load, aggregate, trace, write).
    pub seconds_per_frame: f64,
    /// Means over the written frames.
    pub mean_frame: FrameStats,
}

/// Loaded scans shared by the workers; a scan is read once and dropped when no pending frame needs it.
struct ScanCache<'s> {
    seq: &'s Sequence,
    slots: Vec<Mutex<Option<Arc<LabelledScan>>>>,
}

impl ScanCache<'_> {
    fn get(&self, t: usize) -> Result<Arc<LabelledScan>> {
        let mut slot = self.slots[t]
            .lock()
            .map_err(|_| anyhow::anyhow!("scan cache poisoned by a failed worker"))?;
        if let Some(s) = slot.as_ref() {
            return Ok(s.clone());
        }
        let s = Arc::new(self.seq.load(t)?);
        *slot = Some(s.clone());
        Ok(s)
    }

    fn evict_below(&self, t: usize) {
        for slot in &self.slots[..t.min(self.slots.len())] {
            if let Ok(mut s) = slot.lock() {
                *s = None;
            }
        }
    }
}

/// Builds the voxel files of a whole sequence (see the module docs).
pub fn build_sequence(seq_dir: &Path, opts: &SscOptions, progress: bool) -> Result<Summary> {
    let start = Instant::now();
    if opts.stride == 0 || opts.future_scans == 0 {
        bail!(
            "stride ({}) and future scans ({}) must be at least 1",
            opts.stride,
            opts.future_scans
        );
    }
    raycast::check_dims(opts.grid)?;
    let seq = Sequence::open(seq_dir, opts.tr.as_ref())?;
    let n = seq.len();
    let tree = kitti::Sequence::at(seq_dir);
    let seq_name = tree.name();
    let anchors: Vec<usize> = (0..n)
        .step_by(opts.stride)
        .take(opts.max_frames.unwrap_or(usize::MAX))
        .filter(|&a| opts.shard.owns(&seq_name, &kitti::frame_name(a)))
        .collect();
    let out_dir = opts.out_dir.clone().unwrap_or_else(|| tree.voxels());
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create the output directory {}", out_dir.display()))?;

    let threads = match opts.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        t => t,
    }
    .min(anchors.len())
    .max(1);
    let frame = GridFrame::for_dims(opts.grid);
    let cache = ScanCache {
        seq: &seq,
        slots: (0..n).map(|_| Mutex::new(None)).collect(),
    };
    let bar = if progress {
        let b = ProgressBar::new(anchors.len() as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{msg} [{bar:40}] {pos}/{len} frames, {elapsed} (eta {eta})",
        ) {
            b.set_style(style);
        }
        b.set_message(format!("ssc labels {}", seq_dir.display()));
        b
    } else {
        ProgressBar::hidden()
    };
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let active = Mutex::new(Vec::<usize>::new());
    let results: Mutex<Vec<(usize, Option<FrameStats>, f64)>> = Mutex::new(Vec::new());
    let errors: Mutex<Vec<anyhow::Error>> = Mutex::new(Vec::new());

    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                let mut builder = FrameBuilder::with_frame(frame, opts.input_rule);
                loop {
                    if failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let a = {
                        let Ok(mut act) = active.lock() else { break };
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&a) = anchors.get(k) else { break };
                        act.push(a);
                        a
                    };
                    let t0 = Instant::now();
                    let res = run_frame(&mut builder, &cache, &seq, a, opts, &out_dir);
                    if let Ok(mut act) = active.lock() {
                        act.retain(|&x| x != a);
                        let low = act.iter().copied().min().unwrap_or_else(|| {
                            anchors
                                .get(next.load(Ordering::Relaxed))
                                .copied()
                                .unwrap_or(n)
                        });
                        // Later anchors still read up to `past_scans` scans before themselves.
                        cache.evict_below(low.saturating_sub(opts.past_scans));
                    }
                    match res {
                        Ok(written) => {
                            if let Ok(mut r) = results.lock() {
                                r.push((a, written, t0.elapsed().as_secs_f64()));
                            }
                            bar.inc(1);
                        }
                        Err(e) => {
                            failed.store(true, Ordering::Relaxed);
                            if let Ok(mut errs) = errors.lock() {
                                errs.push(e.context(format!(
                                    "frame {} of {}",
                                    kitti::frame_name(a),
                                    seq_dir.display()
                                )));
                            }
                            break;
                        }
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut errors = errors
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker thread panicked"))?;
    if let Some(e) = errors.pop() {
        return Err(e);
    }
    let mut results = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker thread panicked"))?;
    results.sort_by_key(|r| r.0);
    let written: Vec<(usize, FrameStats, f64)> = results
        .iter()
        .filter_map(|r| r.1.map(|s| (r.0, s, r.2)))
        .collect();
    let k = written.len().max(1) as f64;
    let seconds_per_frame = written.iter().map(|r| r.2).sum::<f64>() / k;
    let mean_frame = FrameStats {
        aggregate_s: written.iter().map(|r| r.1.aggregate_s).sum::<f64>() / k,
        visibility_s: written.iter().map(|r| r.1.visibility_s).sum::<f64>() / k,
        traces: written.iter().map(|r| r.1.traces).sum::<u64>() / k as u64,
        steps: written.iter().map(|r| r.1.steps).sum::<u64>() / k as u64,
    };
    Ok(Summary {
        sequence: seq_dir.to_path_buf(),
        out_dir,
        scans: n,
        frames: written.iter().map(|r| r.0).collect(),
        skipped: results
            .iter()
            .filter(|r| r.1.is_none())
            .map(|r| r.0)
            .collect(),
        threads,
        seconds: start.elapsed().as_secs_f64(),
        seconds_per_frame,
        mean_frame,
    })
}

/// Loads the window of anchor `a`, builds and writes it; `Ok(None)` when the frame is skipped.
fn run_frame(
    builder: &mut FrameBuilder,
    cache: &ScanCache,
    seq: &Sequence,
    a: usize,
    opts: &SscOptions,
    out_dir: &Path,
) -> Result<Option<FrameStats>> {
    let window = scan_window(a, opts.past_scans, opts.future_scans, seq.len());
    let anchor_scan = cache.get(a)?;
    let others: Vec<(usize, Arc<LabelledScan>)> = window
        .into_iter()
        .map(|t| cache.get(t).map(|s| (t, s)))
        .collect::<Result<_>>()?;
    // The reference's frame test: some labelled point in the (future) window (outliers count).
    let labelled: usize = others.iter().map(|(_, s)| s.n_labelled).sum();
    if labelled == 0 {
        return Ok(None);
    }
    let va_inv = pose::invert_pose(&seq.poses[a], a)?;
    let anchor = WindowScan {
        scan: &anchor_scan,
        to_anchor: pose::relative(&va_inv, &seq.poses[a]),
    };
    let future: Vec<WindowScan> = others
        .iter()
        .map(|(t, s)| WindowScan {
            scan: s,
            to_anchor: pose::relative(&va_inv, &seq.poses[*t]),
        })
        .collect();
    let voxels = builder.build(&anchor, &future);
    write_frame(
        out_dir,
        &kitti::frame_name(a),
        voxels,
        opts.grid,
        opts.release,
    )?;
    Ok(Some(voxels.stats))
}
