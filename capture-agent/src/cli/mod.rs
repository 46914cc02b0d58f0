//! The `rhocap-agent` command line: the binary's application layer (clap
//! and anyhow live here, never in the library), one module per subcommand.
//!
//! - `stream` joins a camera source to a link (TCP or serial);
//! - `bench` measures the per-frame cost and the link;
//! - `info` prints the protocol version and this build's capabilities;
//! - `hello` writes the framed handshake to stdout so a link or a recording
//!   can be checked byte for byte;
//! - `calibrate intrinsics` fits a camera's intrinsics to images of a
//!   printed AprilTag board, `calibrate placement` the light camera's
//!   rotation, `calibrate response` a sensor's response to an exposure
//!   sweep (`calibrate_response`);
//! - `check` opens every camera of a rig file and says what is wrong.

mod bench;
mod calibrate;
mod calibrate_response;
mod check;
mod hello;
mod info;
mod stream;

use clap::{Parser, Subcommand};
use rhocap_shared::wire::Capabilities;

#[derive(Debug, Parser)]
#[command(name = "rhocap-agent", version, about = "rhocap's capture agent")]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once; boxing the big variant would only obscure the derive.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
enum Command {
    /// Print the protocol version and this build's capabilities.
    Info,
    /// Write the framed handshake (COBS + CRC-32, as on the link) to stdout.
    Hello {
        #[arg(long, default_value = "rhocap-agent")]
        name: String,
    },
    /// Stream a camera source to the host.
    Stream(stream::StreamArgs),
    /// Per-frame cost (linearisation, lat-long) and link throughput.
    Bench(bench::BenchArgs),
    /// Open every camera of a rig file, grab a frame of each and say what is
    /// right and what is wrong (exit status 1 when anything is).
    Check(check::CheckArgs),
    /// Calibrate a camera from recorded images.
    #[command(subcommand)]
    Calibrate(calibrate::CalibrateCommand),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Info => info::run(),
        Command::Hello { name } => hello::run(name),
        Command::Stream(args) => stream::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Calibrate(command) => calibrate::run(command),
        Command::Check(args) => check::run(args),
    }
}

/// What this build can do.
fn capabilities() -> Capabilities {
    Capabilities {
        light_camera: true,
        observation_camera: true,
        pose: true,
        f16_frames: true,
        recording: true,
    }
}
