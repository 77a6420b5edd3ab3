//! `trainer`: the libtorch side of LMSC. See `trainer --help`.

use anyhow::{Context, Result};
use clap::{CommandFactory, Parser};
use lmsc_trainer::cli::{Cli, Command};
use lmsc_trainer::commands;

fn main() {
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
        Some(Command::Completions(a)) => {
            lmsc_runtime::cli::write_completions(Cli::command(), a.shell, &mut std::io::stdout());
            Ok(())
        }
        Some(Command::Man) => {
            lmsc_runtime::cli::write_man(Cli::command(), &mut std::io::stdout().lock())
        }
    };
    if let Err(e) = result.context("trainer failed") {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
