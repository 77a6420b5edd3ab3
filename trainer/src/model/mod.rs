//! The network: one definition ([`lmscnet::build`] -> [`graph::Graph`]) from which the tch module
//! ([`net::Net`]), the ONNX export and the parameter/FLOP report ([`info`]) are all derived.

pub mod fusion;
pub mod graph;
pub mod info;
pub mod lmscnet;
pub mod net;

pub use fusion::{Fusion, FusionTerm};
pub use lmscnet::{ModelConfig, Variant};
pub use net::{HeadWindow, Net};
