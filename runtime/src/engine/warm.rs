//! Warming an engine up before its first real scan.
//!
//! Why: a graph's first call allocates its scratch and touches every page of it for the first time,
//! and ONNX Runtime sets up its first run. On a 2-core Zen 3 the gated 1:1 graph's first call took
//! 524-716 ms against 281-295 ms warm, so a node that must meet a deadline misses its first scan at
//! each scale and its deadline rule remembers that (see [`crate::anytime`]). A node calls
//! [`Engine::warm_up`] once after opening, where a start-up second costs nothing.

use super::{Engine, Want};
use crate::error::Result;
use crate::grid::Scale;
use ndarray::Array3;
use std::time::{Duration, Instant};

impl Engine {
    /// Runs every loaded scale once on a grid with every voxel occupied, so that each graph's buffers
    /// exist and a gated head computes, and so touches, all of its scratch; returns each scale's time
    /// (the cold cost, not a latency to plan with). The outputs are dropped.
    ///
    /// Sequential callers always get a graph's first session, the one this warms; a pool of
    /// [`super::EngineOptions::sessions_per_graph`] sessions warms its others on their first use.
    pub fn warm_up(&self) -> Result<Vec<(Scale, Duration)>> {
        let g = self.grid();
        let full = Array3::<u8>::ones(g.shape());
        self.scales()
            .into_iter()
            .map(|s| {
                let t = Instant::now();
                self.complete_one(full.view(), s, Want::LABELS)?;
                Ok((s, t.elapsed()))
            })
            .collect()
    }
}
