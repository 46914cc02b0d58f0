//! `rhocap-agent`: the capture agent on the camera board.
//!
//! This first version knows the protocol: it writes the handshake a host
//! receives first, framed exactly as on the link, so a link or a recording
//! can be checked byte for byte. Camera sources, linearisation, the
//! fisheye reparametrisation, pose and streaming are the agent issue's.

use clap::{Parser, Subcommand};
use rhocap_shared::framing::encode_envelope;
use rhocap_shared::wire::{Capabilities, Envelope, HelloV1, Message, PROTOCOL_VERSION};
use std::io::Write as _;

#[derive(Debug, Parser)]
#[command(name = "rhocap-agent", version, about = "rhocap's capture agent")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the protocol version and this build's capabilities.
    Info,
    /// Write the framed handshake (COBS + CRC-32, as on the link) to stdout.
    Hello {
        #[arg(long, default_value = "rhocap-agent")]
        name: String,
    },
}

/// What this build can do; grows with the agent issue.
fn capabilities() -> Capabilities {
    Capabilities {
        f16_frames: true,
        ..Capabilities::default()
    }
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Info => {
            println!("protocol version {PROTOCOL_VERSION}");
            println!("capabilities {:?}", capabilities());
        }
        Command::Hello { name } => {
            let hello = HelloV1 {
                protocol_version: PROTOCOL_VERSION,
                agent_name: name,
                capabilities: capabilities(),
                max_frame_bytes: 16 << 20,
            };
            let bytes = encode_envelope(&Envelope::new(0, Message::HelloV1(hello)));
            std::io::stdout().write_all(&bytes)?;
        }
    }
    Ok(())
}
