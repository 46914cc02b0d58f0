//! The link's authentication and encryption: the Noise protocol (`Noise_NNpsk0_25519_ChaChaPoly_BLAKE2s`)
//! under a 32-byte key that the agent and the host share (a key file made by pairing).
//!
//! Sans-I/O like the rest of this crate: both ends feed it bytes and send what it returns.
//! The encrypted link is a stream of *records*, each framed like a message
//! ([`crate::framing::encode_frame`]: COBS, CRC-32, delimiter), so a serial line that
//! damages a byte loses one record and the next one still opens. A record is one byte of
//! kind and a body:
//! - `INIT` (agent → host): the first handshake message (an ephemeral key, mixed with the
//!   pre-shared key);
//! - `REPLY` (host → agent): the second (the host's ephemeral key); only a host that holds
//!   the key can write one that the agent accepts, and only an agent that holds it can
//!   have written an `INIT` that the host accepts;
//! - `DATA`: an explicit 64-bit nonce and a ChaCha20-Poly1305 ciphertext of up to
//!   [`MAX_RECORD_PLAINTEXT`] bytes of the ordinary framed message stream. Nonces only
//!   rise: a lost record is a gap the inner framing notices; a replayed or reordered one is
//!   refused.
//!
//! Every connection makes fresh ephemeral keys, so one session's traffic says nothing
//! about another's (forward secrecy), and a recorded `INIT` replayed later gets a `REPLY`
//! whose channel the replayer cannot use.

use alloc::string::String;
use alloc::vec::Vec;
use core::fmt;

use crate::framing::encode_frame;

/// The Noise protocol name, which is also what both ends mix into the handshake.
pub const NOISE_PARAMS: &str = "Noise_NNpsk0_25519_ChaChaPoly_BLAKE2s";
/// Mixed into the handshake: a peer speaking another protocol fails it.
const PROLOGUE: &[u8] = b"rhocap link 1";
/// Bytes of a link key.
pub const KEY_LEN: usize = 32;
/// The Noise limit on a message (65535 bytes) less the 16-byte tag.
pub const MAX_RECORD_PLAINTEXT: usize = 65535 - 16;
/// The framed payload of the largest record (kind, nonce, ciphertext).
pub const MAX_RECORD_BYTES: usize = 1 + 8 + 65535;
/// The key file's first word; the rest of the line is the key in hex.
pub const KEY_FILE_TAG: &str = "rhocap-link-key-v1";

const INIT: u8 = 0x49;
const REPLY: u8 = 0x52;
const DATA: u8 = 0x44;

/// Why a key, a handshake or a record was refused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SecureError {
    /// The key text is not `rhocap-link-key-v1` and 64 hex digits.
    BadKeyText,
    /// The system's random source failed.
    Random,
    /// A record of an unknown kind, or too short for its kind.
    MalformedRecord,
    /// A record that is not the one the handshake expects here.
    UnexpectedRecord { kind: u8 },
    /// The handshake did not authenticate: the peer does not hold this key (or the
    /// message was damaged).
    HandshakeFailed,
    /// A data record that did not decrypt under this session's key.
    Decrypt,
    /// A data record whose nonce is not above the last one accepted (a replay).
    Replayed { nonce: u64, next: u64 },
    /// More plaintext than a record holds.
    TooLong { len: usize },
}

impl fmt::Display for SecureError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadKeyText => write!(
                f,
                "not a link key (expected `{KEY_FILE_TAG}` and 64 hex digits)"
            ),
            Self::Random => write!(f, "the system's random source failed"),
            Self::MalformedRecord => write!(f, "malformed record"),
            Self::UnexpectedRecord { kind } => write!(f, "unexpected record of kind {kind:#04x}"),
            Self::HandshakeFailed => write!(
                f,
                "handshake failed: the peer does not hold this link's key"
            ),
            Self::Decrypt => write!(f, "a record did not decrypt under the session key"),
            Self::Replayed { nonce, next } => {
                write!(
                    f,
                    "record nonce {nonce} replayed (expected {next} or later)"
                )
            }
            Self::TooLong { len } => write!(
                f,
                "{len} bytes do not fit one record ({MAX_RECORD_PLAINTEXT} at most)"
            ),
        }
    }
}

impl core::error::Error for SecureError {}

/// The pre-shared key of a link. Its `Debug` does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct LinkKey([u8; KEY_LEN]);

