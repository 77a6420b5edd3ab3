//! Training: loss, optimizer schedule, the epoch loop and checkpoints.

pub mod checkpoint;
