//! `MODEL_CARD.md`, written by the job that trained the model: data (with the real data's licence),
//! schedule, the real-data protocol table, simulated validation, stage times.

use super::{Outcome, PipelineArgs, RealOutcome};
use crate::train::loss::LovaszClasses;
use crate::train::run_log::ScaleMetrics;
use anyhow::Result;
use lmsc_runtime::fsutil::write_atomic;
use std::path::Path;

/// Validation scores per scale, as a Markdown table.
fn val_table(val: &[ScaleMetrics]) -> String {
    let mut s = String::from("| scale | IoU % | mIoU % |\n|---|---|---|\n");
    for m in val {
        s += &format!(
            "| {} | {:.2} | {:.2} |\n",
            m.scale,
            100.0 * m.iou,
            100.0 * m.miou
        );
    }
    s
}

/// The card, section by section, written atomically to `path`.
pub fn write(a: &PipelineArgs, o: &Outcome, path: &Path) -> Result<()> {
    let s = [
        header(o),
        int8(o),
        data(a, o),
        schedule(a, o),
        real_data(a, o),
        sim_validation(a, o),
        closing(o),
    ]
    .concat();
    Ok(write_atomic(path, s.as_bytes())?)
}

/// What the model is, its graphs and their input and outputs.
fn header(o: &Outcome) -> String {
    let mut s = String::from("# Model card: the default LMSC model\n\n");
    s += match &o.real {
        Some(_) => "LMSCNet (multiscale, 4 heads), pre-trained on the project's **simulated** data and fine-tuned on\n\
                    **real SemanticKITTI** scans (with simulated frames mixed in), by `cargo run -p trainer`.\n",
        None => "LMSCNet (multiscale, 4 heads) trained by `cargo run -p trainer` on the project's **simulated** data\n\
                 only: it is **not trained on real SemanticKITTI** and is nearly blind on real scans. Run the job\n\
                 where real labelled scans are (`--real ROOT`) for a model that works on them.\n",
    };
    s += "\n## Graphs\n\n| file | scale | params | GFLOPs |\n|---|---|---|---|\n";
    for g in &o.manifest.graphs {
        s += &format!(
            "| `{}` | {} | {} | {:.2} |\n",
            g.file.display(),
            g.scale,
            g.params.unwrap_or(0),
            g.gflops.unwrap_or(0.0)
        );
    }
    s += &format!(
        "\nInput `occupancy` uint8 [N, {}]; outputs `logits` float32 and `labels` uint8 at each scale (see README).\n\
         The runtime labels with the observed-voxel rule by default (a voxel the scan hit takes its best\n\
         non-empty class; `--no-observed` gives the graphs' own arg-max), and every figure below is scored so.\n\
         The graphs carry the native-kernel description and activation ranges measured on 8 training frames\n\
         (`trainer export --calibrate`), so `--kernels native-int8` works on them.\n",
        o.manifest.grid_dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
    );
    s
}

/// The int8 path's agreement with float, or why it was not measured.
fn int8(o: &Outcome) -> String {
    let mut s = String::new();
    s += "\n## int8 (`lmsc-runtime --kernels native-int8`)\n\n";
    match &o.int8 {
        Ok(rows) => {
            s += &format!(
                "The runtime's int8 ONNX Runtime part against the float one, same weights, on `{}` (measured by the\n\
                 job; `scripts/compare_kernels.py` does the same from the command line; \"occupied\" = voxels either\n\
                 path calls non-empty; \"kept in float\": the layers the exporter measured int8 must not round, see the README).{}\n\n",
                o.int8_input.display(),
                if o.real.is_some() {
                    " The shipped model trained on these sequences, so its IoU / mIoU here are not held-out\n\
                     figures (the protocol below has those); they show what int8 changes."
                } else {
                    ""
                }
            );
            s += &super::int8::table(rows);
        }
        Err(e) => s += &format!("Not measured: {e}\n"),
    }
    s
}

