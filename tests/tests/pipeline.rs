//! The default job end to end on a tiny grid: simulated data -> train -> export -> runtime prediction,
//! then a rerun that reuses every completed stage and installs the graphs, and a run from weights made
//! elsewhere (`--pretrained`).

use lmsc_trainer::pipeline::{run_pipeline, PipelineArgs};

#[test]
fn the_default_pipeline_runs_end_to_end_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let mut a = PipelineArgs {
        data: tmp.path().join("data/synth"),
        run: tmp.path().join("runs/default"),
        models: tmp.path().join("models"),
        grid: "64x64x16".parse().unwrap(),
        sequences: 2,
        scans: 10,
        epochs: 1,
        crop: 32,
        val_frames: 1,
        ..PipelineArgs::default()
    };
    // Without --install the graphs stay in the run directory and `models` is not touched.
    run_pipeline(&a).unwrap();
    assert!(a.run.join("models/lmsc_1_1.onnx").is_file());
    assert!(
        !a.models.exists(),
        "a run without --install wrote {}",
        a.models.display()
    );
    a.install = true;
    // Rerun: data and training are reused (the log keeps one epoch), export and prediction redone.
    let log = std::fs::read_to_string(a.run.join("metrics.jsonl")).unwrap();
    run_pipeline(&a).unwrap();
    assert_eq!(
        std::fs::read_to_string(a.run.join("metrics.jsonl")).unwrap(),
        log
    );
    for f in [
        "lmsc_1_1.onnx",
        "lmsc_1_2.onnx",
        "lmsc_1_4.onnx",
        "lmsc_1_8.onnx",
        "manifest.json",
        "MODEL_CARD.md",
        "checkpoint.safetensors",
    ] {
        assert!(a.models.join(f).is_file(), "missing models/{f}");
    }
    let pred = a.run.join("prediction/sequences/01/predictions");
    assert!(pred.join("000000.label").is_file() && pred.join("000000.png").is_file());
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.models.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["checkpoint"], "checkpoint.safetensors");
    let card = std::fs::read_to_string(a.models.join("MODEL_CARD.md")).unwrap();
    assert!(card.contains("not trained on real SemanticKITTI"));
    assert!(
        card.contains("| all |"),
        "the card has no stage times:\n{card}"
    );

    // From the first run's weights: no pre-training here, and the card scores them on this run's
    // simulated validation frames, which must give what the run that made them logged.
    let best = a.run.join("checkpoints/best.safetensors");
    let b = PipelineArgs {
        run: tmp.path().join("runs/from_pretrained"),
        models: tmp.path().join("models_b"),
        pretrained: Some(best.clone()),
        install: false,
        ..a.clone()
    };
    run_pipeline(&b).unwrap();
    assert!(
        !b.run.join("metrics.jsonl").exists(),
        "--pretrained still pre-trained"
    );
    let card_b = std::fs::read_to_string(b.run.join("models/MODEL_CARD.md")).unwrap();
    assert!(
        card_b.contains(&format!(
            "not run by this job; it started from `{}`",
            best.display()
        )) && card_b.contains(&format!(
            "made by `trainer train` on `{}`",
            a.data.display()
        )),
        "the card does not say where the pre-trained weights came from:\n{card_b}"
    );
    let sim_val = |c: &str| {
        let start = c
            .find("## Simulated validation")
            .expect("no simulated validation section");
        let end = start + c[start..].find("## Time").expect("no time section");
        c[start..end].to_string()
    };
    assert!(sim_val(&card_b).contains("| 1_1 |"), "{card_b}");
    assert_eq!(sim_val(&card_b), sim_val(&card));
}

/// A head window wider than the fine-tuning crop is refused before any work.
#[test]
fn a_head_window_wider_than_the_crop_is_refused_up_front() {
    let tmp = tempfile::tempdir().unwrap();
    let a = PipelineArgs {
        data: tmp.path().join("data/synth"),
        run: tmp.path().join("runs/default"),
        models: tmp.path().join("models"),
        real_head_window: PipelineArgs::default().real_crop + 8,
        ..PipelineArgs::default()
    };
    let err = format!("{:#}", run_pipeline(&a).unwrap_err());
    assert!(err.contains("--real-head-window"), "{err}");
    assert!(
        !a.run.exists() && !a.data.exists(),
        "work started before the check"
    );
}

/// A fine-tuning schedule whose coarse epochs leave none for the 1:1 head is refused before any work.
#[test]
fn coarse_epochs_past_the_schedule_are_refused_up_front() {
    let tmp = tempfile::tempdir().unwrap();
    let a = PipelineArgs {
        data: tmp.path().join("data/synth"),
        run: tmp.path().join("runs/default"),
        models: tmp.path().join("models"),
        real_epochs: Some(16),
        ..PipelineArgs::default()
    };
    assert_eq!(a.real_schedule().1, 20, "the default this test is about");
    let err = format!("{:#}", run_pipeline(&a).unwrap_err());
    assert!(err.contains("--real-coarse-epochs 20"), "{err}");
    assert!(
        !a.run.exists() && !a.data.exists(),
        "work started before the check"
    );
}
