//! `rhocap-agent hello`: the framed handshake on stdout, byte for byte as
//! on the link.

use rhocap_shared::framing::encode_envelope;
use rhocap_shared::wire::{Envelope, HelloV2, Message, PROTOCOL_VERSION};
use std::io::Write as _;

pub fn run(name: String) -> anyhow::Result<()> {
    let hello = HelloV2 {
        protocol_version: PROTOCOL_VERSION,
        agent_name: name,
        capabilities: super::capabilities(),
        max_frame_bytes: rhocap_agent::link::stream::MAX_FRAME_BYTES,
        session_id: None,
    };
    let bytes = encode_envelope(&Envelope::new(0, Message::HelloV2(hello)));
    std::io::stdout().write_all(&bytes).map_err(Into::into)
}
