//! Training data: SemanticKITTI-layout datasets ([`dataset`]), real labelled sequences made into training
//! and evaluation sets ([`real`]), flips and crops ([`augment`]), yaw and dropped beams ([`sensor`]), inputs at fewer
//! LiDAR layers ([`layers`]) and
//! a background loader that batches them ([`loader`]).

pub mod augment;
pub mod dataset;
pub mod layers;
pub mod loader;
pub mod real;
pub mod sensor;
