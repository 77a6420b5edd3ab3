//! Training on a tiny grid: one step lowers the loss, a short run overfits, runs resume, bad data fails
//! cleanly without leaving a run directory behind.

mod common;

use common::{options, write_dataset, DIMS};
use lmsc_runtime::metrics::Confusion;
use lmsc_trainer::data::dataset::Dataset;
use lmsc_trainer::model::{ModelConfig, Net, Variant};
use lmsc_trainer::train::evaluate::{batch_tensors, trained_scales};
use lmsc_trainer::train::fit;
use lmsc_trainer::train::loss::{class_weight_tensor, total_loss, Lovasz};
use lmsc_trainer::train::optim::Adam;
use tch::Device;

/// A seeded tiny network and both frames of the tiny dataset as one batch, with the loss weights.
struct FixedBatch {
    net: Net,
    scales: Vec<lmsc_runtime::grid::Scale>,
    x: tch::Tensor,
    t: Vec<tch::Tensor>,
    w: tch::Tensor,
}

/// The tiny multiscale network as `fit::train` creates it with seed 0 (it seeds libtorch first).
fn seeded_net() -> Net {
    tch::manual_seed(0);
    Net::new(
        ModelConfig {
            grid: DIMS,
            num_classes: 20,
            variant: Variant::Multiscale,
        },
        Device::Cpu,
    )
    .unwrap()
}

fn fixed_batch() -> FixedBatch {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path(), &["00"], 2);
    let ds = Dataset::open(tmp.path(), &["00".into()], DIMS, "v1.1".parse().unwrap()).unwrap();
    let batch = vec![ds.load(0).unwrap(), ds.load(1).unwrap()];
    let net = seeded_net();
    let scales = trained_scales(Variant::Multiscale);
    let (x, t) = batch_tensors(&batch, &scales, Device::Cpu).unwrap();
    let w = class_weight_tensor(20, Device::Cpu).unwrap();
    FixedBatch {
        net,
        scales,
        x,
        t,
        w,
    }
}

#[test]
fn one_adam_step_lowers_the_loss_on_a_fixed_batch() {
    let FixedBatch {
        net,
        scales,
        x,
        t,
        w,
    } = fixed_batch();
    let mut adam = Adam::new(net.trainable_named(), 1e-3);
    let loss = |net: &Net| {
        total_loss(
            &net.forward(&x, &scales, true).unwrap(),
            &t,
            &w,
            Lovasz::OFF,
        )
        .unwrap()
    };
    let (l0, _) = loss(&net);
    adam.zero_grad();
    l0.backward();
    adam.step();
    let (l1, _) = loss(&net);
    assert!(l1.double_value(&[]) < l0.double_value(&[]), "{l1} !< {l0}");
}

#[test]
fn adam_overfits_two_tiny_samples_to_train_miou_above_0_9() {
    let FixedBatch {
        net,
        scales,
        x,
        t,
        w,
    } = fixed_batch();
    let lr = std::env::var("OVERFIT_LR")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1e-2);
    let steps: usize = std::env::var("OVERFIT_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let mut adam = Adam::new(net.trainable_named(), lr);
    let mut miou = 0.0;
    for step in 1..=steps {
        let outs = net.forward(&x, &scales, true).unwrap();
        let (loss, _) = total_loss(&outs, &t, &w, Lovasz::OFF).unwrap();
        adam.zero_grad();
        loss.backward();
        adam.step();
        if step % 25 == 0 {
            let pred = Vec::<u8>::try_from(
                outs[0]
                    .argmax(1, false)
                    .to_kind(tch::Kind::Uint8)
                    .flatten(0, -1),
            )
            .unwrap();
            let gt = Vec::<u8>::try_from(t[0].to_kind(tch::Kind::Uint8).flatten(0, -1)).unwrap();
            let mut c = Confusion::new();
            c.add(&pred, &gt, None).unwrap();
            miou = c.report().miou;
            eprintln!(
                "step {step}: loss {:.4} train IoU {:.3} mIoU {miou:.3}",
                loss.double_value(&[]),
                c.report().iou_completion
            );
            if miou >= 0.9 {
                break;
            }
        }
    }
    assert!(miou >= 0.9, "train mIoU after {steps} steps: {miou:.3}");
}

