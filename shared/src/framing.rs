//! Stream framing: a frame on the wire is COBS(payload ‖ CRC-32(payload) little-endian)
//! followed by one 0x00 delimiter.
//!
//! COBS removes every 0x00 from the frame body, so a receiver that joins mid-stream or loses
//! bytes resynchronises at the next 0x00; the CRC (CRC-32/ISO-HDLC, the zlib/Ethernet one)
//! rejects frames damaged in between. Empty frames (consecutive 0x00) are ignored, so a sender
//! may emit a lone 0x00 to flush a receiver's partial frame.

use alloc::vec::Vec;
use core::fmt;

use crate::wire::{Envelope, PROTOCOL_VERSION};

const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
const CRC_BYTES: usize = 4;

/// Bytes `encode_frame` produces for a payload of `payload_len` bytes, delimiter included.
pub const fn max_encoded_frame_len(payload_len: usize) -> usize {
    cobs::max_encoding_length(payload_len + CRC_BYTES) + 1
}

/// Frames a payload: COBS(payload ‖ CRC-32 LE) then 0x00.
pub fn encode_frame(payload: &[u8]) -> Vec<u8> {
    let crc = CRC32.checksum(payload).to_le_bytes();
    let mut out = alloc::vec![0u8; max_encoded_frame_len(payload.len())];
    let mut encoder = cobs::CobsEncoder::new(&mut out);
    encoder
        .push(payload)
        .expect("buffer sized by max_encoding_length");
    encoder
        .push(&crc)
        .expect("buffer sized by max_encoding_length");
    let n = encoder.finalize();
    out.truncate(n);
    out.push(0);
    out
}

/// postcard-serialises an envelope and frames it.
pub fn encode_envelope(env: &Envelope) -> Vec<u8> {
    let payload = postcard::to_allocvec(env).expect("wire types always serialise");
    encode_frame(&payload)
}

/// Why a received frame was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameError {
    /// The bytes between delimiters are not valid COBS.
    Cobs,
    /// Fewer decoded bytes than the checksum alone needs.
    TooShort { len: usize },
    /// Checksum mismatch: the frame was damaged.
    BadCrc,
    /// Payload longer than the decoder's `max_frame_bytes`; dropped unbuffered.
    Oversize { limit: usize },
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cobs => write!(f, "corrupt frame: invalid COBS encoding"),
            Self::TooShort { len } => write!(f, "corrupt frame: only {len} bytes"),
            Self::BadCrc => write!(f, "corrupt frame: CRC mismatch"),
            Self::Oversize { limit } => {
                write!(f, "frame larger than the {limit}-byte limit, discarded")
            }
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for FrameError {}

/// Counters of a [`FrameDecoder`] since it was created.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameStats {
    pub frames_ok: u64,
    /// Bad COBS, bad CRC or too short.
    pub frames_corrupt: u64,
    pub frames_oversize: u64,
    /// Wire bytes of dropped frames (corrupt and oversize), delimiters excluded.
    pub bytes_discarded: u64,
}

/// Incremental decoder of a framed byte stream; memory stays bounded by `max_frame_bytes`.
#[derive(Debug)]
pub struct FrameDecoder {
    max_frame_bytes: usize,
    /// Most encoded bytes a frame with a `max_frame_bytes` payload can take.
    max_encoded: usize,
    /// Encoded bytes of the frame in progress.
    buf: Vec<u8>,
    /// Inside an oversize frame: skip to the next delimiter.
    discarding: bool,
    /// Bytes skipped so far in the current oversize frame.
    discarding_len: usize,
    stats: FrameStats,
}

impl FrameDecoder {
    /// A decoder accepting payloads (the postcard bytes, before the CRC) of at most
    /// `max_frame_bytes`.
    pub fn new(max_frame_bytes: usize) -> Self {
        Self {
            max_frame_bytes,
            max_encoded: {
                let n = max_frame_bytes.saturating_add(CRC_BYTES);
                n.saturating_add(n.div_ceil(254))
            },
            buf: Vec::new(),
            discarding: false,
            discarding_len: 0,
            stats: FrameStats::default(),
        }
    }

