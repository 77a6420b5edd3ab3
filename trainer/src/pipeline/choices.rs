//! What the folds decide: the pre-trained baseline on the held-out frames, the protocol's scores, the
//! logit adjustment and the fusion chosen on them, and the head shifts the shipped model gets.

use super::{PipelineArgs, Stages};
use crate::data::real::RealData;
use crate::train::protocol::{self, FineTune, ProtocolReport};
use crate::train::{fusion_choice, logit_adjust};
use anyhow::Result;
use lmsc_runtime::grid::{Scale, NUM_CLASSES};
use std::path::Path;

/// The protocol's outcome; all `None` without folds.
#[derive(Default)]
pub(super) struct Choices {
    pub baseline: Option<ProtocolReport>,
    pub protocol: Option<ProtocolReport>,
    pub adjust: Option<logit_adjust::Adjustment>,
    pub fusion: Option<fusion_choice::FusionChoice>,
}

/// The baseline, the protocol, the adjustment and (unless `--no-fusion`, and with two folds or more)
/// the fusion, each its own stage, over the folds the fine-tuning trained in `dir`.
pub(super) fn on_folds(
    a: &PipelineArgs,
    data: &RealData,
    schedule: &FineTune,
    sim_ckpt: &Path,
    dir: &Path,
    st: &mut Stages,
) -> Result<Choices> {
    st.start("the pre-trained weights on the held-out real frames (baseline)");
    let baseline = baseline(a, data, schedule, sim_ckpt, dir)?;
    st.start(&format!(
        "real-data protocol: scoring {} folds by sequence",
        a.folds
    ));
    let p = protocol::run_protocol(data, a.folds, schedule, dir)?;
    p.write(dir)?;
    eprint!("{}", p.markdown());
    st.start("logit adjustment: tau, share floor and empty shift per scale, nested over the folds");
    let adj = logit_adjust::run(data, &p, dir)?;
    eprint!("{}", adj.markdown());
    let mut fusion = None;
    if !a.no_fusion && p.folds.len() >= 2 {
        st.start("fusing the coarse heads into 1:1: weights nested over the folds");
        let fc = fusion_choice::run(data, &p, &adj, a.fusion_objective(), dir)?;
        eprint!("{}", fc.markdown());
        fusion = Some(fc);
    }
    Ok(Choices {
        baseline: Some(baseline),
        protocol: Some(p),
        adjust: Some(adj),
        fusion,
    })
}

/// The pre-trained weights scored on every fold's held-out frames, written to `dir/baseline`.
fn baseline(
    a: &PipelineArgs,
    data: &RealData,
    schedule: &FineTune,
    sim_ckpt: &Path,
    dir: &Path,
) -> Result<ProtocolReport> {
    let base = ProtocolReport {
        folds: protocol::folds(&data.sequences, a.folds)?
            .into_iter()
            .map(|f| {
                let d = dir.join("baseline").join(format!("fold_{}", f.index));
                protocol::score_fold(data, f, sim_ckpt, &d)
            })
            .collect::<Result<_>>()?,
        schedule: schedule.clone(),
    };
    base.write(&dir.join("baseline"))?;
    eprint!("{}", base.markdown());
    Ok(base)
}

/// The shift each head of the shipped model gets (empty without an adjustment). With the fusion, the
/// 1:1 head's is the one chosen on the fused scores.
pub(super) fn shipped_bias(
    data: &RealData,
    chosen: &Choices,
) -> Result<Vec<(Scale, [f32; NUM_CLASSES])>> {
    let counts = logit_adjust::training_counts(data, &data.sequences)?;
    let mut bias = match &chosen.adjust {
        Some(adj) => adj.shipped_biases(&counts)?,
        None => Vec::new(),
    };
    if let Some(fc) = chosen.fusion.as_ref().filter(|f| !f.fusion().is_identity()) {
        let q = logit_adjust::occupied_shares(&counts);
        for (scale, b) in bias.iter_mut() {
            if *scale == Scale::S1_1 {
                *b = fc.chosen.fine.bias(&q);
            }
        }
    }
    Ok(bias)
}
