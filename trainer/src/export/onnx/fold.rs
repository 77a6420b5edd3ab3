//! Reading a node's parameters for export, and folding an inference-mode BatchNorm into the Conv3d
//! before it (in f64, cast once), so the graph has no BN node the runtime's optimizer could miss.

use crate::model::graph::{Node, Op, BN_EPS};
use crate::model::Net;
use anyhow::{bail, ensure, Context, Result};
use tch::Kind;

/// Parameter access with the shape the IR promises checked, as f64 for exact folding.
pub(super) fn param(net: &Net, name: &str, shape: &[usize]) -> Result<Vec<f64>> {
    let t = net.param(name)?;
    let got: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
    ensure!(
        got == shape,
        "parameter {name} has shape {got:?}, the network graph expects {shape:?}"
    );
    let flat = t.flatten(0, -1).to_kind(Kind::Double);
    Vec::<f64>::try_from(&flat).with_context(|| format!("reading parameter {name}"))
}

pub(super) fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// A Conv3d's weights after any BatchNorm folding: `[cout, cin, k, k, k]` over (z, x, y), and a bias.
pub(super) struct Conv3dWeights {
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) k: usize,
    pub(super) pad: usize,
    pub(super) dilation: usize,
    pub(super) weight: Vec<f64>,
    pub(super) bias: Vec<f64>,
}

impl Conv3dWeights {
    pub(super) fn read(net: &Net, node: &Node) -> Result<Conv3dWeights> {
        let Op::Conv3d {
            cin,
            cout,
            k,
            pad,
            dilation,
            bias,
        } = node.op
        else {
            bail!("{} is not a Conv3d", node.name);
        };
        let weight = param(net, &format!("{}.weight", node.name), &[cout, cin, k, k, k])?;
        let bias = if bias {
            param(net, &format!("{}.bias", node.name), &[cout])?
        } else {
            vec![0.0; cout]
        };
        Ok(Conv3dWeights {
            cin,
            cout,
            k,
            pad,
            dilation,
            weight,
            bias,
        })
    }

    /// Applies an inference-mode BatchNorm after this convolution:
    /// `gamma * (conv(x) + b - mean) / sqrt(var + eps) + beta`, per output channel.
    pub(super) fn fold_batch_norm(&mut self, net: &Net, bn: &Node) -> Result<()> {
        let c = self.cout;
        let get = |leaf: &str| param(net, &format!("{}.{leaf}", bn.name), &[c]);
        let (gamma, beta, mean, var) = (
            get("weight")?,
            get("bias")?,
            get("running_mean")?,
            get("running_var")?,
        );
        let per_out = self.weight.len() / c;
        for o in 0..c {
            ensure!(
                var[o] >= 0.0,
                "{}.running_var[{o}] = {} is negative: the checkpoint is corrupt",
                bn.name,
                var[o]
            );
            let scale = gamma[o] / (var[o] + BN_EPS).sqrt();
            for w in &mut self.weight[o * per_out..(o + 1) * per_out] {
                *w *= scale;
            }
            self.bias[o] = (self.bias[o] - mean[o]) * scale + beta[o];
        }
        Ok(())
    }
}
