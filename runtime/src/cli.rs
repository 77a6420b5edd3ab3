//! The `lmsc-runtime` command line: its clap definition ([`Cli`]) and the dispatch to the library's
//! commands. Here rather than in the binary so tests can walk the definition (`Cli::command()`).

use anyhow::Result;
use clap::{CommandFactory, Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "lmsc-runtime",
    version,
    about = "LMSCNet semantic scene completion runtime",
    long_about = "LMSCNet semantic scene completion runtime.\n\nWithout a subcommand it completes frames: \
                  lmsc-runtime --model models/lmsc_1_4.onnx --input PATH --out DIR",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// The default mode: complete frames (see lmsc_runtime::run).
    #[command(flatten)]
    pub run: crate::run::RunArgs,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Turn a LiDAR scan (KITTI velodyne .bin) into a bit-packed SemanticKITTI input grid.
    Voxelize(crate::voxelize::VoxelizeArgs),
    /// Score predictions against SemanticKITTI ground truth, like evaluate_completion.py.
    Eval(crate::eval::EvalArgs),
    /// Print per-scale latency, FPS and peak memory of the ONNX graphs (and libtorch, when available).
    Bench(crate::bench::BenchArgs),
    /// Print a shell completion script (e.g. `lmsc-runtime completions bash > /etc/bash_completion.d/lmsc-runtime`).
    #[command(hide = true)]
    Completions(CompletionsArgs),
    /// Print the man page (roff), e.g. `lmsc-runtime man > lmsc-runtime.1`.
    #[command(hide = true)]
    Man,
}

/// Options of the hidden `completions` subcommand (both binaries have it).
#[derive(clap::Args, Debug)]
pub struct CompletionsArgs {
    /// The shell to write completions for.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

/// Writes `cmd`'s completion script for `shell`, generated from its clap definition.
pub fn write_completions(
    mut cmd: clap::Command,
    shell: clap_complete::Shell,
    out: &mut impl std::io::Write,
) {
    let name = cmd.get_name().to_string();
    clap_complete::generate(shell, &mut cmd, name, out);
}

/// Writes `cmd`'s man page (roff, section 1), then one page per visible subcommand.
pub fn write_man(cmd: clap::Command, out: &mut impl std::io::Write) -> Result<()> {
    use anyhow::Context;
    clap_mangen::Man::new(cmd.clone())
        .render(out)
        .context("writing the man page")?;
    for sub in cmd.get_subcommands().filter(|s| !s.is_hide_set()) {
        let page = sub
            .clone()
            .name(format!("{}-{}", cmd.get_name(), sub.get_name()));
        clap_mangen::Man::new(page)
            .render(out)
            .context("writing the man page")?;
    }
    Ok(())
}

/// What a parsed command line asks for.
pub enum Outcome {
    /// The command ran.
    Done,
    /// Nothing to do (no subcommand and no input): the help was printed.
    PrintedHelp,
}

/// Runs the subcommand (or the default run mode) of a parsed command line.
pub fn dispatch(cli: &Cli) -> Result<Outcome> {
    match &cli.command {
        Some(Command::Voxelize(a)) => crate::voxelize::voxelize_command(a)?,
        Some(Command::Eval(a)) => crate::eval::eval_command(a)?,
        Some(Command::Bench(a)) => crate::bench::bench(a)?,
        Some(Command::Completions(a)) => {
            write_completions(Cli::command(), a.shell, &mut std::io::stdout())
        }
        Some(Command::Man) => write_man(Cli::command(), &mut std::io::stdout().lock())?,
        None if cli.run.input.is_none() && cli.run.model.is_none() && cli.run.models.is_none() => {
            let _ = Cli::command().print_help();
            return Ok(Outcome::PrintedHelp);
        }
        None => crate::run::run_command(&cli.run)?,
    }
    Ok(Outcome::Done)
}

/// Every argument of `cmd` and its subcommands, at any depth, that `--help` would show without a
/// line of help (as `command path --flag`). Hidden arguments and clap's own `--help`/`--version` are
/// left out. Both binaries' tests call it, so a new flag without a doc comment fails the build's tests.
pub fn undocumented_args(cmd: &clap::Command) -> Vec<String> {
    fn walk(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
        for arg in cmd.get_arguments() {
            let builtin = matches!(arg.get_id().as_str(), "help" | "version");
            if builtin || arg.is_hide_set() {
                continue;
            }
            if arg.get_help().is_none() && arg.get_long_help().is_none() {
                let name = arg
                    .get_long()
                    .map(|l| format!("--{l}"))
                    .unwrap_or_else(|| arg.get_id().to_string());
                out.push(format!("{path} {name}"));
            }
        }
        for sub in cmd.get_subcommands() {
            if sub.get_name() != "help" && !sub.is_hide_set() {
                walk(sub, &format!("{path} {}", sub.get_name()), out);
            }
        }
    }
    let mut out = Vec::new();
    walk(cmd, cmd.get_name(), &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every flag of every subcommand says what it does, and every `--help` renders.
    #[test]
    fn every_flag_has_help() {
        Cli::command().debug_assert();
        let mut cmd = Cli::command();
        cmd.build();
        assert_eq!(undocumented_args(&cmd), Vec::<String>::new());
        for sub in cmd.get_subcommands_mut() {
            assert!(!sub.render_long_help().to_string().is_empty());
        }
        assert!(cmd.render_long_help().to_string().contains("--kernels"));
    }

    /// Completions and the man page come from the same definition and name every subcommand.
    #[test]
    fn completions_and_man_page() {
        let mut bash = Vec::new();
        write_completions(Cli::command(), clap_complete::Shell::Bash, &mut bash);
        let bash = String::from_utf8(bash).unwrap();
        assert!(bash.contains("voxelize") && bash.contains("--kernels"));
        let mut man = Vec::new();
        write_man(Cli::command(), &mut man).unwrap();
        let man = String::from_utf8(man).unwrap();
        assert!(man.contains(".TH lmsc-runtime") && man.contains("lmsc-runtime-eval"));
    }

    /// Typed values list their choices in `--help`.
    #[test]
    fn help_lists_the_choices() {
        let help = Cli::command().render_long_help().to_string();
        for choice in ["native-int8", "extended", "1_8", "v1.0"] {
            assert!(help.contains(choice), "--help does not list {choice}");
        }
    }

    /// The spellings of the previous release still parse, as hidden aliases.
    #[test]
    fn old_spellings_still_parse() {
        let c = Cli::try_parse_from(["lmsc-runtime", "--input", "a", "--output", "b"]).unwrap();
        assert_eq!(c.run.output.as_deref(), Some(std::path::Path::new("b")));
        let c = Cli::try_parse_from(["lmsc-runtime", "eval", "--dataset", "d"]).unwrap();
        match c.command {
            Some(Command::Eval(e)) => {
                assert_eq!(e.dataset.as_deref(), Some(std::path::Path::new("d")))
            }
            _ => panic!("eval did not parse"),
        }
        let c = Cli::try_parse_from([
            "lmsc-runtime",
            "--input",
            "a",
            "--kernels",
            "int8",
            "--scale",
            "1:4",
        ])
        .unwrap();
        assert_eq!(c.run.kernels, crate::engine::Kernels::NativeInt8);
        assert_eq!(c.run.scale, Some(crate::grid::Scale::S1_4));
        assert!(
            Cli::try_parse_from(["lmsc-runtime", "--input", "a", "--kernels", "fast"]).is_err()
        );
    }
}
