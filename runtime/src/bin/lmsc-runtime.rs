//! `lmsc-runtime`: command-line front end of the LMSC runtime. It parses the arguments
//! ([`lmsc_runtime::cli::Cli`]) and hands them to the library; every command's logic lives there.

use clap::Parser;
use lmsc_runtime::cli::{dispatch, Cli, Outcome};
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