#[test]
fn a_short_run_writes_a_complete_run_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, run) = (tmp.path().join("data"), tmp.path().join("run"));
    write_dataset(&data, &["00"], 2);
    let s = fit::train(options(&data, &run, 2), false).unwrap();
    assert_eq!(s.records.len(), 2);
    for f in [
        "options.json",
        "metrics.jsonl",
        "curve.png",
        "checkpoints/last.safetensors",
        "checkpoints/best.json",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
    let png = std::fs::read(run.join("curve.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn resume_continues_after_the_last_completed_epoch() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, run) = (tmp.path().join("data"), tmp.path().join("run"));
    write_dataset(&data, &["00"], 2);
    let straight = fit::train(options(&data, &tmp.path().join("straight"), 3), false).unwrap();
    fit::train(options(&data, &run, 2), false).unwrap();
    let resumed = fit::train(options(&data, &run, 3), true).unwrap();
    assert_eq!(
        resumed.records.iter().map(|r| r.epoch).collect::<Vec<_>>(),
        vec![1, 2, 3]
    );
    // Same seed, same data order, optimizer state restored: the resumed run matches the straight one.
    let (a, b) = (
        straight.records[2].train_loss,
        resumed.records[2].train_loss,
    );
    assert!(
        (a - b).abs() < 1e-4 * a.abs().max(1.0),
        "straight {a} vs resumed {b}"
    );
    let err = fit::train(options(&data, &run, 3), false).unwrap_err();
    assert!(format!("{err:#}").contains("--resume"), "{err:#}");
}

/// A run stopped before its first checkpoint (only `options.json` left, as `train::parallel` also
/// leaves it before the child starts) resumes from its initial weights, like the fresh run.
#[test]
fn a_resume_before_the_first_checkpoint_starts_from_the_initial_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let pre = fit::train(options(&data, &tmp.path().join("pre"), 2), false).unwrap();
    let mut o = options(&data, &tmp.path().join("fresh"), 1);
    o.init = Some(pre.last.clone());
    let fresh = fit::train(o.clone(), false).unwrap();
    let run = tmp.path().join("resumed");
    std::fs::create_dir_all(&run).unwrap();
    o.out = run.clone();
    std::fs::write(run.join("options.json"), serde_json::to_vec(&o).unwrap()).unwrap();
    let resumed = fit::train(o, true).unwrap();
    let (a, b) = (fresh.records[0].train_loss, resumed.records[0].train_loss);
    assert!(
        (a - b).abs() < 1e-5 * a.abs().max(1.0),
        "fresh {a} vs resumed {b}"
    );
}

#[test]
fn bad_datasets_fail_with_the_file_named_and_no_run_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    // No sequences/ at all.
    let err = fit::train(options(tmp.path(), &run, 1), false).unwrap_err();
    assert!(format!("{err:#}").contains("sequences"), "{err:#}");
    assert!(!run.exists());
    // A frame without its .label.
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let voxels = data.join("sequences/00/voxels");
    std::fs::remove_file(voxels.join("000005.label")).unwrap();
    let err = format!(
        "{:#}",
        fit::train(options(&data, &run, 1), false).unwrap_err()
    );
    assert!(err.contains("000005.label"), "{err}");
    assert!(!run.exists());
    // A label file of the wrong size.
    write_dataset(&data, &["00"], 2);
    std::fs::write(voxels.join("000000.label"), [0u8; 100]).unwrap();
    let err = format!(
        "{:#}",
        fit::train(options(&data, &run, 1), false).unwrap_err()
    );
    assert!(err.contains("000000.label"), "{err}");
    assert!(
        !run.exists(),
        "nothing may be written for a dataset that fails to load"
    );
}

/// A coarse epoch never touches the parameters only 1:1 uses (it does not compute that branch) and
/// still trains the trunk the coarse heads share; only the last coarse epoch validates, and the epoch
/// after them trains everything.
#[test]
fn coarse_epochs_train_the_trunk_and_leave_the_1_1_branch_alone() {
    use lmsc_runtime::grid::Scale;
    use lmsc_trainer::train::checkpoint;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let cfg = ModelConfig {
        grid: DIMS,
        num_classes: 20,
        variant: Variant::Multiscale,
    };
    // fit::train seeds libtorch with opts.seed before creating the network: the same initial weights.
    tch::manual_seed(0);
    let init = Net::new(cfg, Device::Cpu).unwrap();
    let coarse: Vec<Scale> = Scale::ALL
        .into_iter()
        .filter(|&s| s != Scale::S1_1)
        .collect();
    let shared: std::collections::HashSet<String> = init
        .graph
        .params(&coarse)
        .unwrap()
        .into_iter()
        .map(|p| p.name)
        .collect();
    let only_1_1: Vec<String> = init
        .graph
        .params(&Scale::ALL)
        .unwrap()
        .into_iter()
        .filter(|p| p.trainable && !shared.contains(&p.name))
        .map(|p| p.name)
        .collect();
    assert!(only_1_1.iter().any(|n| n.starts_with("seg_head_1_1")));
    let moved = |net: &Net, name: &str| {
        let (a, b) = (net.param(name).unwrap(), init.param(name).unwrap());
        (a - b).abs().max().double_value(&[]) > 0.0
    };

    let mut o = options(&data, &tmp.path().join("run"), 2);
    o.coarse_epochs = 2;
    let s = fit::train(o.clone(), false).unwrap();
    assert!(s.records.iter().all(|r| r.train_scale == "1_2"));
    // Only the last coarse epoch validates.
    assert!(s.records[0].val.is_empty() && !s.records[1].val.is_empty());
    let (net, _) = checkpoint::load(&s.last, Device::Cpu).unwrap();
    for n in &only_1_1 {
        assert!(!moved(&net, n), "{n} changed in a coarse epoch");
    }
    assert!(
        moved(&net, "Encoder_block1.0.weight"),
        "the trunk did not train"
    );

    o.epochs = 3;
    let s = fit::train(o, true).unwrap();
    assert_eq!(s.records[2].train_scale, "1_1");
    let (net, _) = checkpoint::load(&s.last, Device::Cpu).unwrap();
    assert!(
        only_1_1.iter().all(|n| moved(&net, n)),
        "a full epoch left 1:1 parameters untrained"
    );
}