    /// Feeds bytes; every completed frame, good or bad, is passed to `on_frame` in order:
    /// `Ok(payload)` (CRC checked and stripped) or the reason it was dropped. A frame whose
    /// encoded length exceeds what a `max_frame_bytes` payload can need is reported as
    /// [`FrameError::Oversize`] the moment it crosses the limit, and its remaining bytes are
    /// skipped, unbuffered, up to the next 0x00 where decoding resumes.
    pub fn push(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Result<&[u8], FrameError>)) {
        let mut rest = bytes;
        while !rest.is_empty() {
            let (chunk, delimited) = match rest.iter().position(|&b| b == 0) {
                Some(i) => {
                    let chunk = &rest[..i];
                    rest = &rest[i + 1..];
                    (chunk, true)
                }
                None => (core::mem::take(&mut rest), false),
            };
            self.take_chunk(chunk, &mut on_frame);
            if delimited {
                self.end_frame(&mut on_frame);
            }
        }
    }

    fn take_chunk(&mut self, chunk: &[u8], on_frame: &mut impl FnMut(Result<&[u8], FrameError>)) {
        if self.discarding {
            self.discarding_len += chunk.len();
            self.stats.bytes_discarded += chunk.len() as u64;
            return;
        }
        let needed = self.buf.len() + chunk.len();
        if needed > self.max_encoded {
            self.discarding = true;
            self.discarding_len = needed;
            self.stats.frames_oversize += 1;
            self.stats.bytes_discarded += needed as u64;
            self.buf.clear();
            on_frame(Err(FrameError::Oversize {
                limit: self.max_frame_bytes,
            }));
            return;
        }
        if needed > self.buf.capacity() {
            // Grow geometrically but never past the limit.
            let target = needed.max(self.buf.capacity() * 2).min(self.max_encoded);
            self.buf.reserve_exact(target - self.buf.len());
        }
        self.buf.extend_from_slice(chunk);
    }

    fn end_frame(&mut self, on_frame: &mut impl FnMut(Result<&[u8], FrameError>)) {
        if self.discarding {
            self.discarding = false;
            self.discarding_len = 0;
            return;
        }
        if self.buf.is_empty() {
            return;
        }
        let encoded_len = self.buf.len();
        let result = match cobs::decode_in_place(&mut self.buf) {
            Err(_) => Err(FrameError::Cobs),
            Ok(n) if n < CRC_BYTES => Err(FrameError::TooShort { len: n }),
            Ok(n) => {
                let (payload, crc) = self.buf[..n].split_at(n - CRC_BYTES);
                if CRC32.checksum(payload).to_le_bytes() != crc {
                    Err(FrameError::BadCrc)
                } else if payload.len() > self.max_frame_bytes {
                    // Possible for zero-heavy payloads, which COBS encodes almost 1:1.
                    Err(FrameError::Oversize {
                        limit: self.max_frame_bytes,
                    })
                } else {
                    Ok(n - CRC_BYTES)
                }
            }
        };
        match result {
            Ok(len) => {
                self.stats.frames_ok += 1;
                on_frame(Ok(&self.buf[..len]));
            }
            Err(e) => {
                if matches!(e, FrameError::Oversize { .. }) {
                    self.stats.frames_oversize += 1;
                } else {
                    self.stats.frames_corrupt += 1;
                }
                self.stats.bytes_discarded += encoded_len as u64;
                on_frame(Err(e));
            }
        }
        self.buf.clear();
    }

    pub fn stats(&self) -> FrameStats {
        self.stats
    }

    /// Bytes received since the last delimiter (buffered, or skipped in an oversize frame):
    /// nonzero at end of stream means the stream was cut mid-frame.
    pub fn pending_bytes(&self) -> usize {
        if self.discarding {
            self.discarding_len
        } else {
            self.buf.len()
        }
    }
}

