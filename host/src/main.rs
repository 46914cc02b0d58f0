//! `rhocap`: the host binary. Errors are reported here, once.

use clap::Parser as _;

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = rhocap_host::cli::Cli::parse();
    match rhocap_host::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // The reader has what it wanted (`| head`); the files are written.
        Err(e) if e.is::<rhocap_host::cli::stdout::StdoutClosed>() => {
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
