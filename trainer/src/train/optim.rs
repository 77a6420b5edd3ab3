//! Adam (lr 1e-3, betas 0.9/0.999, eps 1e-8, no weight decay) with its moments held as plain tensors,
//! so `--resume` restores the optimizer exactly (tch's built-in optimizer state cannot be saved).

use anyhow::{Context, Result};
use std::collections::HashMap;
use std::path::Path;
use tch::{Kind, Tensor};

pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: i64,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    /// `params`: the trainable tensors by name (sorted, so the saved state has a stable layout).
    pub fn new(mut params: Vec<(String, Tensor)>, lr: f64) -> Adam {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            params,
            m,
            v,
        }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    pub fn step(&mut self) {
        self.step += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        tch::no_grad(|| {
            for (i, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let m = &mut self.m[i];
                let v = &mut self.v[i];
                let _ = m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2).g_add_(&(&g * &g * (1.0 - b2)));
                let denom = (&*v / bc2).sqrt() + self.eps;
                let update = (&*m / bc1) / denom * self.lr;
                let _ = p.g_sub_(&update);
            }
        });
    }

    /// Moments and step count as named tensors (`optim.m.NAME`, `optim.v.NAME`, `optim.step`), stored
    /// inside the checkpoint file so weights and optimizer state can never come from different epochs.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut named: Vec<(String, Tensor)> = Vec::new();
        for (i, (name, _)) in self.params.iter().enumerate() {
            named.push((format!("optim.m.{name}"), self.m[i].shallow_clone()));
            named.push((format!("optim.v.{name}"), self.v[i].shallow_clone()));
        }
        named.push(("optim.step".into(), Tensor::from_slice(&[self.step])));
        named
    }

    pub fn load_state(&mut self, named: &HashMap<String, Tensor>, source: &Path) -> Result<()> {
        let get = |k: &str| {
            named.get(k).map(|t| t.shallow_clone()).with_context(|| {
                format!(
                    "{}: no {k} (a checkpoint without optimizer state?)",
                    source.display()
                )
            })
        };
        for i in 0..self.params.len() {
            let name = self.params[i].0.clone();
            let (m, v) = (
                get(&format!("optim.m.{name}"))?,
                get(&format!("optim.v.{name}"))?,
            );
            tch::no_grad(|| {
                self.m[i].copy_(&m.to_kind(Kind::Float));
                self.v[i].copy_(&v.to_kind(Kind::Float));
            });
        }
        self.step = get("optim.step")?.int64_value(&[0]);
        Ok(())
    }
}
