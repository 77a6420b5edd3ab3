//! Building one frame: the anchor scan's input grid, the window's majority labels, and the
//! `.occluded` / `.invalid` masks from ray traversal; and writing its four files.

use super::keys::scan_keys;
use super::pose::{self, M4};
use super::raycast;
use super::sequence::LabelledScan;
use super::votes::Votes;
use super::{GridFrame, InputRule};
use anyhow::Result;
use lmsc_runtime::formats::voxel::{write_labels_raw, write_packed, Release};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::kitti;
use lmsc_runtime::voxelize::LabelVotes;
use serde::Serialize;
use std::borrow::Cow;
use std::path::Path;
use std::time::Instant;

/// One scan of a frame's window with its transform into the anchor's LiDAR frame.
#[derive(Clone, Copy)]
pub struct WindowScan<'a> {
    pub scan: &'a LabelledScan,
    pub to_anchor: M4,
}

/// The four grids of one frame, v1.1 layout, one value per voxel.
#[derive(Default)]
pub struct FrameVoxels {
    /// 0/1 input occupancy.
    pub input: Vec<u8>,
    /// Raw SemanticKITTI ids.
    pub labels: Vec<u16>,
    pub occluded: Vec<u8>,
    pub invalid: Vec<u8>,
    pub stats: FrameStats,
}

/// Where a frame's time went (seconds, one thread).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct FrameStats {
    /// Moving points into the anchor frame and voting.
    pub aggregate_s: f64,
    /// The anchor pass and all future passes.
    pub visibility_s: f64,
    pub traces: u64,
    pub steps: u64,
}

/// Per-thread state for building frames: the grid placement and the reusable target histogram.
pub struct FrameBuilder {
    frame: GridFrame,
    input_rule: InputRule,
    target: Votes,
    /// Scratch for [`FrameBuilder::vote_keys`].
    keys: Vec<u64>,
    vis: raycast::Visibility,
    /// The target occupancy the visibility pass reads.
    occupied: Vec<u8>,
    /// The last frame built; its ~10 MB of grids are reused by the next one.
    out: FrameVoxels,
}

impl FrameBuilder {
    pub fn new(grid: GridDims, input_rule: InputRule) -> Result<Self> {
        raycast::check_dims(grid)?;
        Ok(Self::with_frame(GridFrame::for_dims(grid), input_rule))
    }

    pub(super) fn with_frame(frame: GridFrame, input_rule: InputRule) -> Self {
        FrameBuilder {
            frame,
            input_rule,
            target: Votes::new(frame.dims.len()),
            keys: Vec::new(),
            vis: raycast::Visibility::new(&frame),
            occupied: Vec::new(),
            out: FrameVoxels::default(),
        }
    }

    pub fn grid_frame(&self) -> &GridFrame {
        &self.frame
    }

    /// Calls `f(voxel, label)` for every point of `w` that lands in the grid.
    fn for_each_vote(&self, w: &WindowScan, mut f: impl FnMut(usize, u16)) {
        for (p, &l) in w.scan.xyz.iter().zip(&w.scan.labels) {
            if let Some(v) = self.frame.voxel_of(pose::apply(&w.to_anchor, *p)) {
                f(v, l);
            }
        }
    }

    /// Fills `keys` with the votes of the points of `w` inside the grid, as `(voxel << 16) | label`.
    fn vote_keys(&mut self, w: &WindowScan) {
        scan_keys(
            &self.frame,
            &w.to_anchor,
            &w.scan.xyz,
            &w.scan.labels,
            &mut self.keys,
        );
    }

    /// Builds one frame. `future` are the later scans of the window in time order; their sensor positions
    /// (the translations of `to_anchor`) are the extra view points of `.invalid`.
    pub fn build(&mut self, anchor: &WindowScan, future: &[WindowScan]) -> &FrameVoxels {
        let t0 = Instant::now();
        let n = self.frame.dims.len();
        let mut votes = LabelVotes::with_capacity(anchor.scan.xyz.len());
        self.for_each_vote(anchor, |v, l| votes.push(v, l));
        let out = &mut self.out;
        out.input.clear();
        out.input.resize(n, 0);
        for v in votes.majority() {
            out.input[v.voxel] = match self.input_rule {
                InputRule::MajorityLabelled => (v.label != 0) as u8,
                InputRule::AnyPoint => 1,
            };
        }
        let mut target = std::mem::replace(&mut self.target, Votes::new(0));
        target.clear();
        for w in std::iter::once(anchor).chain(future) {
            self.vote_keys(w);
            target.push_keys(&self.keys);
        }
        let out = &mut self.out;
        target.majority_into(&mut out.labels);
        target.occupied_into(&mut self.occupied);
        self.target = target;
        let sensors: Vec<[f32; 3]> = future
            .iter()
            .map(|w| pose::translation(&w.to_anchor))
            .collect();
        let t1 = Instant::now();
        let mut masks = raycast::Masks {
            occluded: std::mem::take(&mut out.occluded),
            invalid: std::mem::take(&mut out.invalid),
            stats: Default::default(),
        };
        self.vis.run_into(&self.occupied, &sensors, &mut masks);
        out.occluded = masks.occluded;
        out.invalid = masks.invalid;
        out.stats = FrameStats {
            aggregate_s: (t1 - t0).as_secs_f64(),
            visibility_s: t1.elapsed().as_secs_f64(),
            traces: masks.stats.traces,
            steps: masks.stats.steps,
        };
        &self.out
    }
}

/// Writes a frame's four files (`FRAME.bin/.label/.invalid/.occluded`) into `dir` (a sequence's
/// `voxels/` or an output folder), each atomically.
pub fn write_frame(
    dir: &Path,
    frame: &str,
    v: &FrameVoxels,
    dims: GridDims,
    release: Release,
) -> Result<()> {
    // v1.1 files hold the grids as built; only v1.0 needs shifted copies.
    fn in_release<T: Copy + Default>(g: &[T], release: Release) -> Cow<'_, [T]> {
        if release == Release::V1_1 {
            Cow::Borrowed(g)
        } else {
            let mut g = g.to_vec();
            release.from_v11(&mut g);
            Cow::Owned(g)
        }
    }
    let shifted = |g| in_release(g, release);
    let labels = in_release(&v.labels, release);
    let file = |ext| kitti::frame_file(dir, frame, ext);
    write_packed(&file("bin"), &shifted(&v.input), dims)?;
    write_labels_raw(&file("label"), &labels, dims)?;
    write_packed(&file("invalid"), &shifted(&v.invalid), dims)?;
    write_packed(&file("occluded"), &shifted(&v.occluded), dims)?;
    Ok(())
}
