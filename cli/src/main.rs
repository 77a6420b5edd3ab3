//! `lmsc-runtime`: parses the arguments and hands them to [`lmsc_cli::dispatch`]; every command's logic
//! lives in the library crates.

use clap::Parser;
use lmsc_cli::args::Cli;
use lmsc_cli::{dispatch, Outcome};
use std::process::ExitCode;

fn main() -> ExitCode {
    match dispatch(&Cli::parse()) {
        Ok(Outcome::Done) => ExitCode::SUCCESS,
        Ok(Outcome::PrintedHelp) => ExitCode::from(2),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
