//! Test-time flip averaging, opt-in and for offline use: the grid and its left-right mirror (y, about
//! the sensor's forward axis: the grid is symmetric there, and every training sample was flipped so)
//! both run, the mirror's logits are mirrored back and the two are averaged before the arg-max. It
//! costs two passes and the float logits, so a robot's loop does not want it; an offline labelling or
//! mapping run may (issue 40).

use super::{softmax_classes, Completion, Engine, Want};
use crate::error::{ensure, rejected, Result};
use crate::grid::Scale;
use ndarray::{s, Array4, ArrayView3, Axis, Zip};

impl Engine {
    /// [`Engine::complete_one`] averaged over the grid [X, Y, Z] and its y mirror. The arg-max takes
    /// the first maximum of the averaged logits, then the observed-voxel rule applies to them as on
    /// one pass ([`super::EngineOptions::observed`]).
    pub fn complete_flip_averaged(
        &self,
        occupancy: ArrayView3<'_, u8>,
        scale: Scale,
        want: Want,
    ) -> Result<Completion> {
        let plain = self.complete_one(occupancy, scale, Want::LOGITS)?;
        let mirrored_input = occupancy.slice(s![.., ..;-1, ..]).to_owned();
        let mirrored = self.complete_one(mirrored_input.view(), scale, Want::LOGITS)?;
        let (Some(mut logits), Some(back)) = (plain.logits, mirrored.logits) else {
            return Err(rejected!(
                "{scale}: the graph returned no logits to average"
            ));
        };
        ensure!(
            logits.shape() == back.shape(),
            rejected!(
                "{scale}: the mirrored pass gave logits {:?}, the plain one {:?}",
                back.shape(),
                logits.shape()
            )
        );
        // [N, C, X, Y, Z]: mirror y back, then average.
        Zip::from(&mut logits)
            .and(&back.slice(s![.., .., .., ..;-1, ..]))
            .for_each(|a, &b| *a = 0.5 * (*a + b));
        let mut labels = Array4::<u8>::zeros(plain.labels.raw_dim());
        Zip::from(&mut labels)
            .and(logits.lanes(Axis(1)))
            .for_each(|label, l| {
                let mut best = 0;
                for (c, &v) in l.iter().enumerate() {
                    if v > l[best] {
                        best = c;
                    }
                }
                *label = best as u8;
            });
        if self.observed() {
            crate::observed::relabel_observed(
                labels.index_axis_mut(Axis(0), 0),
                logits.index_axis(Axis(0), 0),
                occupancy,
            )?;
        }
        let probabilities = want
            .contains(Want::PROBABILITIES)
            .then(|| softmax_classes(&logits.view()));
        Ok(Completion {
            scale,
            dims: plain.dims,
            labels,
            logits: want.contains(Want::LOGITS).then_some(logits),
            probabilities,
        })
    }
}
