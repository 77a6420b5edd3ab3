//! What a run reads, as this shard's [`Frame`]s: the files [`discover`] finds (one file or a tree), or
//! the clouds of one bag (`.bag`/`.mcap`), whose frames are named as a tree's are (sequence = the
//! bag's stem, name = the cloud's six-digit index), so outputs, `--shard`, `--eval` and resuming
//! treat both alike.

use super::RunConfig;
use crate::bag::{self, Bag};
use anyhow::{bail, ensure, Result};
use lmsc_runtime::input::{discover, Frame, InputKind};
use lmsc_runtime::kitti;
use lmsc_runtime::shard::Shard;

/// The frames of a run and where their occupancy comes from.
pub(super) enum Job {
    /// Each frame is loaded from its own file.
    Files(Vec<Frame>),
    /// Each frame is a cloud of the bag: `(index in the bag, frame)`, ascending.
    Bag(Bag, Vec<(usize, Frame)>),
}

impl Job {
    /// Finds the input's frames and keeps this shard's. A bag is read through once here (see
    /// [`crate::bag`]): it is refused before anything is written if it cannot be used.
    pub(super) fn plan(cfg: &RunConfig, shard: Shard) -> Result<Job> {
        if bag::Format::of(&cfg.input).is_none() || cfg.input.is_dir() {
            if let Some(topic) = &cfg.topic {
                bail!(
                    "--topic {topic} applies to bag input (--input FILE.bag or FILE.mcap), but {} is not one",
                    cfg.input.display()
                );
            }
            let mut frames = discover(&cfg.input, cfg.input_kind)?;
            frames.retain(|f| shard.owns(f.sequence.as_deref().unwrap_or(""), &f.name));
            return Ok(Job::Files(frames));
        }
        ensure!(
            cfg.input_kind == InputKind::Auto,
            "--input-kind {} does not apply to a bag: its clouds are voxelized like a scan; leave \
             --input-kind out",
            cfg.input_kind.name()
        );
        ensure!(
            cfg.input.is_file(),
            "cannot open input {}: no such file",
            cfg.input.display()
        );
        let bag = Bag::open(&cfg.input, cfg.topic.as_deref(), cfg.keep_going)?;
        let (stem, truth_dir) = (bag.stem(), bag.truth_dir());
        let frames = (0..bag.len())
            .map(|i| {
                let frame = Frame {
                    input: cfg.input.clone(),
                    // Not read: a bag frame's occupancy comes from its cloud (`Bag::clouds`).
                    kind: InputKind::Auto,
                    sequence: Some(stem.clone()),
                    name: kitti::frame_name(i),
                    truth_dir: Some(truth_dir.clone()),
                };
                (i, frame)
            })
            .filter(|(_, f)| shard.owns(&stem, &f.name))
            .collect();
        Ok(Job::Bag(bag, frames))
    }

    /// This shard's frames.
    pub(super) fn frames(&self) -> Vec<&Frame> {
        match self {
            Job::Files(frames) => frames.iter().collect(),
            Job::Bag(_, frames) => frames.iter().map(|(_, f)| f).collect(),
        }
    }

    /// Whether any frame is voxelized from points (and so needs a graph of the SemanticKITTI geometry).
    pub(super) fn has_points(&self) -> bool {
        match self {
            Job::Files(frames) => frames
                .iter()
                .any(|f| matches!(f.kind, InputKind::Velodyne | InputKind::Pcd)),
            Job::Bag(..) => true,
        }
    }
}
