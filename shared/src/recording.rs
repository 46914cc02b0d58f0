//! Recording file format (no I/O here: callers read/write the bytes).
//!
//! A recording is a 12-byte header — magic `b"RHOCAPRC"`, u16 LE format version
//! ([`RECORDING_VERSION`]), u16 LE reserved (written 0, ignored on read) — followed by framed
//! envelopes exactly as on the stream ([`crate::framing`]), so a capture can be written by
//! appending received frames and replayed through the same decoder. A file cut short (a crash
//! while recording) loses only its last, incomplete frame.

use core::fmt;

use crate::framing::{FrameDecoder, FrameStats, ProtocolError, decode_envelope};
use crate::wire::Envelope;

pub const RECORDING_MAGIC: [u8; 8] = *b"RHOCAPRC";
pub const RECORDING_VERSION: u16 = 1;
pub const RECORDING_HEADER_LEN: usize = 12;

/// The header to write at the start of a recording.
pub fn recording_header() -> [u8; RECORDING_HEADER_LEN] {
    let mut h = [0u8; RECORDING_HEADER_LEN];
    h[..8].copy_from_slice(&RECORDING_MAGIC);
    h[8..10].copy_from_slice(&RECORDING_VERSION.to_le_bytes());
    h
}

/// Why a recording cannot be replayed at all.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecordingError {
    /// The file does not start with [`RECORDING_MAGIC`].
    NotARecording,
    /// Written by a newer rhocap.
    NewerVersion { found: u16, supported: u16 },
    /// Format version 0 never existed.
    InvalidVersion(u16),
    /// The file ended inside the header (`len` bytes of it present).
    TruncatedHeader { len: usize },
}

impl fmt::Display for RecordingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotARecording => write!(f, "not an rhocap recording (bad magic)"),
            Self::NewerVersion { found, supported } => write!(
                f,
                "recording format version {found} is newer than this build supports ({supported}); upgrade rhocap"
            ),
            Self::InvalidVersion(v) => write!(f, "invalid recording format version {v}"),
            Self::TruncatedHeader { len } => write!(
                f,
                "recording is truncated: {len} of {RECORDING_HEADER_LEN} header bytes"
            ),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for RecordingError {}

/// What a replay found, from [`RecordingDecoder::finish`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RecordingSummary {
    /// Envelopes delivered as `Ok`.
    pub messages_ok: u64,
    /// Intact frames whose payload was not a usable envelope (e.g. newer protocol).
    pub messages_undecodable: u64,
    /// Frame-level counters (corrupt, oversize, bytes discarded).
    pub frames: FrameStats,
    /// Bytes of an incomplete last frame: > 0 means the file was cut mid-frame.
    pub truncated_bytes: usize,
}

/// Incremental recording reader: header check, then the stream decoder.
#[derive(Debug)]
pub struct RecordingDecoder {
    header: [u8; RECORDING_HEADER_LEN],
    header_len: usize,
    error: Option<RecordingError>,
    frames: FrameDecoder,
    messages_ok: u64,
    messages_undecodable: u64,
}

impl RecordingDecoder {
    /// `max_frame_bytes` as for [`FrameDecoder::new`].
    pub fn new(max_frame_bytes: usize) -> Self {
        Self {
            header: [0; RECORDING_HEADER_LEN],
            header_len: 0,
            error: None,
            frames: FrameDecoder::new(max_frame_bytes),
            messages_ok: 0,
            messages_undecodable: 0,
        }
    }

    /// Feeds file bytes in any chunking. The header is checked first (bad magic is reported
    /// as soon as the first wrong byte arrives); after a header error every call returns it
    /// again. Each complete frame is decoded and handed to `on_message`; damaged frames come
    /// as `Err(ProtocolError::Frame(_))` and replay continues after them.
    pub fn push(
        &mut self,
        bytes: &[u8],
        mut on_message: impl FnMut(Result<Envelope, ProtocolError>),
    ) -> Result<(), RecordingError> {
        if let Some(e) = self.error {
            return Err(e);
        }
        let mut rest = bytes;
        if self.header_len < RECORDING_HEADER_LEN {
            let n = rest.len().min(RECORDING_HEADER_LEN - self.header_len);
            self.header[self.header_len..self.header_len + n].copy_from_slice(&rest[..n]);
            self.header_len += n;
            rest = &rest[n..];
            if let Err(e) = self.check_header() {
                self.error = Some(e);
                return Err(e);
            }
        }
        let (ok, bad) = (&mut self.messages_ok, &mut self.messages_undecodable);
        self.frames.push(rest, |frame| match frame {
            Ok(payload) => {
                let msg = decode_envelope(payload);
                if msg.is_ok() {
                    *ok += 1;
                } else {
                    *bad += 1;
                }
                on_message(msg);
            }
            Err(e) => on_message(Err(ProtocolError::Frame(e))),
        });
        Ok(())
    }

    fn check_header(&self) -> Result<(), RecordingError> {
        let magic_len = self.header_len.min(RECORDING_MAGIC.len());
        if self.header[..magic_len] != RECORDING_MAGIC[..magic_len] {
            return Err(RecordingError::NotARecording);
        }
        if self.header_len == RECORDING_HEADER_LEN {
            let version = u16::from_le_bytes([self.header[8], self.header[9]]);
            if version > RECORDING_VERSION {
                return Err(RecordingError::NewerVersion {
                    found: version,
                    supported: RECORDING_VERSION,
                });
            }
            if version == 0 {
                return Err(RecordingError::InvalidVersion(version));
            }
        }
        Ok(())
    }