impl fmt::Debug for LinkKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("LinkKey(…)")
    }
}

impl LinkKey {
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// A new key from the system's random source.
    pub fn generate() -> Result<Self, SecureError> {
        let mut k = [0u8; KEY_LEN];
        getrandom::fill(&mut k).map_err(|_| SecureError::Random)?;
        Ok(Self(k))
    }

    /// The key file's text: one line, the tag and the key in hex.
    pub fn to_text(&self) -> String {
        let mut s = String::from(KEY_FILE_TAG);
        s.push(' ');
        for b in self.0 {
            s.push(char::from_digit(u32::from(b >> 4), 16).expect("nibble"));
            s.push(char::from_digit(u32::from(b & 15), 16).expect("nibble"));
        }
        s.push('\n');
        s
    }

    /// Reads [`Self::to_text`]'s form (surrounding whitespace and a final newline allowed).
    pub fn parse(text: &str) -> Result<Self, SecureError> {
        let mut words = text.split_whitespace();
        let (Some(KEY_FILE_TAG), Some(hex), None) = (words.next(), words.next(), words.next())
        else {
            return Err(SecureError::BadKeyText);
        };
        let digits: Vec<u32> = hex.chars().map_while(|c| c.to_digit(16)).collect();
        if digits.len() != 2 * KEY_LEN || hex.len() != 2 * KEY_LEN {
            return Err(SecureError::BadKeyText);
        }
        let mut k = [0u8; KEY_LEN];
        for (i, b) in k.iter_mut().enumerate() {
            *b = (digits[2 * i] * 16 + digits[2 * i + 1]) as u8;
        }
        Ok(Self(k))
    }

    fn builder(&self) -> snow::Builder<'_> {
        snow::Builder::new(NOISE_PARAMS.parse().expect("a valid Noise protocol name"))
            .prologue(PROLOGUE)
            .expect("the prologue is set once")
            .psk(0, &self.0)
            .expect("psk0 is set once")
    }
}

/// A record's kind and body, as [`parse_record`] finds them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Record<'a> {
    Init(&'a [u8]),
    Reply(&'a [u8]),
    Data { nonce: u64, ciphertext: &'a [u8] },
}

/// Splits a framed record's payload into its kind and body.
pub fn parse_record(payload: &[u8]) -> Result<Record<'_>, SecureError> {
    let (&kind, body) = payload.split_first().ok_or(SecureError::MalformedRecord)?;
    match kind {
        INIT => Ok(Record::Init(body)),
        REPLY => Ok(Record::Reply(body)),
        DATA if body.len() >= 8 + 16 => {
            let (n, ciphertext) = body.split_at(8);
            Ok(Record::Data {
                nonce: u64::from_le_bytes(n.try_into().expect("8 bytes")),
                ciphertext,
            })
        }
        _ => Err(SecureError::MalformedRecord),
    }
}

fn framed(kind: u8, body: &[u8]) -> Vec<u8> {
    let mut payload = Vec::with_capacity(1 + body.len());
    payload.push(kind);
    payload.extend_from_slice(body);
    encode_frame(&payload)
}

/// The agent's half of a handshake in flight.
pub struct Initiator {
    state: snow::HandshakeState,
}

impl fmt::Debug for Initiator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Initiator(…)")
    }
}

impl Initiator {
    /// Starts a handshake: the framed `INIT` record to send, and the state that reads the
    /// host's `REPLY`.
    pub fn start(key: &LinkKey) -> Result<(Self, Vec<u8>), SecureError> {
        let mut state = key
            .builder()
            .build_initiator()
            .map_err(|_| SecureError::Random)?;
        let mut msg = [0u8; 128];
        let n = state
            .write_message(&[], &mut msg)
            .map_err(|_| SecureError::Random)?;
        Ok((Self { state }, framed(INIT, &msg[..n])))
    }

    /// Reads the host's framed-record payload; a `REPLY` that authenticates opens the channel.
    pub fn finish(mut self, payload: &[u8]) -> Result<Channel, SecureError> {
        let Record::Reply(body) = parse_record(payload)? else {
            return Err(SecureError::UnexpectedRecord {
                kind: payload.first().copied().unwrap_or(0),
            });
        };
        let mut scratch = [0u8; 128];
        self.state
            .read_message(body, &mut scratch)
            .map_err(|_| SecureError::HandshakeFailed)?;
        Channel::from_handshake(self.state)
    }
}

