//! The real stages: training and evaluation frames from labelled scans, the fine-tuning schedule, every
//! fine-tuning run (the shipped model's and the folds'), then the choices made on the folds
//! ([`super::choices`]).

use super::choices::{self, Choices};
use super::{PipelineArgs, Stages};
use crate::data::real::{self, RealData, RealOptions};
use crate::data::sensor::SensorAugment;
use crate::train::options::MixData;
use crate::train::protocol::{self, FineTune, ProtocolReport};
use crate::train::run_log::{self, EpochRecord, RunPaths};
use crate::train::{fusion_choice, logit_adjust, parallel};
use anyhow::Result;
use lmsc_runtime::grid::{Scale, NUM_CLASSES};
use std::path::{Path, PathBuf};

/// What the real stages found and chose, for the export and the card.
pub struct RealOutcome {
    pub data: RealData,
    pub source_shown: PathBuf,
    /// The pre-trained (simulated-only) weights scored on the same held-out frames.
    pub baseline: Option<ProtocolReport>,
    pub protocol: Option<ProtocolReport>,
    pub schedule: FineTune,
    /// The final fine-tuning's log (validation on the simulated validation sequence).
    pub final_records: Vec<EpochRecord>,
    /// Class mix and densities of the simulated and the real training frames.
    pub sim_vs_real: String,
    /// Logit adjustment chosen on the protocol's folds (None without the protocol).
    pub adjust: Option<logit_adjust::Adjustment>,
    /// The shift the shipped model's heads got, per scale (empty without the protocol).
    pub shipped_bias: Vec<(Scale, [f32; NUM_CLASSES])>,
    /// The coarse heads' fusion into 1:1, chosen on the folds after the adjustment (None without the
    /// protocol or with `--no-fusion`).
    pub fusion: Option<fusion_choice::FusionChoice>,
}

/// Real training and evaluation frames, the final fine-tuning on every real sequence, and (with
/// `--folds`) the protocol with the pre-trained baseline on the same frames.
pub(super) fn stages(
    a: &PipelineArgs,
    src: &Path,
    sim_ckpt: &Path,
    sim_val: &[String],
    st: &mut Stages,
) -> Result<RealOutcome> {
    let (data, sim_vs_real) = frames(a, src, st)?;
    let schedule = schedule(a, sim_ckpt);
    let dir = a.run.join("real");
    fine_tune(a, &data, &schedule, &dir, sim_val, st)?;
    let chosen = match a.folds {
        0 => Choices::default(),
        _ => choices::on_folds(a, &data, &schedule, sim_ckpt, &dir, st)?,
    };
    let final_records = run_log::read_log(&RunPaths::new(&dir.join("final")).log)?;
    let shipped_bias = choices::shipped_bias(&data, &chosen)?;
    Ok(RealOutcome {
        adjust: chosen.adjust,
        fusion: chosen.fusion,
        shipped_bias,
        data,
        source_shown: src.to_path_buf(),
        baseline: chosen.baseline,
        protocol: chosen.protocol,
        schedule,
        final_records,
        sim_vs_real,
    })
}

/// Builds (or reuses) the real training and evaluation frames and prints how they compare with the
/// simulated ones; returns the frames and that comparison's table.
fn frames(a: &PipelineArgs, src: &Path, st: &mut Stages) -> Result<(RealData, String)> {
    let work = a.data.with_file_name("real");
    st.start(&format!(
        "real training and evaluation frames from {}",
        src.display()
    ));
    let data = real::prepare(src, &work, &RealOptions::default(), true)?;
    eprint!("{}", real::density_table(&data.density));
    let sim_vs_real = real::sim_real_table(&a.data, &data.train_root, a.grid)?;
    eprint!("{sim_vs_real}");
    Ok((data, sim_vs_real))
}

/// The fine-tuning schedule every real run shares, from the pipeline's `--real-*` knobs.
pub(super) fn schedule(a: &PipelineArgs, sim_ckpt: &Path) -> FineTune {
    let (epochs, coarse_epochs, lr_decay) = a.real_schedule();
    FineTune {
        init: sim_ckpt.to_path_buf(),
        epochs,
        coarse_epochs,
        batch: a.batch,
        crop: a.real_crop,
        crop_candidates: a.real_crop_candidates,
        crop_focus: a.real_crop_focus,
        sensor: SensorAugment {
            yaw_deg: a.real_yaw,
            beam_drop: a.real_beam_drop,
            pitch_deg: a.real_pitch,
            layer_drop: a.real_layer_drop,
            layer_drop_from: a.real_layer_drop_from,
        },
        class_weights: a.real_class_weights,
        lr: a.real_lr,
        lr_decay,
        observed_loss: a.real_observed_loss,
        lovasz: a.real_lovasz,
        lovasz_classes: a.real_lovasz_classes,
        head_window: (a.real_head_window > 0).then_some(a.real_head_window),
        repeat: a.real_repeat,
        mix: (a.mix_sim > 0).then(|| MixData {
            data: a.data.clone(),
            sequences: a.sim_split().0,
            per_epoch: a.mix_sim,
        }),
        seed: a.seed,
        threads: None,
        progress: true,
    }
}

/// Every fine-tuning run at once (the shipped model's first: it has the most frames), side by side
/// where that pays (train/parallel.rs); the protocol then scores the folds it finds trained.
fn fine_tune(
    a: &PipelineArgs,
    data: &RealData,
    schedule: &FineTune,
    dir: &Path,
    sim_val: &[String],
    st: &mut Stages,
) -> Result<()> {
    let mut fin = schedule.options(
        data,
        &dir.join("final"),
        &data.sequences,
        &a.data,
        sim_val,
        Some(a.val_frames),
    );
    // Only the last epoch's simulated score reaches the card; validating every full epoch cost ~4 min.
    fin.val_every = schedule.epochs;
    let mut runs = vec![fin];
    if a.folds > 0 {
        let folds = protocol::folds(&data.sequences, a.folds)?;
        runs.extend(protocol::fold_options(data, &folds, schedule, dir));
    }
    let workers = parallel::Workers::detect(a.jobs, runs.len());
    st.start(&match &workers {
        Ok(w) => format!(
            "fine-tuning: the shipped model and {} folds, {} at a time",
            runs.len() - 1,
            w.jobs
        ),
        Err(why) => format!(
            "fine-tuning: the shipped model and {} folds, one after another ({why})",
            runs.len() - 1
        ),
    });
    parallel::train_all(&runs, workers.as_ref().ok())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default job fine-tunes with the quick recipe, the 32 head window and the simulated
    /// training sequences (not the validation one) mixed in.
    #[test]
    fn the_default_schedule_is_the_quick_recipe_with_simulated_training_frames_mixed_in() {
        let a = PipelineArgs::default();
        let s = schedule(&a, Path::new("sim.safetensors"));
        assert_eq!(
            (s.epochs, s.coarse_epochs, s.lr_decay),
            (34, 20, 0.925),
            "{s:?}"
        );
        assert_eq!((s.crop, s.head_window, s.batch), (64, Some(32), 2));
        assert_eq!(s.sensor.pitch_deg, 1.5);
        let mix = s.mix.expect("--mix-sim 20 mixes simulated frames in");
        assert_eq!(mix.sequences, ["00", "01", "02"]);
        assert_eq!((mix.per_epoch, mix.data), (20, a.data.clone()));
        let none = PipelineArgs {
            mix_sim: 0,
            real_head_window: 0,
            ..PipelineArgs::default()
        };
        let s = schedule(&none, Path::new("sim.safetensors"));
        assert!(s.mix.is_none() && s.head_window.is_none(), "{s:?}");
    }
}