/// `val_every` validates every Nth epoch and always the last (the job's final run validates once).
#[test]
fn val_every_validates_every_nth_epoch_and_the_last() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let mut o = options(&data, &tmp.path().join("run"), 3);
    o.val_every = 2;
    let s = fit::train(o.clone(), false).unwrap();
    let validated: Vec<bool> = s.records.iter().map(|r| !r.val.is_empty()).collect();
    assert_eq!(validated, [false, true, true]);
    o.val_every = 0;
    o.out = tmp.path().join("zero");
    let e = fit::train(o, false).unwrap_err();
    assert!(format!("{e:#}").contains("--val-every 0"), "{e:#}");
}

/// Rare crop focus and pitch reach the loader: with everything else equal, the run trains on other
/// crops (other weights) than the labelled-count run, and its options record both.
#[test]
fn rare_crop_focus_and_pitch_change_what_a_run_trains_on() {
    use lmsc_trainer::data::augment::CropFocus;
    use lmsc_trainer::train::loss::ClassWeighting;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let run = |name: &str, focus: CropFocus, pitch: f32| {
        let out = tmp.path().join(name);
        let mut o = options(&data, &out, 2);
        o.crop = Some(16);
        o.crop_candidates = 4;
        o.crop_focus = focus;
        o.class_weights = ClassWeighting::Enet;
        o.sensor.pitch_deg = pitch;
        o.max_val = Some(0);
        fit::train(o, false).unwrap();
        let options = std::fs::read_to_string(out.join("options.json")).unwrap();
        let weights = std::fs::read(out.join("checkpoints/last.safetensors")).unwrap();
        (options, weights)
    };
    let (_, labelled) = run("labelled", CropFocus::Labelled, 0.0);
    let (_, again) = run("again", CropFocus::Labelled, 0.0);
    assert!(again == labelled, "a seeded run repeats bit for bit");
    let (opts, rare) = run("rare", CropFocus::Rare, 0.0);
    assert!(opts.contains("\"crop_focus\": \"rare\""), "{opts}");
    assert_ne!(rare, labelled, "rare focus chose the same crops");
    let (opts, pitched) = run("pitched", CropFocus::Labelled, 5.0);
    assert!(opts.contains("\"pitch_deg\": 5.0"), "{opts}");
    assert_ne!(pitched, labelled, "the pitch changed nothing");
}

/// A head window trains the 1:1 head on part of each sample (its logits and targets cut alike, or
/// the loss would fail on the shapes); one wider than the sample is refused before a run
/// directory exists.
#[test]
fn a_head_window_trains_the_1_1_head_and_a_wider_one_is_refused() {
    use lmsc_trainer::train::checkpoint;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let run = tmp.path().join("run");
    let mut o = options(&data, &run, 1);
    o.head_window = Some(DIMS.x.min(DIMS.y) + 8);
    let err = fit::train(o.clone(), false).unwrap_err();
    assert!(format!("{err:#}").contains("--head-window"), "{err:#}");
    assert!(!run.exists(), "a refused run left {}", run.display());

    let init = seeded_net();
    o.head_window = Some(8);
    let s = fit::train(o, false).unwrap();
    assert_eq!(s.records[0].train_scale, "1_1");
    let (net, _) = checkpoint::load(&s.last, Device::Cpu).unwrap();
    let name = "seg_head_1_1.conv_classes.weight";
    let moved = (net.param(name).unwrap() - init.param(name).unwrap())
        .abs()
        .max()
        .double_value(&[]);
    assert!(moved > 0.0, "the windowed 1:1 head did not train");
    let opts: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("options.json")).unwrap()).unwrap();
    assert_eq!(opts["head_window"], 8);
}