/// The host's half: reads an `INIT` record's payload and, when it authenticates, returns the
/// open channel and the framed `REPLY` to send back.
pub fn respond(key: &LinkKey, payload: &[u8]) -> Result<(Channel, Vec<u8>), SecureError> {
    let Record::Init(body) = parse_record(payload)? else {
        return Err(SecureError::UnexpectedRecord {
            kind: payload.first().copied().unwrap_or(0),
        });
    };
    let mut state = key
        .builder()
        .build_responder()
        .map_err(|_| SecureError::Random)?;
    let mut scratch = [0u8; 128];
    state
        .read_message(body, &mut scratch)
        .map_err(|_| SecureError::HandshakeFailed)?;
    let mut msg = [0u8; 128];
    let n = state
        .write_message(&[], &mut msg)
        .map_err(|_| SecureError::Random)?;
    Ok((Channel::from_handshake(state)?, framed(REPLY, &msg[..n])))
}

/// An open, authenticated channel: seals outgoing data records and opens incoming ones.
pub struct Channel {
    state: snow::StatelessTransportState,
    send_nonce: u64,
    /// The lowest nonce still accepted.
    next_nonce: u64,
}

impl fmt::Debug for Channel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Channel")
            .field("send_nonce", &self.send_nonce)
            .field("next_nonce", &self.next_nonce)
            .finish_non_exhaustive()
    }
}

impl Channel {
    fn from_handshake(state: snow::HandshakeState) -> Result<Self, SecureError> {
        Ok(Self {
            state: state
                .into_stateless_transport_mode()
                .map_err(|_| SecureError::HandshakeFailed)?,
            send_nonce: 0,
            next_nonce: 0,
        })
    }

    /// One framed `DATA` record holding `plaintext` (at most [`MAX_RECORD_PLAINTEXT`] bytes).
    pub fn seal(&mut self, plaintext: &[u8]) -> Result<Vec<u8>, SecureError> {
        if plaintext.len() > MAX_RECORD_PLAINTEXT {
            return Err(SecureError::TooLong {
                len: plaintext.len(),
            });
        }
        let mut body = alloc::vec![0u8; 8 + plaintext.len() + 16];
        body[..8].copy_from_slice(&self.send_nonce.to_le_bytes());
        let n = self
            .state
            .write_message(self.send_nonce, plaintext, &mut body[8..])
            .map_err(|_| SecureError::TooLong {
                len: plaintext.len(),
            })?;
        debug_assert_eq!(n, plaintext.len() + 16);
        self.send_nonce += 1;
        Ok(framed(DATA, &body))
    }

