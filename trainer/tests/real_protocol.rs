//! The real-data protocol's scoring path: predictions written by the trainer's evaluation score exactly
//! the same in `lmsc-runtime eval` (the `evaluate_completion.py` procedure) as in the trainer's report.

mod common;

use common::{write_dataset, DIMS};
use lmsc_runtime::eval::{evaluate, EvalOptions};
use lmsc_runtime::formats::voxel::Release;
use lmsc_runtime::grid::Scale;
use lmsc_trainer::data::dataset::Dataset;
use lmsc_trainer::model::{ModelConfig, Net, Variant};
use lmsc_trainer::train::evaluate;
use tch::Device;

#[test]
fn written_predictions_score_the_same_in_lmsc_runtime_eval() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("data");
    write_dataset(&root, &["03", "07"], 2);
    let seqs = vec!["03".to_string(), "07".to_string()];
    tch::manual_seed(3);
    let net = Net::new(
        ModelConfig {
            grid: DIMS,
            num_classes: 20,
            variant: Variant::Multiscale,
        },
        Device::Cpu,
    )
    .unwrap();
    let ds = Dataset::open(&root, &seqs, DIMS, Release::V1_1).unwrap();
    let pred = tmp.path().join("pred");
    let ours = evaluate::evaluate_into(&net, &ds, None, 1, false, Some(&pred), false).unwrap();
    let theirs = evaluate(&EvalOptions {
        dataset: root.clone(),
        predictions: pred.clone(),
        sequences: seqs,
        scale: Scale::S1_1,
        release: Release::V1_1,
        dims: DIMS,
        shard: Default::default(),
    })
    .unwrap();
    assert_eq!(theirs.frames, 4);
    let (scale, _, report) = &ours.per_scale[0];
    assert_eq!(*scale, Scale::S1_1);
    assert_eq!(&theirs.confusion, &ours.confusions[0]);
    assert_eq!(&theirs.report, report);
    // Not a trivial agreement: the random network predicts several classes over valid voxels.
    let predicted = (0..20)
        .filter(|&c| theirs.confusion.conf[c].iter().sum::<u64>() > 0)
        .count();
    assert!(predicted >= 2, "only {predicted} predicted class(es)");
}
