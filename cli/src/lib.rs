//! The LMSC tools: the `lmsc-runtime` command (complete frames, `eval`, `voxelize`, `bench`), its
//! pictures (bird's-eye PNG, PLY) and progress bars. Everything here is a client of the embeddable
//! library `lmsc_runtime`, which carries none of these dependencies.
//!
//! Layout, ripgrep's: [`args`] parses the command line once into typed configs, each command is a
//! module ([`run`], [`eval`], [`voxelize`], [`mod@bench`]) and the binary only calls [`dispatch`].

pub mod args;
pub mod bag;
pub mod bench;
pub mod choice;
pub mod eval;
#[doc(hidden)]
pub mod fuzzing;
pub mod progress;
pub mod render;
pub mod run;
pub mod voxelize;

use anyhow::Result;
use args::{write_completions, write_man, Cli, Command};
use clap::CommandFactory;

/// What a parsed command line asked for.
pub enum Outcome {
    /// The command ran.
    Done,
    /// Nothing to do (no subcommand and no input): the help was printed.
    PrintedHelp,
}

/// Runs the subcommand (or the default run mode) of a parsed command line.
pub fn dispatch(cli: &Cli) -> Result<Outcome> {
    match &cli.command {
        Some(Command::Voxelize(a)) => voxelize::voxelize_command(a)?,
        Some(Command::Eval(a)) => eval::eval_command(a)?,
        Some(Command::Bench(a)) => bench::bench(a)?,
        Some(Command::Completions(a)) => {
            write_completions(Cli::command(), a.shell, &mut std::io::stdout())
        }
        Some(Command::Man) => write_man(Cli::command(), &mut std::io::stdout().lock())?,
        None if cli.run.is_empty() => {
            let _ = Cli::command().print_help();
            return Ok(Outcome::PrintedHelp);
        }
        None => run::run_command(&cli.run.config()?)?,
    }
    Ok(Outcome::Done)
}
