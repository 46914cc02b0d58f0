//! The commands' results on standard output. A reader that stops early
//! (`rhocap eval … | head -1`) closes the pipe: the command then ends
//! quietly with its files already written, where `println!` would panic.

use std::io::Write as _;

/// Standard output was closed by its reader; `main` ends successfully.
#[derive(Debug, thiserror::Error)]
#[error("standard output was closed")]
pub struct StdoutClosed;

/// Writes `args` and a newline to standard output.
pub fn line(args: std::fmt::Arguments<'_>) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{args}").and_then(|()| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Err(StdoutClosed.into()),
        Err(e) => Err(anyhow::Error::new(e).context("cannot write to standard output")),
    }
}

/// `println!` for the commands: a write that fails returns the error from
/// the calling function (a closed pipe as `StdoutClosed`).
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::cli::stdout::line(format_args!($($arg)*))?
    };
}
