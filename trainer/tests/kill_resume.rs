//! `trainer train` killed with SIGKILL (during the first epoch, at seeded random moments, and the moment a
//! log or checkpoint write is under way), then resumed, again and again. After every kill every file in
//! the run directory must read back (log lines are epoch records 1..=n, checkpoints load), and the resume
//! must continue after the checkpoint's epoch; the finished run must log each epoch exactly once and match
//! an uninterrupted run.

mod common;

use common::{write_dataset, DIMS};
use lmsc_trainer::train::checkpoint;
use lmsc_trainer::train::options::TrainOptions;
use lmsc_trainer::train::run_log::EpochRecord;
use std::fs::{self, File};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tch::Device;

const EPOCHS: usize = 6;
/// Kills of resumed runs, after the one of the first run.
const RESUME_KILLS: usize = 4;

fn train(data: &Path, run: &Path, resume: bool, log: &Path) -> Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_trainer"));
    c.arg("train")
        .arg("--data")
        .arg(data)
        .arg(if resume { "--resume" } else { "--out" })
        .arg(run)
        .arg("--grid")
        .arg(DIMS.to_string())
        .args(["--epochs", &EPOCHS.to_string()])
        .args(["--batch", "2", "--lr", "5e-3", "--seed", "3", "--no-flips"])
        .args(["--train-sequences", "00", "--val-sequences", "00"])
        .args(["--device", "cpu", "--threads", "1", "--workers", "1"])
        .stdout(Stdio::null())
        .stderr(File::create(log).unwrap());
    c.spawn().unwrap()
}

fn log_lines(run: &Path) -> usize {
    fs::read_to_string(run.join("metrics.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

/// What a run directory holds after a kill, every file checked.
struct RunState {
    /// Epochs in metrics.jsonl (1..=n, checked).
    logged: usize,
    /// `train.epoch` of checkpoints/last.safetensors, if there is one.
    checkpoint: Option<usize>,
    temporaries: Vec<PathBuf>,
}

fn check_run_dir(run: &Path, when: &str) -> RunState {
    let options: TrainOptions =
        serde_json::from_slice(&fs::read(run.join("options.json")).unwrap()).unwrap();
    assert_eq!(options.epochs, EPOCHS, "{when}");
    let log = fs::read_to_string(run.join("metrics.jsonl")).unwrap_or_default();
    let epochs: Vec<usize> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<EpochRecord>(l)
                .unwrap_or_else(|e| panic!("{when}: metrics.jsonl line {l:?}: {e}"))
                .epoch
        })
        .collect();
    assert_eq!(
        epochs,
        (1..=epochs.len()).collect::<Vec<_>>(),
        "{when}: logged epochs"
    );
    let mut checkpoint_epoch = None;
    for name in ["last", "best"] {
        let weights = run.join("checkpoints").join(format!("{name}.safetensors"));
        if !weights.exists() {
            continue;
        }
        let tensors = checkpoint::read_tensors(&weights)
            .unwrap_or_else(|e| panic!("{when}: {name}.safetensors: {e:#}"));
        let (net, meta) = checkpoint::load(&weights, Device::Cpu)
            .unwrap_or_else(|e| panic!("{when}: {name} checkpoint: {e:#}"));
        assert_eq!(net.config.grid, DIMS, "{when}");
        if name == "last" {
            let epoch = tensors["train.epoch"].int64_value(&[0]) as usize;
            // The log is written before the checkpoint, so it is never behind it.
            assert!(
                epoch <= epochs.len(),
                "{when}: checkpoint epoch {epoch} beyond the log"
            );
            // The weights are renamed into place before their JSON, so a kill between the two leaves
            // the JSON one epoch behind; the resume reads the epoch from the weights file.
            assert!(
                meta.epoch == epoch || meta.epoch + 1 == epoch,
                "{when}: last.json epoch {} for weights of epoch {epoch}",
                meta.epoch
            );
            checkpoint_epoch = Some(epoch);
        }
    }
    let mut temporaries = vec![];
    for dir in [run.to_path_buf(), run.join("checkpoints")] {
        for e in fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            let known = [
                "options.json",
                "metrics.jsonl",
                "curve.png",
                "checkpoints",
                "last.safetensors",
                "last.json",
                "best.safetensors",
                "best.json",
            ];
            if known.contains(&name.as_str()) {
                continue;
            }
            // A killed write's temporary file: never a name a reader looks for.
            assert!(
                name.ends_with(".tmp") || (name.starts_with('.') && name.contains(".tmp.")),
                "{when}: unexpected file {}",
                p.display()
            );
            temporaries.push(p);
        }
    }
    if run.join("curve.png").exists() {
        let png = fs::read(run.join("curve.png")).unwrap();
        png::Decoder::new(std::io::Cursor::new(png))
            .read_info()
            .unwrap_or_else(|e| panic!("{when}: curve.png: {e}"));
    }
    RunState {
        logged: epochs.len(),
        checkpoint: checkpoint_epoch,
        temporaries,
    }
}

