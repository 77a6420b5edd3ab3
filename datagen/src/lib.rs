//! Dataset generation: simulated LiDAR sequences and SemanticKITTI-style SSC labels built from them.

pub mod cli;
pub mod ssc_labels;
pub mod stats;
pub mod synth;
