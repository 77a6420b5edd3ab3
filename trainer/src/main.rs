//! `trainer`: the libtorch side of LMSC. See `trainer --help`.

use anyhow::{Context, Result};
use clap::{CommandFactory, Parser};
use lmsc_trainer::cli::{Cli, Command};
use lmsc_trainer::commands;

/// Keeps freed memory in the process. Each training step allocates and frees the same large
/// activations; glibc's defaults hand them back to the kernel (unmap, heap trim) and the next step
/// faults every page in again, zeroed: ~7% of a fine-tuning step's time in the kernel. With these, a
/// 64x64x32 batch-2 step took 0.57-0.59 s against 0.62-0.64 (channels-last heads on in both; README,
/// "Training speed"). The price is that the process keeps its peak heap.
fn keep_freed_memory() {
    // SAFETY: mallopt only sets allocator parameters; called first thing in main, before any thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

fn main() {
    keep_freed_memory();
    lmsc_trainer::train::parallel::mark_reentrant();
    let cli = Cli::parse();
    let result: Result<()> = match cli.command {
        None => commands::default_pipeline(),
        Some(Command::Info(a)) => commands::info(&a),
        Some(Command::Train(a)) => commands::train(&a),
        Some(Command::Eval(a)) => commands::eval(&a),
        Some(Command::Export(a)) => lmsc_trainer::export::run(&a),
        Some(Command::BenchForward(a)) => commands::bench_forward(&a),
        Some(Command::BenchTrain(a)) => commands::bench_train(&a),
        Some(Command::SscLabels(a)) => lmsc_datagen::cli::run_ssc_labels(&a),
        Some(Command::Synth(a)) => lmsc_datagen::cli::run_synth(&a),
        Some(Command::SynthStats(a)) => lmsc_datagen::cli::run_synth_stats(&a),
        Some(Command::Pipeline(a)) => lmsc_trainer::pipeline::run_pipeline(&a),
        Some(Command::Beams(a)) => lmsc_trainer::pipeline::beams::run(&a).map(|_| ()),
        Some(Command::GateCheck(a)) => lmsc_trainer::pipeline::gate_check::run(&a).map(|_| ()),
        Some(Command::TtaCheck(a)) => lmsc_trainer::pipeline::tta_check::run(&a).map(|_| ()),
        Some(Command::Completions(a)) => {
            lmsc_cli::args::write_completions(Cli::command(), a.shell, &mut std::io::stdout());
            Ok(())
        }
        Some(Command::Man) => {
            lmsc_cli::args::write_man(Cli::command(), &mut std::io::stdout().lock())
        }
    };
    if let Err(e) = result.context("trainer failed") {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