/// Waits until `run` logs more than `lines` epochs or `child` exits; returns how long that took.
fn wait_for_epoch(child: &mut Child, run: &Path, lines: usize) -> Option<Duration> {
    let t = Instant::now();
    while log_lines(run) <= lines {
        if child.try_wait().unwrap().is_some() {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Some(t.elapsed())
}

/// Waits until `run/options.json` exists (the run has checked its data and created its directory).
fn wait_for_options(child: &mut Child, run: &Path) -> Duration {
    let t = Instant::now();
    while !run.join("options.json").exists() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run exited before starting"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    t.elapsed()
}

/// Polls (1 ms) until a temporary file appears in the run directory; false if the run exits first.
fn wait_for_temporary(child: &mut Child, run: &Path) -> bool {
    loop {
        for dir in [run.to_path_buf(), run.join("checkpoints")] {
            let Ok(entries) = fs::read_dir(&dir) else {
                continue;
            };
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.ends_with(".tmp") || name.contains(".tmp.") {
                    return true;
                }
            }
        }
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn kill(mut child: Child) -> bool {
    let _ = child.kill();
    child.wait().unwrap().signal() == Some(9)
}

#[test]
fn killed_training_resumes_after_its_last_completed_epoch() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, &["00"], 2);
    let logs = tmp.path().join("logs");
    fs::create_dir_all(&logs).unwrap();

    // Uninterrupted reference run, which also sizes the delays.
    let straight = tmp.path().join("straight");
    let started = Instant::now();
    let mut child = train(&data, &straight, false, &logs.join("straight.txt"));
    let until_options = wait_for_options(&mut child, &straight);
    let first_epoch =
        until_options + wait_for_epoch(&mut child, &straight, 0).expect("the first epoch");
    assert!(child.wait().unwrap().success());
    let per_epoch = (started.elapsed() - first_epoch) / (EPOCHS as u32 - 1);

    let mut rng = 0x9E37_79B9_7F4A_7C15u64;
    let mut fraction = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng % 1000) as f64 / 1000.0
    };
    let run = tmp.path().join("run");
    let mut faults = Vec::new();
    // A kill during the first epoch (the run directory exists), before any checkpoint exists.
    let mut child = train(&data, &run, false, &logs.join("0.txt"));
    wait_for_options(&mut child, &run);
    std::thread::sleep((first_epoch - until_options).mul_f64(0.5));
    assert_eq!(
        log_lines(&run),
        0,
        "the first epoch ended sooner than it did before"
    );
    assert!(kill(child), "the first run was not running any more");
    let state = check_run_dir(&run, "kill 0 (first epoch)");
    faults.push(format!(
        "kill 0 during epoch 1: checkpoint {:?}",
        state.checkpoint
    ));
    let mut temporaries: std::collections::BTreeSet<PathBuf> =
        state.temporaries.into_iter().collect();

    for k in 1..=RESUME_KILLS {
        let log = logs.join(format!("{k}.txt"));
        let before = check_run_dir(&run, &format!("before resume {k}"));
        let mut child = train(&data, &run, true, &log);
        // Let it finish one more epoch, then kill it: on odd kills somewhere in the next epoch, on even
        // ones the moment a temporary file shows that a log or checkpoint write is under way.
        let landed = wait_for_epoch(&mut child, &run, before.logged).is_some();
        let targeted = k % 2 == 0;
        let mid_write = if targeted {
            wait_for_temporary(&mut child, &run)
        } else {
            std::thread::sleep(per_epoch.mul_f64(fraction()));
            false
        };
        let killed = kill(child);
        let when = format!("kill {k}");
        let state = check_run_dir(&run, &when);
        let resumed_from = before.checkpoint.unwrap_or(0);
        let stderr = fs::read_to_string(&log).unwrap();
        assert!(
            stderr.contains(&format!("after epoch {resumed_from}")),
            "{when}: the resume did not continue after epoch {resumed_from}: {stderr}"
        );
        assert!(landed && state.logged > resumed_from, "{when}: no progress");
        // At most one epoch lost: the log may be one epoch ahead of the checkpoint (a kill between the
        // two writes), never more, so the next resume redoes at most that one.
        let kept = state.checkpoint.unwrap_or(0);
        assert!(
            kept + 1 >= state.logged,
            "{when}: {} epochs logged but the checkpoint holds {kept}: more than one epoch lost",
            state.logged
        );
        faults.push(format!(
            "kill {k} {}: resumed after epoch {resumed_from}, left {} logged epochs, checkpoint {:?}",
            match (killed, mid_write) {
                (false, _) => "after the run ended",
                (true, true) => "mid-run, during a file write",
                (true, false) => "mid-run",
            },
            state.logged,
            state.checkpoint
        ));
        temporaries.extend(state.temporaries);
        if state.checkpoint == Some(EPOCHS) {
            break;
        }
    }
    // Finish it. A run already complete says so and changes nothing.
    let before = check_run_dir(&run, "before the last resume");
    let status = train(&data, &run, true, &logs.join("last.txt"))
        .wait()
        .unwrap();
    let state = check_run_dir(&run, "finished");
    if before.checkpoint == Some(EPOCHS) {
        assert!(!status.success());
        let msg = fs::read_to_string(logs.join("last.txt")).unwrap();
        assert!(msg.contains("nothing to do"), "{msg}");
    } else {
        assert!(status.success());
    }
    assert_eq!(state.logged, EPOCHS);
    assert_eq!(state.checkpoint, Some(EPOCHS));
    for f in &temporaries {
        eprintln!("temporary file left by a kill: {}", f.display());
    }
    for f in &faults {
        eprintln!("{f}");
    }

    // Same seed and data order, optimizer state restored at each resume: the same losses as the
    // uninterrupted run.
    let read = |dir: &Path| -> Vec<EpochRecord> {
        fs::read_to_string(dir.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    for (a, b) in read(&straight).iter().zip(read(&run)) {
        assert!(
            (a.train_loss - b.train_loss).abs() <= 1e-4 * a.train_loss.abs().max(1.0),
            "epoch {}: uninterrupted {} vs killed and resumed {}",
            a.epoch,
            a.train_loss,
            b.train_loss
        );
    }
    eprintln!(
        "{} SIGKILLs; every run directory readable after each; finished run logs epochs 1..={EPOCHS} once \
         and matches the uninterrupted run (first epoch {first_epoch:.1?}, then {per_epoch:.1?} per epoch)",
        faults.len()
    );
}
