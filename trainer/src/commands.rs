//! The `trainer` subcommands: thin glue from parsed arguments to the library.

use crate::bench;
use crate::cli::{BenchForwardArgs, BenchTrainArgs, EvalArgs, InfoArgs, TrainArgs};
use crate::data::dataset::Dataset;
use crate::model::info::{default_variants, model_info};
use crate::model::{ModelConfig, Variant};
use crate::train::checkpoint;
use crate::train::fit;
use crate::train::loss::{Lovasz, LovaszClasses};
use crate::train::options::{parse_device, MixData, TrainOptions};
use anyhow::{bail, Context, Result};
use lmsc_runtime::grid::NUM_CLASSES;

pub fn info(a: &InfoArgs) -> Result<()> {
    let variant = if a.single_scale {
        Variant::SingleScale
    } else {
        Variant::Multiscale
    };
    let cfgs = if a.grid == lmsc_runtime::grid::GridDims::SEMANTIC_KITTI && !a.single_scale {
        default_variants().to_vec()
    } else {
        vec![ModelConfig {
            grid: a.grid,
            num_classes: NUM_CLASSES,
            variant,
        }]
    };
    for cfg in cfgs {
        let i = model_info(&cfg)?;
        if a.json {
            println!("{}", serde_json::to_string(&i)?);
        } else {
            println!("{}", i.table());
        }
    }
    Ok(())
}

pub fn train_options(a: &TrainArgs) -> Result<(TrainOptions, bool)> {
    let (out, resume) = match (&a.out, &a.resume) {
        (_, Some(r)) => (r.clone(), true),
        (Some(o), None) => (o.clone(), false),
        (None, None) => {
            bail!("give --out RUN_DIR for a new run or --resume RUN_DIR to continue one")
        }
    };
    let data = match (&a.data, resume) {
        (Some(d), _) => d.clone(),
        (None, true) => Default::default(), // taken from the run's options.json
        (None, false) => {
            bail!("give --data ROOT (a SemanticKITTI-layout dataset; `trainer synth` makes one)")
        }
    };
    Ok((
        TrainOptions {
            data,
            out,
            epochs: a.epochs,
            batch: a.batch,
            crop: a.crop,
            crop_candidates: a.crop_candidates,
            crop_focus: a.crop_focus,
            sensor: crate::data::sensor::SensorAugment {
                yaw_deg: a.yaw,
                beam_drop: a.beam_drop,
                pitch_deg: a.pitch,
                layer_drop: a.layer_drop,
                layer_drop_from: a.layer_drop_from,
            },
            class_weights: a.class_weights,
            lr: a.lr,
            lr_decay: a.lr_decay,
            seed: a.seed,
            variant: a.variant(),
            grid: a.grid,
            release: a.release.clone(),
            train_sequences: a.train_sequences.clone(),
            val_sequences: a.val_sequences.clone(),
            flips: !a.no_flips,
            workers: a.workers,
            max_train: a.max_train,
            max_val: a.max_val,
            threads: crate::cli::threads(a.threads),
            device: a.device.clone(),
            init: a.init.clone(),
            val_data: a.val_data.clone(),
            repeat: a.repeat,
            mix: a.mix_data.clone().map(|data| MixData {
                data,
                sequences: a.mix_sequences.clone(),
                per_epoch: a.mix_per_epoch,
            }),
            coarse_epochs: a.coarse_epochs,
            observed_loss: a.observed_loss,
            lovasz: a.lovasz,
            lovasz_classes: a.lovasz_classes,
            head_window: a.head_window,
            val_every: a.val_every,
            progress: true,
        },
        resume,
    ))
}

pub fn train(a: &TrainArgs) -> Result<()> {
    let (opts, resume) = train_options(a)?;
    let s = fit::train(opts, resume)?;
    let last = s.records.last().context("no epoch ran")?;
    println!(
        "trained {} epochs; best checkpoint {}, last {}",
        last.epoch,
        s.best.display(),
        s.last.display()
    );
    Ok(())
}