    /// Ends the replay at end of file. A cut mid-frame is not an error (every complete frame
    /// before it was delivered) but shows as `truncated_bytes > 0`; a file ending inside the
    /// header is [`RecordingError::TruncatedHeader`].
    pub fn finish(self) -> Result<RecordingSummary, RecordingError> {
        if let Some(e) = self.error {
            return Err(e);
        }
        if self.header_len < RECORDING_HEADER_LEN {
            return Err(RecordingError::TruncatedHeader {
                len: self.header_len,
            });
        }
        Ok(RecordingSummary {
            messages_ok: self.messages_ok,
            messages_undecodable: self.messages_undecodable,
            frames: self.frames.stats(),
            truncated_bytes: self.frames.pending_bytes(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framing::encode_envelope;
    use alloc::format;
    use alloc::vec::Vec;

    fn replay(
        file: &[u8],
        chunk: usize,
    ) -> (
        Vec<Result<Envelope, ProtocolError>>,
        Result<RecordingSummary, RecordingError>,
    ) {
        let mut dec = RecordingDecoder::new(1 << 16);
        let mut out = Vec::new();
        for c in file.chunks(chunk.max(1)) {
            if dec.push(c, |m| out.push(m)).is_err() {
                break;
            }
        }
        (out, dec.finish())
    }

    #[test]
    fn truncated_at_every_offset() {
        let envelopes: Vec<Envelope> = crate::wire::tests::sample_messages()
            .into_iter()
            .enumerate()
            .map(|(i, m)| Envelope::new(i as u32, m))
            .collect();
        let mut file = recording_header().to_vec();
        let mut ends = Vec::new(); // file offset just after each frame's delimiter
        for env in &envelopes {
            file.extend(encode_envelope(env));
            ends.push(file.len());
        }
        for cut in 0..=file.len() {
            for chunk in [1, 5, 64, file.len()] {
                let (out, summary) = replay(&file[..cut], chunk);
                if cut < RECORDING_HEADER_LEN {
                    assert!(out.is_empty());
                    assert_eq!(summary, Err(RecordingError::TruncatedHeader { len: cut }));
                    continue;
                }
                let complete = ends.iter().filter(|&&e| e <= cut).count();
                let boundary = if complete == 0 {
                    RECORDING_HEADER_LEN
                } else {
                    ends[complete - 1]
                };
                let got: Vec<Envelope> = out.into_iter().map(|m| m.unwrap()).collect();
                assert_eq!(got, envelopes[..complete], "cut at {cut}");
                let s = summary.unwrap();
                assert_eq!(s.truncated_bytes, cut - boundary, "cut at {cut}");
                assert_eq!(s.messages_ok, complete as u64);
                assert_eq!(s.frames.frames_corrupt, 0);
            }
        }
    }

    #[test]
    fn newer_version_refused() {
        let mut file = recording_header().to_vec();
        file[8..10].copy_from_slice(&7u16.to_le_bytes());
        file.extend(encode_envelope(&Envelope::new(
            0,
            crate::wire::Message::ByeV1,
        )));
        let (out, summary) = replay(&file, 3);
        assert!(out.is_empty());
        let e = summary.unwrap_err();
        assert_eq!(
            e,
            RecordingError::NewerVersion {
                found: 7,
                supported: 1
            }
        );
        assert_eq!(
            format!("{e}"),
            "recording format version 7 is newer than this build supports (1); upgrade rhocap"
        );
        file[8..10].copy_from_slice(&0u16.to_le_bytes());
        assert_eq!(replay(&file, 100).1, Err(RecordingError::InvalidVersion(0)));
    }

    #[test]
    fn bad_magic_refused_early() {
        let mut dec = RecordingDecoder::new(1024);
        assert_eq!(dec.push(b"RHO", |_| {}), Ok(()));
        assert_eq!(dec.push(b"X", |_| {}), Err(RecordingError::NotARecording));
        assert_eq!(
            dec.push(b"anything", |_| {}),
            Err(RecordingError::NotARecording)
        );
        assert_eq!(dec.finish(), Err(RecordingError::NotARecording));
        assert_eq!(
            replay(b"\x89PNG\r\n\x1a\n....", 4).1,
            Err(RecordingError::NotARecording)
        );
        // A header alone is an empty, complete recording.
        let s = replay(&recording_header(), 1).1.unwrap();
        assert_eq!((s.messages_ok, s.truncated_bytes), (0, 0));
    }

    #[test]
    fn damaged_frame_in_recording_is_skipped() {
        let a = Envelope::new(0, crate::wire::Message::ByeV1);
        let mut file = recording_header().to_vec();
        let mut bad = encode_envelope(&a);
        bad[1] ^= 0x40;
        file.extend(bad);
        file.extend(encode_envelope(&a));
        let (out, s) = replay(&file, 2);
        assert_eq!(out.len(), 2);
        assert!(matches!(out[0], Err(ProtocolError::Frame(_))));
        assert_eq!(out[1], Ok(a));
        let s = s.unwrap();
        assert_eq!((s.messages_ok, s.frames.frames_corrupt), (1, 1));
    }
}
