//! Runs trained side by side as child `trainer train` processes (`train::parallel`): each matches the
//! same run trained in this process, finished runs are not trained again, and a failing run stops the
//! others and names its log.

mod common;

use common::write_dataset;
use lmsc_trainer::train::fit;
use lmsc_trainer::train::options::TrainOptions;
use lmsc_trainer::train::parallel::{child_log, train_all, Workers};
use lmsc_trainer::train::run_log::read_log;
use std::path::{Path, PathBuf};

/// A short run on one thread with flips and a coarse epoch, so the children exercise the loader's
/// randomness and both epoch kinds.
fn options(data: &Path, out: &Path, seed: u64) -> TrainOptions {
    TrainOptions {
        seed,
        threads: Some(1),
        workers: 1,
        flips: true,
        coarse_epochs: 1,
        ..common::options(data, out, 2)
    }
}

fn workers(jobs: usize) -> Workers {
    Workers {
        exe: PathBuf::from(env!("CARGO_BIN_EXE_trainer")),
        jobs,
        threads: 1,
    }
}

fn losses(run: &Path) -> Vec<f64> {
    read_log(&run.join("metrics.jsonl"))
        .unwrap()
        .iter()
        .map(|r| r.train_loss)
        .collect()
}

#[test]
fn runs_side_by_side_match_the_same_runs_in_process_and_are_not_trained_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let runs: Vec<TrainOptions> = (0..3)
        .map(|s| options(&data, &tmp.path().join(format!("side_{s}")), s))
        .collect();
    let lasts = train_all(&runs, Some(&workers(2))).unwrap();
    for (o, last) in runs.iter().zip(&lasts) {
        assert!(last.is_file(), "{} has no last checkpoint", o.out.display());
        assert!(child_log(&o.out).is_file());
        let alone = tmp.path().join(format!("alone_{}", o.seed));
        fit::train(options(&data, &alone, o.seed), false).unwrap();
        let (a, b) = (losses(&o.out), losses(&alone));
        assert_eq!(a.len(), 2, "{}: epochs logged", o.out.display());
        for (x, y) in a.iter().zip(&b) {
            assert!(
                (x - y).abs() <= 1e-5 * y.abs().max(1.0),
                "seed {}: side by side {a:?} against alone {b:?}",
                o.seed
            );
        }
    }
    // The seeds differ, so the runs do too: the children did not all train one run.
    assert_ne!(losses(&runs[0].out), losses(&runs[1].out));
    // Finished: nothing is trained again (a child would rewrite train.log).
    let before: Vec<_> = runs
        .iter()
        .map(|o| {
            std::fs::metadata(child_log(&o.out))
                .unwrap()
                .modified()
                .unwrap()
        })
        .collect();
    assert_eq!(train_all(&runs, Some(&workers(2))).unwrap(), lasts);
    for (o, t) in runs.iter().zip(before) {
        assert_eq!(
            std::fs::metadata(child_log(&o.out))
                .unwrap()
                .modified()
                .unwrap(),
            t
        );
    }
}

/// Only the `trainer` binary trains runs side by side: a test harness re-entered as a child would
/// run its tests, not `train`.
#[test]
fn a_process_that_is_not_the_trainer_trains_in_process() {
    let why = Workers::detect(2, 3).unwrap_err();
    assert!(
        why.contains("not the trainer binary") || why.contains("CUDA"),
        "{why}"
    );
}

#[test]
fn a_failing_run_stops_the_job_and_names_its_log() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let good = options(&data, &tmp.path().join("good"), 0);
    let mut bad = options(&data, &tmp.path().join("bad"), 1);
    bad.train_sequences = vec!["07".into()]; // not in the dataset
    let err = format!(
        "{:#}",
        train_all(&[good, bad.clone()], Some(&workers(2))).unwrap_err()
    );
    assert!(
        err.contains(&child_log(&bad.out).display().to_string()) && err.contains("07"),
        "{err}"
    );
}
