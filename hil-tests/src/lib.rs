//! Helpers for the hardware-in-the-loop tests: finding and running the real
//! binaries built in this workspace's target folder.

use std::path::PathBuf;
use std::process::{Command, Output};

/// The path of a workspace binary built for the same profile as this test
/// (`cargo build --release --workspace --bins` builds them; scripts/test.sh
/// does so before the tests run).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test knows its own path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("tests live in target/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built: run `cargo build --release --workspace --bins` first (scripts/test.sh does)",
        path.display()
    );
    path
}

/// Runs a binary to completion, failing the test with its output when it
/// does not exit as `expect_success` says.
pub fn run(name: &str, args: &[&std::ffi::OsStr], expect_success: bool) -> Output {
    let out = Command::new(binary(name))
        .args(args)
        .output()
        .expect("the binary starts");
    if out.status.success() != expect_success {
        panic!(
            "{name} {:?}: exit {:?}\nstdout:\n{}\nstderr:\n{}",
            args,
            out.status.code(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    out
}

/// Shorthand for `&OsStr` argument lists.
#[macro_export]
macro_rules! args {
    ($($a:expr),* $(,)?) => { &[$(std::ffi::OsStr::new(&$a)),*] };
}