/// The simulated and the real data (with the real data's licence and density tables).
fn data(a: &PipelineArgs, o: &Outcome) -> String {
    let mut s = String::new();
    s += "\n## Data\n\n";
    s += &format!(
        "- **Simulated**: `trainer synth` with seed {}: {} sequences of {} simulated HDL-64E scans (every 5th\n  labelled, as SemanticKITTI); sequences 00..{:02} train, {:02} validates ({} frames per validation pass).\n",
        a.seed,
        a.sequences,
        a.scans,
        a.sequences.saturating_sub(2),
        a.sequences - 1,
        a.val_frames
    );
    if let Some(r) = &o.real {
        s += &format!(
            "- **Real**: SemanticKITTI training sequences {} from `{}` (10 labelled scans each).\n\
             \x20 Training frames: every scan an anchor, its target aggregating all other scans of the sequence,\n\
             \x20 past and future (`trainer ssc-labels --stride 1 --past-scans 70`). Evaluation frames: scans 0 and 5,\n\
             \x20 future scans only, as SemanticKITTI built its files. Sequence 08 (validation) is never read.\n\
             \x20 **Licence**: KITTI is CC BY-NC-SA 3.0 and the SemanticKITTI labels CC BY-NC-SA 4.0; this model is a\n\
             \x20 derived work of them: non-commercial use only, share-alike.\n\n",
            r.data.sequences.join(", "),
            r.source_shown.display()
        );
        s += "Ground-truth density (share of the grid not `.invalid`; the official files aggregate 70 future scans,\n\
              ours only the few scans the set has):\n\n";
        s += &crate::data::real::density_table(&r.data.density);
        s += "\nSimulated against real training frames (`trainer synth-stats` of both):\n\n";
        s += &r.sim_vs_real;
    }
    s
}

/// How the pre-trained weights were made and, with real scans, the fine-tuning.
fn schedule(a: &PipelineArgs, o: &Outcome) -> String {
    let mut s = String::new();
    s += "\n## Schedule\n\n";
    match &o.pretrained {
        Some(p) => {
            let run = &o.pretrained_run;
            let field = |k: &str| {
                run.get(k)
                    .map(|v| v.to_string().trim_matches('"').to_string())
            };
            let made = match (field("data"), field("epochs")) {
                (Some(data), Some(epochs)) => format!(
                    ", made by `trainer train` on `{data}` ({epochs} epochs, lr {}{})",
                    field("lr").unwrap_or_default(),
                    field("init")
                        .filter(|i| i != "null")
                        .map(|i| format!(", starting from `{i}`"))
                        .unwrap_or_default()
                ),
                _ => String::new(),
            };
            s += &format!(
                "- Simulated pre-training: not run by this job; it started from `{}` (best epoch {}{made}).\n",
                p.display(),
                o.sim_best_epoch
            )
        }
        None => {
            let min: f64 = o
                .sim_records
                .iter()
                .map(|r| (r.train_seconds + r.val_seconds) / 60.0)
                .sum();
            s += &format!(
                "- Simulated pre-training: {} epochs, batch {}, random {2}x{2} x-y crops with flips, Adam lr 1e-3 x 0.98\n  per epoch, seed {3}; {4:.0} min. Best epoch by simulated validation 1:1 mIoU: {5}.\n",
                o.sim_records.last().map_or(0, |r| r.epoch),
                a.batch,
                a.crop,
                a.seed,
                min,
                o.sim_best_epoch
            );
        }
    }
    if let Some(r) = &o.real {
        s += &fine_tuning(a, r);
    }
    s
}

