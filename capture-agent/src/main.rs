//! `rhocap-agent`: the capture agent on the camera board.
//!
//! The subcommands live in [`cli`], one module each; this file parses the
//! command line and reports an error, once.

mod cli;

use clap::Parser as _;

fn main() -> std::process::ExitCode {
    match cli::run(cli::Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rhocap-agent: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
