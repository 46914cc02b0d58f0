//! `rhocap`: the host binary. Errors are reported here, once.

use clap::Parser as _;

/// Vulkan's window-system code says `error: XDG_RUNTIME_DIR is invalid or not
/// set` on stderr whenever it is unset, which a user reads as a failure: a
/// private one (mode 700 under the temporary folder) keeps that noise away.
#[allow(unsafe_code)]
fn private_runtime_dir() {
    use std::os::unix::fs::{DirBuilderExt as _, MetadataExt as _, PermissionsExt as _};
    let set = std::env::var_os("XDG_RUNTIME_DIR");
    if set.is_some_and(|d| std::path::Path::new(&d).is_dir()) {
        return;
    }
    let Ok(uid) = std::fs::metadata("/proc/self").map(|m| m.uid()) else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("rhocap-runtime-{uid}"));
    let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
    // Only a folder of ours that nobody else can enter will do.
    let ours = std::fs::symlink_metadata(&dir)
        .is_ok_and(|m| m.is_dir() && m.uid() == uid && m.permissions().mode() & 0o077 == 0);
    if ours {
        // SAFETY: the first thing `main` does, before any thread exists,
        // so nothing reads the environment concurrently.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
    }
}

/// The error and its causes, each said once: a cause whose text the
/// message already holds (thiserror messages often include their source)
/// is not repeated.
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !text.contains(&c) {
            text.push_str(": ");
            text.push_str(&c);
        }
    }
    text
}

fn main() -> std::process::ExitCode {
    private_runtime_dir();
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
            eprintln!("error: {}", error_chain(&e));
            std::process::ExitCode::FAILURE
        }
    }
}
