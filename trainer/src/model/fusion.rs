//! Coarse heads fused into the 1:1 output: `l_1:1 + sum_s w_s * up(log_softmax(l_s))`, each coarse
//! voxel's log-probabilities added to the fine voxels it covers.
//!
//! Why: on real scans the 1:2 and 1:4 heads classify better than the 1:1 head even at 1:1 (they
//! see each object with fewer, denser voxels), and the 1:1 graph computes their inputs anyway; their
//! heads cost ~1/8 and ~1/64 of the 1:1 head. The arg-max equals that of `log_softmax(l_1:1) + ...`
//! (the fine log-sum-exp is one constant per voxel), so the fused output keeps the fine logits and
//! adds a product-of-experts prior; trained weights do not change, only the deployed graph.

use super::graph::{Graph, Op, ValueId};
use anyhow::{bail, ensure, Result};
use lmsc_runtime::grid::Scale;
use serde::{Deserialize, Serialize};

/// One coarse head's share of the fused 1:1 output.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionTerm {
    pub scale: Scale,
    /// `w_s`: how much its log-probabilities count against the fine logits.
    pub weight: f32,
}

/// The coarse heads fused into the 1:1 output; empty (or all-zero weights) is the plain network.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Fusion {
    pub terms: Vec<FusionTerm>,
}

impl Fusion {
    pub fn new(terms: &[(Scale, f32)]) -> Fusion {
        Fusion {
            terms: terms
                .iter()
                .map(|&(scale, weight)| FusionTerm { scale, weight })
                .collect(),
        }
    }

    /// The terms that change anything, coarsest first (the order the graph sums them in).
    pub fn active(&self) -> Vec<FusionTerm> {
        let mut t: Vec<FusionTerm> = self
            .terms
            .iter()
            .copied()
            .filter(|t| t.weight != 0.0)
            .collect();
        t.sort_by_key(|t| std::cmp::Reverse(t.scale.factor()));
        t
    }

    pub fn is_identity(&self) -> bool {
        self.active().is_empty()
    }

    pub fn validate(&self) -> Result<()> {
        let mut seen = Vec::new();
        for t in &self.terms {
            ensure!(
                t.scale != Scale::S1_1,
                "fusion: the 1:1 head cannot be fused into itself"
            );
            ensure!(
                t.weight.is_finite() && t.weight >= 0.0,
                "fusion: the {} weight {} is not a finite non-negative number",
                t.scale,
                t.weight
            );
            ensure!(
                !seen.contains(&t.scale),
                "fusion: {} is named twice",
                t.scale
            );
            seen.push(t.scale);
        }
        Ok(())
    }

    /// One line for logs and cards: `1:2 x 0.5 + 1:4 x 0.5`, or `none`.
    pub fn describe(&self) -> String {
        let t = self.active();
        if t.is_empty() {
            return "none".into();
        }
        let mut t = t;
        t.reverse();
        t.iter()
            .map(|t| format!("1:{} x {}", t.scale.factor(), t.weight))
            .collect::<Vec<_>>()
            .join(" + ")
    }
}

/// Rewrites `g`'s 1:1 output into the fused one (new nodes appended; every other output and every
/// parameter unchanged). The prior is summed coarsest first at each term's own resolution, then
/// added to the fine logits: `l_1:1 + up(w_2 lp_2 + up(w_4 lp_4))`; the runtime's kernels sum in the
/// same order.
pub fn apply(g: &mut Graph, fusion: &Fusion) -> Result<()> {
    fusion.validate()?;
    let terms = fusion.active();
    if terms.is_empty() {
        return Ok(());
    }
    let fine = g.output(Scale::S1_1)?;
    let mut acc: Option<(ValueId, usize)> = None;
    for t in &terms {
        let head = g.output(t.scale)?;
        let name = format!("fusion.{}", t.scale.name());
        let lp = g.add(format!("{name}.log_softmax"), Op::LogSoftmax, &[head]);
        let w = g.add(format!("{name}.weight"), Op::Scale { by: t.weight }, &[lp]);
        let f = t.scale.factor();
        acc = Some(match acc {
            None => (w, f),
            Some((a, fa)) => {
                if fa % f != 0 {
                    bail!("fusion: 1:{fa} does not upsample to 1:{f}");
                }
                let sum = g.add(
                    format!("{name}.sum"),
                    Op::AddUpsampled { factor: fa / f },
                    &[w, a],
                );
                (sum, f)
            }
        });
    }
    let Some((prior, f)) = acc else {
        return Ok(());
    };
    let out = g.add("fusion.1_1", Op::AddUpsampled { factor: f }, &[fine, prior]);
    for o in g.outputs.iter_mut() {
        if o.0 == Scale::S1_1 {
            o.1 = out;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::lmscnet::{build, ModelConfig, Variant};
    use lmsc_runtime::grid::GridDims;

    fn cfg() -> ModelConfig {
        ModelConfig {
            grid: GridDims::new(32, 16, 8),
            num_classes: 5,
            variant: Variant::Multiscale,
        }
    }

    #[test]
    fn the_fused_output_needs_the_coarse_heads_and_keeps_its_shape() {
        let plain = build(&cfg()).unwrap();
        let mut g = plain.clone();
        apply(
            &mut g,
            &Fusion::new(&[(Scale::S1_2, 0.5), (Scale::S1_4, 0.25)]),
        )
        .unwrap();
        let shapes = g.shapes([1, 32, 16, 8]).unwrap();
        assert_eq!(
            shapes[g.output(Scale::S1_1).unwrap()],
            vec![1, 5, 32, 16, 8]
        );
        let need = g.needed(&[Scale::S1_1]).unwrap();
        for head in ["seg_head_1_2.conv_classes", "seg_head_1_4.conv_classes"] {
            let i = g.nodes.iter().position(|n| n.name == head).unwrap();
            assert!(need[i], "{head} is not computed for the fused 1:1 output");
        }
        assert!(!need[g.output(Scale::S1_8).unwrap()]);
        // No parameters added, none lost.
        assert_eq!(g.all_params(), plain.all_params());
        for s in [Scale::S1_2, Scale::S1_4, Scale::S1_8] {
            assert_eq!(g.output(s).unwrap(), plain.output(s).unwrap());
        }
    }

    #[test]
    fn zero_weights_leave_the_graph_alone_and_bad_terms_are_refused() {
        let plain = build(&cfg()).unwrap();
        let mut g = plain.clone();
        apply(&mut g, &Fusion::new(&[(Scale::S1_2, 0.0)])).unwrap();
        assert_eq!(g.nodes.len(), plain.nodes.len());
        for bad in [
            Fusion::new(&[(Scale::S1_1, 1.0)]),
            Fusion::new(&[(Scale::S1_2, -1.0)]),
            Fusion::new(&[(Scale::S1_2, f32::NAN)]),
            Fusion::new(&[(Scale::S1_2, 1.0), (Scale::S1_2, 0.5)]),
        ] {
            assert!(apply(&mut plain.clone(), &bad).is_err(), "{bad:?}");
        }
        assert_eq!(
            Fusion::new(&[(Scale::S1_4, 0.5), (Scale::S1_2, 1.0)]).describe(),
            "1:2 x 1 + 1:4 x 0.5"
        );
    }
}