/// Why a frame's payload could not be turned into an [`Envelope`].
#[derive(Clone, Debug, PartialEq)]
pub enum ProtocolError {
    /// The frame itself was dropped (only from [`crate::recording::RecordingDecoder`]).
    Frame(FrameError),
    /// The sender uses a newer protocol: upgrade this side.
    NewerVersion { found: u16, supported: u16 },
    /// Protocol version 0 never existed: not an rhocap sender.
    InvalidVersion(u16),
    /// postcard could not decode the payload.
    Decode(postcard::Error),
    /// Bytes left over after the envelope: sender and receiver disagree on the format.
    TrailingBytes(usize),
}

impl fmt::Display for ProtocolError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Frame(e) => e.fmt(f),
            Self::NewerVersion { found, supported } => write!(
                f,
                "peer speaks protocol version {found}, newer than this build supports ({supported}); upgrade rhocap"
            ),
            Self::InvalidVersion(v) => write!(f, "invalid protocol version {v}"),
            Self::Decode(e) => write!(f, "undecodable message: {e}"),
            Self::TrailingBytes(n) => write!(f, "{n} unexpected bytes after the message"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for ProtocolError {}

impl From<FrameError> for ProtocolError {
    fn from(e: FrameError) -> Self {
        Self::Frame(e)
    }
}

/// Decodes a frame payload. The protocol version (the envelope's first field) is read first,
/// so a newer peer is reported as [`ProtocolError::NewerVersion`] rather than as garbage.
pub fn decode_envelope(payload: &[u8]) -> Result<Envelope, ProtocolError> {
    let (version, _) = postcard::take_from_bytes::<u16>(payload).map_err(ProtocolError::Decode)?;
    if version > PROTOCOL_VERSION {
        return Err(ProtocolError::NewerVersion {
            found: version,
            supported: PROTOCOL_VERSION,
        });
    }
    if version == 0 {
        return Err(ProtocolError::InvalidVersion(version));
    }
    let (env, rest) =
        postcard::take_from_bytes::<Envelope>(payload).map_err(ProtocolError::Decode)?;
    if !rest.is_empty() {
        return Err(ProtocolError::TrailingBytes(rest.len()));
    }
    Ok(env)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Message;
    use alloc::vec;
    use proptest::prelude::*;

    /// Distinct payloads of varied length and content (zeros, 0xff runs, > 254-byte blocks).
    fn payload(i: usize) -> Vec<u8> {
        let len = (i * 37) % 700;
        let mut p: Vec<u8> = (0..len)
            .map(|j| match (i + j) % 5 {
                0 => 0,
                1 => 0xff,
                _ => (j * 7 + i) as u8,
            })
            .collect();
        p.extend_from_slice(&(i as u32).to_le_bytes());
        p
    }

    fn decode_all(
        dec: &mut FrameDecoder,
        stream: &[u8],
        chunks: &[usize],
    ) -> Vec<Result<Vec<u8>, FrameError>> {
        let mut out = Vec::new();
        let mut rest = stream;
        let mut k = 0;
        while !rest.is_empty() {
            let n = chunks
                .get(k)
                .copied()
                .unwrap_or(rest.len())
                .clamp(1, rest.len());
            k += 1;
            let (a, b) = rest.split_at(n);
            dec.push(a, |r| out.push(r.map(|p| p.to_vec())));
            rest = b;
        }
        out
    }

    #[test]
    fn frame_layout() {
        let f = encode_frame(b"123456789");
        // CRC-32/ISO-HDLC check value of "123456789" is 0xCBF43926.
        let mut raw = b"123456789".to_vec();
        raw.extend_from_slice(&0xCBF4_3926u32.to_le_bytes());
        assert_eq!(decode_cobs(&f), Some(raw));
        assert_eq!(*f.last().unwrap(), 0);
        assert!(!f[..f.len() - 1].contains(&0));
        assert!(f.len() <= max_encoded_frame_len(9));
    }

    fn decode_cobs(frame: &[u8]) -> Option<Vec<u8>> {
        let mut b = frame[..frame.len() - 1].to_vec();
        let n = cobs::decode_in_place(&mut b).ok()?;
        b.truncate(n);
        Some(b)
    }

    proptest! {
        #[test]
        fn many_frames_any_chunking(n in 0usize..40, chunks in proptest::collection::vec(1usize..300, 0..200)) {
            let payloads: Vec<Vec<u8>> = (0..n).map(payload).collect();
            let stream: Vec<u8> = payloads.iter().flat_map(|p| encode_frame(p)).collect();
            let mut dec = FrameDecoder::new(1024);
            let out = decode_all(&mut dec, &stream, &chunks);
            let ok: Vec<Vec<u8>> = out.into_iter().map(|r| r.unwrap()).collect();
            prop_assert_eq!(ok, payloads);
            prop_assert_eq!(dec.stats().frames_ok, n as u64);
            prop_assert_eq!(dec.pending_bytes(), 0);
        }

        #[test]
        fn damage_is_detected_and_survived(
            n in 1usize..25,
            edits in proptest::collection::vec((0.0..1.0f64, 0u8..3, 1u8..=255), 1..8),
            chunks in proptest::collection::vec(1usize..200, 0..100),
        ) {
            let payloads: Vec<Vec<u8>> = (0..n).map(payload).collect();
            // Each frame's span includes its delimiter; `touched[i]` marks frames whose bytes
            // or whose preceding delimiter were edited.
            let mut stream = Vec::new();
            let mut owner = Vec::new();
            for (i, p) in payloads.iter().enumerate() {
                let f = encode_frame(p);
                owner.extend(core::iter::repeat_n(i, f.len()));
                stream.extend(f);
            }
            let mut touched = vec![false; n];
            for (pos, kind, byte) in edits {
                let at = ((pos * stream.len() as f64) as usize).min(stream.len() - 1);
                let i = owner[at];
                touched[i] = true;
                // Damaging frame i's delimiter merges it with frame i+1.
                if stream[at] == 0 && i + 1 < n {
                    touched[i + 1] = true;
                }
                match kind {
                    0 => stream[at] ^= byte,
                    1 => {
                        stream.insert(at, byte.wrapping_sub(1));
                        owner.insert(at, i);
                    }
                    _ => {
                        stream.remove(at);
                        owner.remove(at);
                    }
                }
                if stream.is_empty() {
                    break;
                }
            }
            let mut dec = FrameDecoder::new(1024);
            let out = decode_all(&mut dec, &stream, &chunks);
            let ok: Vec<Vec<u8>> = out.iter().filter_map(|r| r.as_ref().ok().cloned()).collect();
            // Every Ok frame is one of the originals, in order (the CRC catches the rest)…
            let mut next = 0;
            for frame in &ok {
                let found = payloads[next..].iter().position(|p| p == frame);
                prop_assert!(found.is_some(), "decoded a frame that was never sent");
                next += found.unwrap() + 1;
            }
            // …and every untouched frame is among them.
            for (i, p) in payloads.iter().enumerate() {
                if !touched[i] {
                    prop_assert!(ok.contains(p), "lost untouched frame {}", i);
                }
            }
            let s = dec.stats();
            prop_assert_eq!(s.frames_ok + s.frames_corrupt + s.frames_oversize, out.len() as u64);
        }
    }

    #[test]
    fn truncation_keeps_complete_frames() {
        let payloads: Vec<Vec<u8>> = (0..5).map(payload).collect();
        let stream: Vec<u8> = payloads.iter().flat_map(|p| encode_frame(p)).collect();
        let first3: usize = payloads[..3].iter().map(|p| encode_frame(p).len()).sum();
        let cut = first3 + 5;
        let mut dec = FrameDecoder::new(1024);
        let out = decode_all(&mut dec, &stream[..cut], &[7, 100, 3]);
        let ok: Vec<Vec<u8>> = out.into_iter().map(|r| r.unwrap()).collect();
        assert_eq!(ok, payloads[..3]);
        assert_eq!(dec.pending_bytes(), 5);
    }

    #[test]
    fn oversize_is_dropped_without_buffering() {
        let limit = 100;
        let big = vec![0x55u8; 5000];
        let small = b"small\x00frame".to_vec();
        let mut stream = encode_frame(&small);
        stream.extend(encode_frame(&big));
        stream.extend(encode_frame(&small));
        let mut dec = FrameDecoder::new(limit);
        let mut out = Vec::new();
        let mut max_pending_buffer = 0;
        for chunk in stream.chunks(13) {
            dec.push(chunk, |r| out.push(r.map(|p| p.to_vec())));
            max_pending_buffer = max_pending_buffer.max(dec.buf.capacity());
        }
        assert!(max_pending_buffer <= max_encoded_frame_len(limit));
        assert_eq!(
            out,
            vec![
                Ok(small.clone()),
                Err(FrameError::Oversize { limit }),
                Ok(small)
            ]
        );
        let s = dec.stats();
        assert_eq!(
            (s.frames_ok, s.frames_oversize, s.frames_corrupt),
            (2, 1, 0)
        );
        assert_eq!(s.bytes_discarded, encode_frame(&big).len() as u64 - 1);
        // A zero-heavy payload that slips under the encoded bound is still refused.
        let zeros = vec![0u8; limit + 1];
        let mut out = Vec::new();
        dec.push(&encode_frame(&zeros), |r| out.push(r.map(|p| p.len())));
        assert_eq!(out, vec![Err(FrameError::Oversize { limit })]);
        // Exactly at the limit is fine.
        let mut out = Vec::new();
        dec.push(&encode_frame(&vec![0x55u8; limit]), |r| {
            out.push(r.map(|p| p.len()))
        });
        assert_eq!(out, vec![Ok(limit)]);
    }

    #[test]
    fn garbage_and_empty_frames() {
        let mut dec = FrameDecoder::new(64);
        let mut out = Vec::new();
        dec.push(&[0, 0, 1, 0, 0x05, 1, 2, 0, 3, 2, 0], |r| {
            out.push(r.map(|p| p.to_vec()))
        });
        assert!(out.iter().all(|r| r.is_err()));
        assert_eq!(dec.stats().frames_corrupt, 3);
        // Flip one bit of a good frame: the CRC catches it.
        let mut f = encode_frame(b"hello");
        f[2] ^= 0x10;
        let mut out = Vec::new();
        dec.push(&f, |r| out.push(r.map(|p| p.to_vec())));
        assert_eq!(out, vec![Err(FrameError::BadCrc)]);
    }

    #[test]
    fn envelope_round_trip_and_versions() {
        for (i, m) in crate::wire::tests::sample_messages()
            .into_iter()
            .enumerate()
        {
            let env = Envelope::new(i as u32, m);
            let framed = encode_envelope(&env);
            let mut dec = FrameDecoder::new(1 << 20);
            let mut got = Vec::new();
            dec.push(&framed, |r| got.push(decode_envelope(r.unwrap())));
            assert_eq!(got, vec![Ok(env)]);
        }
        let mut env = Envelope::new(0, Message::ByeV1);
        env.protocol_version = PROTOCOL_VERSION + 1;
        let bytes = postcard::to_allocvec(&env).unwrap();
        assert_eq!(
            decode_envelope(&bytes),
            Err(ProtocolError::NewerVersion {
                found: PROTOCOL_VERSION + 1,
                supported: PROTOCOL_VERSION
            })
        );
        // A newer peer's unknown variant is still reported as a version problem.
        assert!(matches!(
            decode_envelope(&[PROTOCOL_VERSION as u8 + 1, 0, 200]),
            Err(ProtocolError::NewerVersion { found, .. }) if found == PROTOCOL_VERSION + 1
        ));
        assert!(matches!(
            decode_envelope(&[1, 0, 200]),
            Err(ProtocolError::Decode(_))
        ));
        assert_eq!(
            decode_envelope(&[0, 0, 6]),
            Err(ProtocolError::InvalidVersion(0))
        );
        assert_eq!(
            decode_envelope(&[1, 0, 6, 9]),
            Err(ProtocolError::TrailingBytes(1))
        );
        // An older peer's envelope is still read.
        assert_eq!(
            decode_envelope(&[1, 0, 6]),
            Ok(Envelope {
                protocol_version: 1,
                seq: 0,
                message: Message::ByeV1
            })
        );
        let e = ProtocolError::NewerVersion {
            found: 2,
            supported: 1,
        };
        assert!(alloc::format!("{e}").contains("upgrade rhocap"));
    }
}
