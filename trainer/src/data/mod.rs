//! Training data: SemanticKITTI-layout datasets ([`dataset`]), flips and crops ([`augment`]) and a
//! background loader that batches them ([`loader`]).

pub mod augment;
pub mod dataset;
pub mod loader;
