//! Training: loss, optimizer, the epoch loop with validation, checkpoints, the training curve, and the
//! real-data protocol (folds by sequence).

pub mod checkpoint;
pub mod curve;
pub mod fit;
pub mod logit_adjust;
pub mod loss;
pub mod optim;
pub mod protocol;