    /// The plaintext of a framed `DATA` record's payload. Records may be lost, never
    /// replayed: a nonce at or below one already opened is refused.
    pub fn open(&mut self, payload: &[u8]) -> Result<Vec<u8>, SecureError> {
        let Record::Data { nonce, ciphertext } = parse_record(payload)? else {
            return Err(SecureError::UnexpectedRecord {
                kind: payload.first().copied().unwrap_or(0),
            });
        };
        if nonce < self.next_nonce {
            return Err(SecureError::Replayed {
                nonce,
                next: self.next_nonce,
            });
        }
        let mut plain = alloc::vec![0u8; ciphertext.len()];
        let n = self
            .state
            .read_message(nonce, ciphertext, &mut plain)
            .map_err(|_| SecureError::Decrypt)?;
        plain.truncate(n);
        self.next_nonce = nonce.saturating_add(1);
        Ok(plain)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framing::FrameDecoder;
    use alloc::vec;

    fn payloads(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut d = FrameDecoder::new(MAX_RECORD_BYTES);
        let mut out = Vec::new();
        d.push(bytes, |f| {
            if let Ok(p) = f {
                out.push(p.to_vec())
            }
        });
        out
    }

    fn pair(agent: &LinkKey, host: &LinkKey) -> Result<(Channel, Channel), SecureError> {
        let (init, first) = Initiator::start(agent)?;
        let (host_side, reply) = respond(host, &payloads(&first)[0])?;
        Ok((init.finish(&payloads(&reply)[0])?, host_side))
    }

    #[test]
    fn key_text_round_trips_and_bad_text_is_refused() {
        let k = LinkKey::generate().unwrap();
        assert_eq!(LinkKey::parse(&k.to_text()).unwrap(), k);
        assert_ne!(LinkKey::generate().unwrap(), k);
        let hex = "ab".repeat(32);
        for bad in [
            String::new(),
            hex.clone(),
            alloc::format!("{KEY_FILE_TAG} {}", &hex[..62]),
            alloc::format!("{KEY_FILE_TAG} {}zz", &hex[..62]),
            alloc::format!("{KEY_FILE_TAG} {hex} extra"),
            alloc::format!("other-tag {hex}"),
        ] {
            assert_eq!(LinkKey::parse(&bad), Err(SecureError::BadKeyText), "{bad}");
        }
        assert!(!alloc::format!("{k:?}").contains(&k.to_text()[20..30]));
    }

    #[test]
    fn the_same_key_opens_a_channel_both_ways() {
        let k = LinkKey::generate().unwrap();
        let (mut agent, mut host) = pair(&k, &k).unwrap();
        let big = vec![7u8; MAX_RECORD_PLAINTEXT];
        for msg in [&b"hello"[..], &[], &big] {
            let rec = agent.seal(msg).unwrap();
            assert_eq!(host.open(&payloads(&rec)[0]).unwrap(), msg);
            let back = host.seal(msg).unwrap();
            assert_eq!(agent.open(&payloads(&back)[0]).unwrap(), msg);
        }
        assert!(matches!(
            agent.seal(&vec![0; MAX_RECORD_PLAINTEXT + 1]),
            Err(SecureError::TooLong { .. })
        ));
    }

    #[test]
    fn another_key_fails_the_handshake_at_the_host() {
        let (a, b) = (LinkKey::generate().unwrap(), LinkKey::generate().unwrap());
        let (_, first) = Initiator::start(&a).unwrap();
        assert_eq!(
            respond(&b, &payloads(&first)[0]).unwrap_err(),
            SecureError::HandshakeFailed
        );
        // A host with the wrong key cannot forge a reply either.
        let (init, first) = Initiator::start(&a).unwrap();
        let stranger_init = {
            let (_, f) = Initiator::start(&b).unwrap();
            payloads(&f)[0].clone()
        };
        let (_, reply) = respond(&b, &stranger_init).unwrap();
        assert_eq!(
            init.finish(&payloads(&reply)[0]).unwrap_err(),
            SecureError::HandshakeFailed
        );
        drop(first);
    }

    #[test]
    fn lost_records_are_skipped_and_replays_tampering_and_junk_refused() {
        let k = LinkKey::generate().unwrap();
        let (mut agent, mut host) = pair(&k, &k).unwrap();
        let r: Vec<Vec<u8>> = (0..4u8)
            .map(|i| payloads(&agent.seal(&[i; 10]).unwrap())[0].clone())
            .collect();
        assert_eq!(host.open(&r[0]).unwrap(), [0; 10]);
        // Record 1 lost on the line: 2 still opens.
        assert_eq!(host.open(&r[2]).unwrap(), [2; 10]);
        assert!(matches!(
            host.open(&r[1]),
            Err(SecureError::Replayed { nonce: 1, next: 3 })
        ));
        assert!(matches!(
            host.open(&r[2]),
            Err(SecureError::Replayed { .. })
        ));
        let mut tampered = r[3].clone();
        *tampered.last_mut().unwrap() ^= 1;
        assert_eq!(host.open(&tampered), Err(SecureError::Decrypt));
        // A lying nonce fails the tag too (the nonce is the AEAD's).
        let mut renumbered = r[3].clone();
        renumbered[1] ^= 0x40;
        assert_eq!(host.open(&renumbered), Err(SecureError::Decrypt));
        assert_eq!(host.open(&r[3]).unwrap(), [3; 10]);
        for junk in [&[][..], &[DATA, 1, 2], &[0x00; 40], &[INIT; 40]] {
            assert!(host.open(junk).is_err(), "{junk:?}");
        }
        // Another session's records do not open in this one.
        let (mut other, _) = pair(&k, &k).unwrap();
        // Its fifth record: a nonce this channel would still take.
        let foreign = (0..5)
            .map(|_| payloads(&other.seal(&[9; 10]).unwrap())[0].clone())
            .last()
            .unwrap();
        assert_eq!(host.open(&foreign), Err(SecureError::Decrypt));
    }
}
