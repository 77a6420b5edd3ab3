//! Training data: SemanticKITTI-layout datasets ([`dataset`]), real labelled sequences made into training
//! and evaluation sets ([`real`]), flips and crops ([`augment`]) and a background loader that batches
//! them ([`loader`]).

pub mod augment;
pub mod dataset;
pub mod loader;
pub mod real;
