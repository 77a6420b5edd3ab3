//! Figure-printing benchmarks on the libtorch side: eager forward per scale (the baseline for the
//! runtime's ratio) and full-size training steps with peak memory.

use crate::model::{ModelConfig, Net, Variant};
use crate::train::checkpoint;
use crate::train::evaluate::trained_scales;
use crate::train::loss::{class_weight_tensor, total_loss, Lovasz};
use crate::train::optim::Adam;
use anyhow::Result;
use lmsc_runtime::grid::{GridDims, Scale};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

#[derive(Serialize, Debug)]
pub struct Timing {
    pub scale: String,
    pub median_ms: f64,
    pub min_ms: f64,
    pub iters: usize,
}

pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Random sparse occupancy (`fraction` of voxels set), seeded through libtorch's generator.
pub fn random_occupancy(batch: usize, grid: GridDims, fraction: f64, seed: i64) -> Tensor {
    tch::manual_seed(seed);
    let dims = [batch as i64, grid.x as i64, grid.y as i64, grid.z as i64];
    Tensor::rand(dims, (Kind::Float, Device::Cpu))
        .lt(fraction)
        .to_kind(Kind::Float)
}

pub fn bench_forward(
    checkpoint_path: Option<&Path>,
    scales: &[Scale],
    iters: usize,
    grid: GridDims,
) -> Result<Vec<Timing>> {
    let net = match checkpoint_path {
        Some(p) => checkpoint::load(p, Device::Cpu)?.0,
        None => {
            tch::manual_seed(0);
            Net::new(
                ModelConfig {
                    grid,
                    num_classes: 20,
                    variant: Variant::Multiscale,
                },
                Device::Cpu,
            )?
        }
    };
    let g = net.config.grid;
    let scales = if scales.is_empty() {
        net.graph.scales()
    } else {
        scales.to_vec()
    };
    let x = random_occupancy(1, g, 0.006, 1);
    let mut out = Vec::new();
    for scale in scales {
        // Warm-up run (allocator, thread pool), then timed runs.
        tch::no_grad(|| net.forward(&x, &[scale], false))?;
        let mut ms = Vec::new();
        for _ in 0..iters.max(1) {
            let t = Instant::now();
            let y = tch::no_grad(|| net.forward(&x, &[scale], false))?;
            drop(y);
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let min_ms = ms.iter().cloned().fold(f64::INFINITY, f64::min);
        out.push(Timing {
            scale: scale.name().into(),
            median_ms: median(&mut ms),
            min_ms,
            iters: iters.max(1),
        });
    }
    Ok(out)
}

#[derive(Serialize, Debug)]
pub struct TrainStepTiming {
    pub batch: usize,
    pub median_s: f64,
    pub peak_rss_mib: Option<f64>,
}

/// Full training steps (forward over all heads, the 4-scale loss, backward, Adam) on random data:
/// every class present in the targets, the Lovász term's dearest case.
pub fn bench_train(
    batch: usize,
    iters: usize,
    grid: GridDims,
    lovasz: Lovasz,
) -> Result<TrainStepTiming> {
    tch::manual_seed(0);
    let cfg = ModelConfig {
        grid,
        num_classes: 20,
        variant: Variant::Multiscale,
    };
    let net = Net::new(cfg, Device::Cpu)?;
    let mut adam = Adam::new(net.trainable_named(), 1e-3);
    let scales = trained_scales(cfg.variant);
    let w = class_weight_tensor(20, Device::Cpu)?;
    let x = random_occupancy(batch, grid, 0.006, 2);
    let targets: Vec<Tensor> = scales
        .iter()
        .map(|s| {
            let d = grid.at(*s).unwrap_or(grid);
            Tensor::randint(
                20,
                [batch as i64, d.x as i64, d.y as i64, d.z as i64],
                (Kind::Int64, Device::Cpu),
            )
        })
        .collect();
    let mut times = Vec::new();
    // One untimed warm-up step (allocator, thread pool, Adam's first moments), as the PyTorch side does.
    for k in 0..=iters.max(1) {
        let t = Instant::now();
        let outs = net.forward(&x, &scales, true)?;
        let (loss, _) = total_loss(&outs, &targets, &w, lovasz)?;
        adam.zero_grad();
        loss.backward();
        adam.step();
        if k > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(TrainStepTiming {
        batch,
        median_s: median(&mut times),
        peak_rss_mib: lmsc_runtime::host::peak_rss_mib(),
    })
}
