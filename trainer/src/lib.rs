//! LMSC trainer: the LMSCNet network in libtorch (tch), its training loop and the ONNX export.
//!
//! Pipeline, in module order: [`data`] reads SemanticKITTI-layout datasets, [`model`] defines the
//! network once, [`train`] fits it, [`export`] writes one ONNX graph per output scale; [`commands`]
//! glues them to the `trainer` CLI ([`cli`]).

pub mod bench;
pub mod cli;
pub mod commands;
pub mod data;
pub mod export;
pub mod model;
pub mod pipeline;
pub mod train;
