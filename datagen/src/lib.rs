//! Dataset generation: simulated LiDAR sequences and SemanticKITTI-style SSC labels built from them.

pub mod ssc_labels;