/// The real fine-tuning's schedule, shared by the folds and the shipped model.
fn fine_tuning(a: &PipelineArgs, r: &RealOutcome) -> String {
    let mut s = String::new();
    let f = &r.schedule;
    s += &format!(
        "- Real fine-tuning (each protocol fold and the shipped model alike; `{11}`): from the pre-trained weights,\n  {} epochs{10}, batch {}, {2}x{2} crops ({8}) with flips, each real frame {3}x per\n  epoch{4}, {9:?} class weights, Adam lr {5:.0e} x {6} per epoch (fresh optimizer), seed {7}. The shipped\n  model is the last epoch of the run on all real sequences.\n",
        f.epochs,
        f.batch,
        f.crop,
        f.repeat,
        f.mix
            .as_ref()
            .map(|m| format!(" plus {} random simulated frames", m.per_epoch))
            .unwrap_or_default(),
        f.lr,
        f.lr_decay,
        f.seed,
        match f.crop_focus {
            crate::data::augment::CropFocus::Labelled =>
                format!("the most labelled of {} random ones", f.crop_candidates),
            crate::data::augment::CropFocus::Rare => format!(
                "the best of {} random ones, labelled voxels weighted towards rare classes",
                f.crop_candidates
            ),
        },
        f.class_weights,
        if f.coarse_epochs > 0 {
            format!(
                " (the first {} train the 1:2-1:8 heads only, without the costly 1:1 branch)",
                f.coarse_epochs
            )
        } else {
            String::new()
        },
        recipe_flags(a),
    );
    if let Some(w) = f.head_window {
        s += &format!("  In full epochs the 1:1 head trains on a random {w}x{w} window of each crop (`--real-head-window`).\n");
    }
    if f.lovasz > 0.0 {
        s += &format!(
            "  Loss: each scale's weighted cross-entropy plus {} x its Lovász-softmax (`--real-lovasz`){}.\n",
            f.lovasz,
            match f.lovasz_classes {
                LovaszClasses::All => "",
                LovaszClasses::Semantic => " over the 19 semantic classes, empty left out",
            }
        );
    }
    if f.observed_loss {
        s += "  Observed-voxel loss (`--real-observed-loss`): where the scan hit a voxel, empty is left out of the loss.\n";
    }
    if !r.shipped_bias.is_empty() {
        s += "  Its heads then carry the logit adjustment chosen on the protocol's folds (see \"Logit adjustment\").\n";
    }
    if let Some(fc) = r.fusion.as_ref().filter(|f| !f.fusion().is_identity()) {
        s += &format!(
            "  Its 1:1 output adds the coarse heads' log-probabilities, {} (see \"Fusion\").\n",
            fc.fusion().describe()
        );
    }
    if f.sensor != Default::default() {
        s += &format!(
            "  Sensor augmentation: yaw drawn from +-{} degrees, pitch from +-{} degrees, every other beam dropped with probability {}, the input at 32, 16 or 8 layers (of the scan's 64) with probability {}{}.\n",
            f.sensor.yaw_deg,
            f.sensor.pitch_deg,
            f.sensor.beam_drop,
            f.sensor.layer_drop,
            match f.sensor.layer_drop_from {
                0 | 1 => String::new(),
                e => format!(" from epoch {e} on"),
            }
        );
    }
    s
}

/// The by-sequence protocol's tables, the logit adjustment and the fusion chosen on them, and the
/// pre-trained baseline (empty without real scans).
fn real_data(a: &PipelineArgs, o: &Outcome) -> String {
    let mut s = String::new();
    let Some(r) = &o.real else {
        return String::new();
    };
    s += "\n## Real data (by-sequence protocol)\n\n";
    match (&r.protocol, &r.baseline) {
        (Some(p), base) => {
            s += &format!(
                "Scored like `evaluate_completion.py` (the runtime's metrics) on held-out sequences. Each fold fine-tunes\n\
                 from the same pre-trained weights on the other sequences only; the shipped model saw all ten.\n\
                 Reproduce: `cargo run --release -p trainer -- pipeline --real ROOT {}{}` (the tables are\n\
                 `RUN/real/report.md` and `RUN/real/baseline/report.md`).\n\n### Fine-tuned\n\n",
                recipe_flags(a),
                o.pretrained
                    .as_ref()
                    .filter(|p| p.as_path() != std::path::Path::new(super::COMMITTED_PRETRAINED))
                    .map(|p| format!(" --pretrained {}", p.display()))
                    .unwrap_or_default()
            );
            s += &p.markdown();
            if let Some(adj) = &r.adjust {
                s += "\n### Logit adjustment\n\n\
                      Each head's class logits shifted by `-tau * ln max(q_c, floor)` (`q_c`: the class's\n\
                      share of the labelled voxels of the fold's training frames, centred; a class rarer\n\
                      than the floor gets the floor's boost) and its empty logit by the empty shift\n\
                      (negative completes more of the space the scan missed), see\n\
                      `trainer/src/train/logit_adjust/`. 1:s IoU / mIoU %, mean over folds, per setting;\n\
                      the nested figure scores each fold with the setting the other folds chose. The shipped\n\
                      heads carry the setting all folds chose, over the class shares of all ten sequences:\n\n";
                s += &adj.markdown();
            }
            if let Some(fc) = &r.fusion {
                s += "\n### Fusion of the coarse heads into 1:1\n\n\
                      The shipped 1:1 output is `l_1:1 + up(w_1:2 lp_1:2 + up(w_1:4 lp_1:4 + up(w_1:8 lp_1:8)))`:\n\
                      the coarse heads' log-probabilities (after their logit adjustment) added to the 1:1 logits\n\
                      of the fine voxels each coarse voxel covers (`trainer/src/model/fusion.rs`; the 1:1 graph\n\
                      runs the small heads too; a zero weight leaves its head out). The weights and the 1:1\n\
                      head's adjustment (chosen again on the fused scores; the shipped 1:1 head carries this one,\n\
                      not the table above's) are chosen\n\
                      after the adjustment, nested the same way: a fold is scored with the coarse heads' nested\n\
                      adjustment and the candidate the other folds chose under it.\n\n";
                s += &fc.markdown();
            }
            if let Some(b) = base {
                s += "\n### Before: the simulation-only pre-trained weights on the same frames\n\n";
                s += &b.markdown();
            }
        }
        (None, _) => s += "The protocol was not run (`--folds 0`).\n",
    }
    s
}

