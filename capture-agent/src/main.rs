//! `rhocap-agent`: the capture agent on the camera board.
//!
//! The subcommands live in [`cli`], one module each; this file parses the
//! command line and reports an error, once.

mod cli;

use clap::Parser as _;

/// Events as plain lines, as the agent always printed them:
/// `rhocap-agent: warning: …` for a warning, `rhocap-agent: …` otherwise.
struct AgentLines;

impl<S, N> tracing_subscriber::fmt::FormatEvent<S, N> for AgentLines
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut w: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        let level = match *event.metadata().level() {
            tracing::Level::ERROR => "error: ",
            tracing::Level::WARN => "warning: ",
            _ => "",
        };
        write!(w, "rhocap-agent: {level}")?;
        ctx.field_format().format_fields(w.by_ref(), event)?;
        writeln!(w)
    }
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_ansi(false)
        .event_format(AgentLines)
        .with_writer(std::io::stderr)
        .init();
    match cli::run(cli::Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rhocap-agent: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
