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
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How to train runs side by side: `jobs` child processes of `exe` at a time, `threads` each.
#[derive(Clone, Debug)]
pub struct Workers {
    pub exe: PathBuf,
    pub jobs: usize,
    pub threads: usize,
}

/// Set by the `trainer` binary's `main`: this process parses `trainer train --resume DIR`, so it can
/// start its own runs as children of [`std::env::current_exe`], whatever the file is called (a copy
/// of the binary kept for a long job is usually renamed). A test harness or another binary linking
/// this library never sets it, and trains one run after another.
static REENTRANT: AtomicBool = AtomicBool::new(false);

/// Marks this process as the `trainer` command line, which can start its runs as its own children;
/// called first thing in its `main`.
pub fn mark_reentrant() {
    REENTRANT.store(true, Ordering::Relaxed);
}

impl Workers {
    /// Side by side only where it pays and can work: this process is the `trainer` binary
    /// ([`mark_reentrant`]), the device is the CPU (one GPU is shared better by one run at a time) and
    /// there are cores for two runs. `jobs` 0 picks one run per core. `Err` says why the runs go one
    /// after another, for the job's log.
    pub fn detect(jobs: usize, runs: usize) -> std::result::Result<Workers, &'static str> {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let (jobs, threads) = split_runs(
            jobs,
            runs,
            cores,
            tch::Cuda::is_available(),
            REENTRANT.load(Ordering::Relaxed),
        )?;
        // This very binary even when a build replaces the file during the job (an hour or more), so
        // every run of one job trains with the same code.
        let this = PathBuf::from("/proc/self/exe");
        let exe = match this.exists() {
            true => this,
            false => std::env::current_exe().map_err(|_| {
                "the path of this binary is unknown, so it cannot start runs as its children"
            })?,
        };
        Ok(Workers { exe, jobs, threads })
    }
}

/// [`Workers::detect`]'s rule: how many runs at a time and threads each, or why one after another.
fn split_runs(
    jobs: usize,
    runs: usize,
    cores: usize,
    cuda: bool,
    reentrant: bool,
) -> std::result::Result<(usize, usize), &'static str> {
    let jobs = match jobs {
        0 => cores,
        n => n,
    }
    .min(runs);
    if jobs < 2 {
        return Err("one job at a time: --jobs 1, one core, or one run");
    }
    if cuda {
        return Err("they share the CUDA device");
    }
    if !reentrant {
        return Err(
            "this process is not the trainer binary, so it cannot start runs as its children",
        );
    }
    Ok((jobs, (cores / jobs).max(1)))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs go side by side on a CPU with cores to spare, from the trainer binary under any file
    /// name; otherwise the job's log says why they go one after another.
    #[test]
    fn runs_go_side_by_side_only_from_the_trainer_binary_on_a_multicore_cpu() {
        assert_eq!(split_runs(0, 6, 2, false, true), Ok((2, 1)));
        assert_eq!(split_runs(0, 6, 16, false, true), Ok((6, 2)));
        assert_eq!(split_runs(3, 6, 16, false, true), Ok((3, 5)));
        assert_eq!(
            split_runs(0, 1, 16, false, true),
            Err("one job at a time: --jobs 1, one core, or one run")
        );
        assert_eq!(
            split_runs(0, 6, 1, false, true),
            Err("one job at a time: --jobs 1, one core, or one run")
        );
        assert_eq!(
            split_runs(0, 6, 2, true, true),
            Err("they share the CUDA device")
        );
        let harness = split_runs(0, 6, 2, false, false).unwrap_err();
        assert!(harness.contains("not the trainer binary"), "{harness}");
    }
}