/// The simulated validation scores of the pre-trained, the fine-tuned and the shipped weights.
fn sim_validation(a: &PipelineArgs, o: &Outcome) -> String {
    let mut s = String::new();
    s += "\n## Simulated validation\n\n";
    let last_final = o.real.as_ref().and_then(|r| r.final_records.last());
    if let Some(val) = &o.sim_val {
        s += &format!(
            "Pre-trained weights (epoch {}), simulated sequence {:02}, {} full {} frames:\n\n{}",
            o.sim_best_epoch,
            a.sequences - 1,
            a.val_frames,
            a.grid,
            val_table(val)
        );
    }
    if let Some(f) = last_final {
        s += &format!(
            "\nReal fine-tuned weights, same frames:\n\n{}",
            val_table(&f.val)
        );
    }
    if let Some(v) = &o.shipped_sim_val {
        s += &format!(
            "\nShipped network (fine-tuned, logit-adjusted{}), same frames:\n\n{}",
            match o.real.as_ref().and_then(|r| r.fusion.as_ref()) {
                Some(f) if !f.fusion().is_identity() =>
                    format!(", 1:1 fused with {}", f.fusion().describe()),
                _ => String::new(),
            },
            val_table(v)
        );
    }
    s
}

/// Stage times, where the fewer-layer figures come from, and what the model is not.
fn closing(o: &Outcome) -> String {
    let mut s = String::new();
    s += &format!("\n## Time (this run, 2 cores unless said)\n\n{}", o.stages);
    s += "\n## Fewer LiDAR layers\n\n\
          Not measured by the job: `MODELS=DIR bash scripts/beams_study.sh` scores these graphs on the\n\
          real scans cut to 32, 16 and 8 layers (every 2nd, 4th and 8th ring, as the LMSCNet paper's\n\
          ablation cut KITTI's 64), ground truth unchanged, and prints the table.\n";
    s += "\n## What it is not\n\n";
    s += match &o.real {
        Some(_) => "Trained on 100 real scans from ten places, not on SemanticKITTI's ~3,800 labelled training\n\
                    frames: expect worse results than the paper's model (54.2 / 16.8 IoU / mIoU on the official\n\
                    validation split) and little skill on rare classes. Its real-data figures come from partial\n\
                    ground truth (few scans per frame) and 20 frames; see the protocol table for the spread.\n",
        None => "Not a SemanticKITTI model: the simulated world has simple shapes, no clutter and its own class\n\
                 statistics. For real use, train on SemanticKITTI (`trainer train --data ROOT`) or convert the published\n\
                 reference weights with `scripts/convert_reference_checkpoint.py`, then `trainer export`.\n",
    };
    s
}

/// The fine-tuning schedule as flags of `trainer pipeline`: the recipe, and any part of it overridden.
fn recipe_flags(a: &PipelineArgs) -> String {
    use clap::ValueEnum;
    let name = a
        .recipe
        .to_possible_value()
        .map_or_else(|| format!("{:?}", a.recipe), |v| v.get_name().to_string());
    let mut s = format!("--recipe {name}");
    let ((e, c, d), (re, rc, rd)) = (a.real_schedule(), a.recipe.schedule());
    if e != re {
        s += &format!(" --real-epochs {e}");
    }
    if c != rc {
        s += &format!(" --real-coarse-epochs {c}");
    }
    if d != rd {
        s += &format!(" --real-lr-decay {d}");
    }
    s
}
