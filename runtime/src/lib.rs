//! LMSC runtime: everything needed to run LMSCNet semantic scene completion without libtorch.
//!
//! Pipeline, in module order: [`formats`] reads SemanticKITTI files, [`voxelize`] turns a LiDAR scan into
//! an occupancy grid, [`engine`] completes it through ONNX Runtime at a chosen [`grid::Scale`], and
//! [`labels`], [`pooling`] and [`metrics`] map, downscale and score label grids.

// Every unsafe operation sits in its own `unsafe` block with a `// SAFETY:` line, even inside an
// `unsafe fn`: the fn states a contract for callers, the block says why each use keeps it.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod anytime;
pub mod beams;
pub mod contract;
pub mod embed;
pub mod engine;
pub mod error;
pub mod eval;
pub mod formats;
pub mod fsutil;
#[doc(hidden)]
pub mod fuzzing;
pub mod grid;
pub mod host;
pub mod input;
pub mod kitti;
pub mod labels;
pub mod latency;
pub mod limits;
pub mod manifest;
pub mod metrics;
pub mod native;
pub mod nav;
pub mod observed;
pub(crate) mod pool;
pub mod pooling;
pub mod shard;
pub mod voxelize;

pub use error::{Error, Result};
