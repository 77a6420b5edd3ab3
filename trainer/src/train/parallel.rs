//! Several independent training runs (the protocol's folds and the shipped model) side by side.
//!
//! The fine-tuning crops are small, so libtorch keeps a second thread busy only part of the time: on
//! the 2-core Zen 3, two single-threaded runs train 1.5x (coarse epochs) to 1.7x (full epochs) the
//! samples per second of one run on both threads (README, "Runs side by side"). Each run is a child
//! `trainer train --resume DIR` process: libtorch's thread count and random seed are per process, so a
//! run trains exactly as it would alone on that many threads, and a crash stays in its own log.

use super::checkpoint;
use super::options::TrainOptions;
use super::protocol::train_or_reuse;
use super::run_log::{read_log, RunPaths};
use anyhow::{bail, Context, Result};
use lmsc_runtime::fsutil::write_atomic;
use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// How to train runs side by side: `jobs` child processes of `exe` at a time, `threads` each.
#[derive(Clone, Debug)]
pub struct Workers {
    pub exe: PathBuf,
    pub jobs: usize,
    pub threads: usize,
}

impl Workers {
    /// Side by side only where it pays and can work: this process is the `trainer` binary (a test
    /// harness cannot be re-entered as one), the device is the CPU (one GPU is shared better by one
    /// run at a time) and there are cores for two runs. `jobs` 0 picks one run per core.
    pub fn detect(jobs: usize, runs: usize) -> Option<Workers> {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let jobs = match jobs {
            0 => cores,
            n => n,
        }
        .min(runs);
        if jobs < 2 || tch::Cuda::is_available() {
            return None;
        }
        let exe = std::env::current_exe().ok()?;
        if exe.file_stem()? != "trainer" {
            return None;
        }
        // This very binary even when a build replaces the file during the job (an hour or more), so
        // every run of one job trains with the same code.
        let this = PathBuf::from("/proc/self/exe");
        Some(Workers {
            exe: if this.exists() { this } else { exe },
            jobs,
            threads: (cores / jobs).max(1),
        })
    }
}

/// A run's log of its child process.
pub fn child_log(run: &Path) -> PathBuf {
    run.join("train.log")
}

fn complete(opts: &TrainOptions) -> bool {
    checkpoint::read_meta(&RunPaths::new(&opts.out).last).is_ok_and(|m| m.epoch >= opts.epochs)
}

/// Trains every run not complete yet (`workers` None: one after another in this process) and returns
/// their last checkpoints, in order. A run that was stopped resumes from its last checkpoint.
pub fn train_all(runs: &[TrainOptions], workers: Option<&Workers>) -> Result<Vec<PathBuf>> {
    let last = |o: &TrainOptions| RunPaths::new(&o.out).last;
    let pending: Vec<&TrainOptions> = runs.iter().filter(|o| !complete(o)).collect();
    match workers {
        Some(w) if pending.len() >= 2 => side_by_side(&pending, w)?,
        _ => {
            for o in pending {
                train_or_reuse(o.clone())?;
            }
        }
    }
    for o in runs {
        if !complete(o) {
            bail!(
                "{}: the run ended before epoch {} (see {})",
                o.out.display(),
                o.epochs,
                child_log(&o.out).display()
            );
        }
    }
    Ok(runs.iter().map(last).collect())
}

/// Children still running when the parent stops (an error, a panic) are killed with it.
struct Running(Vec<(usize, Child)>);

impl Drop for Running {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn spawn(o: &TrainOptions, w: &Workers) -> Result<Child> {
    let paths = RunPaths::new(&o.out);
    // Without a checkpoint the run starts over from these options, as `train_or_reuse` would; with one
    // it continues with the options it was started with.
    if !paths.last.exists() {
        std::fs::create_dir_all(&o.out)
            .with_context(|| format!("creating run directory {}", o.out.display()))?;
        let mut saved = o.clone();
        saved.threads = Some(w.threads);
        write_atomic(&paths.options, &serde_json::to_vec_pretty(&saved)?)?;
    }
    let log = child_log(&o.out);
    let f = File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    Command::new(&w.exe)
        .arg0("trainer")
        .arg("train")
        .arg("--resume")
        .arg(&o.out)
        .args(["--epochs", &o.epochs.to_string()])
        .args(["--threads", &w.threads.to_string()])
        .stdin(Stdio::null())
        .stdout(f.try_clone()?)
        .stderr(f)
        .spawn()
        .with_context(|| format!("starting {} train", w.exe.display()))
}

fn epochs_done(o: &TrainOptions) -> u64 {
    read_log(&RunPaths::new(&o.out).log).map_or(0, |r| r.len() as u64)
}

/// The last lines of a failed run's log, for the error.
fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let v: Vec<&str> = text.lines().collect();
    v[v.len().saturating_sub(lines)..].join("\n")
}

fn side_by_side(runs: &[&TrainOptions], w: &Workers) -> Result<()> {
    let start: Vec<u64> = runs.iter().map(|o| epochs_done(o)).collect();
    let total: u64 = runs.iter().map(|o| o.epochs as u64).sum::<u64>() - start.iter().sum::<u64>();
    eprintln!(
        "training {} runs, {} at a time with {} thread{} each; each run logs to its {}",
        runs.len(),
        w.jobs,
        w.threads,
        if w.threads == 1 { "" } else { "s" },
        child_log(Path::new("")).display()
    );
    let pb = super::progress_bar(total, "epochs", true);
    let mut running = Running(Vec::new());
    let mut next = 0;
    loop {
        while running.0.len() < w.jobs && next < runs.len() {
            running.0.push((next, spawn(runs[next], w)?));
            next += 1;
        }
        let mut i = 0;
        while i < running.0.len() {
            let (k, child) = &mut running.0[i];
            match child.try_wait()? {
                None => i += 1,
                Some(status) => {
                    let k = *k;
                    running.0.swap_remove(i);
                    if !status.success() {
                        let log = child_log(&runs[k].out);
                        bail!(
                            "training {} failed ({status}); the end of {}:\n{}",
                            runs[k].out.display(),
                            log.display(),
                            tail(&log, 8)
                        );
                    }
                    // Also when the bar is hidden (stderr not a terminal), unlike `pb.println`.
                    pb.suspend(|| eprintln!("trained {}", runs[k].out.display()));
                }
            }
        }
        let done: u64 = runs
            .iter()
            .zip(&start)
            .map(|(o, s)| epochs_done(o).saturating_sub(*s))
            .sum();
        pb.set_position(done);
        pb.set_message(
            running
                .0
                .iter()
                .map(|(k, _)| {
                    let name = runs[*k].out.file_name().unwrap_or_default();
                    format!("{} {}", name.to_string_lossy(), epochs_done(runs[*k]))
                })
                .collect::<Vec<_>>()
                .join(", "),
        );
        if running.0.is_empty() && next == runs.len() {
            break;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    pb.finish_and_clear();
    Ok(())
}
