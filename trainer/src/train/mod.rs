//! Training: loss, optimizer, the epoch loop with validation, checkpoints and the training curve.

pub mod checkpoint;
pub mod curve;
pub mod fit;
pub mod loss;
pub mod optim;