pub fn eval(a: &EvalArgs) -> Result<()> {
    let device = parse_device(&a.device)?;
    let (net, _meta) = checkpoint::load(&a.checkpoint, device)?;
    let ds = Dataset::open(&a.data, &a.sequences, net.config.grid, a.release.parse()?)?;
    if let Some(n) = &ds.notice {
        eprintln!("{n}");
    }
    let r = crate::train::evaluate::evaluate_into(
        &net,
        &ds,
        a.max_frames,
        1,
        !a.json,
        None,
        !a.no_observed,
    )?;
    if a.json {
        println!("{}", serde_json::to_string(&r.metrics())?);
    } else {
        println!(
            "{} frames of {:?}:\n{}",
            a.max_frames.unwrap_or(ds.len()).min(ds.len()),
            a.sequences,
            r.table()
        );
    }
    Ok(())
}

pub fn bench_forward(a: &BenchForwardArgs) -> Result<()> {
    if let Some(t) = crate::cli::threads(a.threads) {
        tch::set_num_threads(t as i32);
    }
    let timings = bench::bench_forward(a.checkpoint.as_deref(), &a.scales, a.iters, a.grid)?;
    for t in timings {
        if a.json {
            println!("{}", serde_json::to_string(&t)?);
        } else {
            println!(
                "tch eager forward {}: median {:.1} ms, min {:.1} ms ({} iters)",
                t.scale, t.median_ms, t.min_ms, t.iters
            );
        }
    }
    Ok(())
}

pub fn bench_train(a: &BenchTrainArgs) -> Result<()> {
    if let Some(t) = crate::cli::threads(a.threads) {
        tch::set_num_threads(t as i32);
    }
    if !(a.lovasz.is_finite() && a.lovasz >= 0.0) {
        bail!(
            "--lovasz {}: the term's weight must be 0 (off) or positive",
            a.lovasz
        );
    }
    println!(
        "CPU: {}, {} libtorch threads",
        lmsc_runtime::engine::tuning::cpu_model(),
        tch::get_num_threads()
    );
    let line = |b: usize, t: &bench::TrainStepTiming, what: &str| {
        let rss = t
            .peak_rss_mib
            .map(|m| format!("{m:.0} MiB"))
            .unwrap_or_else(|| "n/a".into());
        println!(
            "training step{what}, batch {b}, grid {}: median {:.3} s, peak RSS so far {rss}",
            a.grid, t.median_s
        );
    };
    let lovasz = Lovasz {
        weight: a.lovasz,
        classes: LovaszClasses::All,
    };
    for &b in &a.batch {
        if a.lovasz <= 0.0 {
            line(b, &bench::bench_train(b, a.iters, a.grid, Lovasz::OFF)?, "");
            continue;
        }
        let mut ratios = Vec::new();
        for r in 1..=a.rounds.max(1) {
            let off = bench::bench_train(b, a.iters, a.grid, Lovasz::OFF)?;
            let on = bench::bench_train(b, a.iters, a.grid, lovasz)?;
            line(b, &off, &format!(" (round {r}, cross-entropy only)"));
            line(b, &on, &format!(" (round {r}, + Lovász x {})", a.lovasz));
            ratios.push(on.median_s / off.median_s);
        }
        ratios.sort_by(f64::total_cmp);
        println!(
            "batch {b}: with Lovász / without, per round: {}",
            ratios
                .iter()
                .map(|r| format!("{r:.2}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}

pub fn default_pipeline() -> Result<()> {
    crate::pipeline::run_pipeline(&crate::pipeline::PipelineArgs::default())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A negative or NaN Lovász weight is refused before any step runs (0 means off).
    #[test]
    fn bench_train_refuses_a_negative_lovasz_weight() {
        for w in [-1.0, f64::NAN] {
            let a = BenchTrainArgs {
                batch: vec![1],
                iters: 1,
                grid: "8x8x8".parse().unwrap(),
                threads: Some(1),
                lovasz: w,
                rounds: 1,
            };
            let e = bench_train(&a).unwrap_err().to_string();
            assert!(e.contains("--lovasz") && e.contains("positive"), "{e}");
        }
    }
}
