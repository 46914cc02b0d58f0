//! The host's end of the agent's link: a TCP listener or a serial device,
//! read on a thread of its own and decoded into envelopes.
//!
//! Network input is untrusted: damaged frames are counted and skipped (the
//! framing resynchronises at the next delimiter), frames over the size
//! limit are refused before they are buffered, and undecodable payloads are
//! counted — nothing here panics on what arrives. Decoded envelopes go to
//! the pipeline through a bounded channel, so a host slower than the link
//! stops reading and the back-pressure reaches the agent (which then drops
//! observation frames rather than the host growing without bound).

use rhocap_shared::framing::{FrameDecoder, FrameError, decode_envelope, encode_frame};
use rhocap_shared::recording::recording_header;
use rhocap_shared::wire::{Envelope, LinkStatsV1, Message};
use serde::Serialize;
use std::io::{Read, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Envelopes waiting for the pipeline (a few frames: the back-pressure point).
pub const CHANNEL_DEPTH: usize = 8;

/// What the link saw, for the log, `live.json` and the report.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LinkCounters {
    pub connections: u64,
    pub messages: u64,
    /// Frames whose COBS or CRC was wrong (damaged on the line).
    pub frames_corrupt: u64,
    /// Frames over `--max-frame-mib`, refused unbuffered.
    pub frames_oversize: u64,
    /// Intact frames that were not a message of this protocol.
    pub messages_undecodable: u64,
    /// Messages missing by sequence number (lost on the link).
    pub messages_missing: u64,
    /// Connections that ended inside a frame.
    pub connections_cut_mid_frame: u64,
    pub agent_name: Option<String>,
    /// The agent's latest counters (its drops).
    pub agent: Option<LinkStatsV1>,
    /// Errors the agent reported (a lost camera).
    pub agent_errors: Vec<String>,
    /// Messages recorded to `--record`.
    pub recorded_messages: u64,
    pub warnings: Vec<String>,
    /// How the stream ended.
    pub ended: Option<String>,
}

/// Bytes → envelopes, counting what is wrong; optionally recording every
/// intact frame as it came.
pub struct StreamDecoder {
    frames: FrameDecoder,
    max_frame_bytes: usize,
    last_seq: Option<u32>,
    recorder: Option<(PathBuf, std::io::BufWriter<std::fs::File>)>,
    warned_version: bool,
}

impl std::fmt::Debug for StreamDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamDecoder").finish_non_exhaustive()
    }
}

impl StreamDecoder {
    pub fn new(max_frame_bytes: usize) -> Self {
        Self {
            frames: FrameDecoder::new(max_frame_bytes),
            max_frame_bytes,
            last_seq: None,
            recorder: None,
            warned_version: false,
        }
    }

    /// Records every intact frame to `path` (a recording `rhocap
    /// reconstruct` replays).
    pub fn record_to(&mut self, path: &Path) -> std::io::Result<()> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        out.write_all(&recording_header())?;
        self.recorder = Some((path.to_owned(), out));
        Ok(())
    }

    /// Decodes bytes in any chunking; each envelope goes to `on_message`.
    pub fn feed(
        &mut self,
        bytes: &[u8],
        counters: &mut LinkCounters,
        mut on_message: impl FnMut(Envelope),
    ) {
        let (last_seq, recorder, warned) = (
            &mut self.last_seq,
            &mut self.recorder,
            &mut self.warned_version,
        );
        self.frames.push(bytes, |frame| match frame {
            Ok(payload) => match decode_envelope(payload) {
                Ok(env) => {
                    counters.messages += 1;
                    if let Some(last) = *last_seq
                        && env.seq > last.wrapping_add(1)
                    {
                        counters.messages_missing += u64::from(env.seq - last - 1);
                    }
                    *last_seq = Some(env.seq);
                    if let Some((path, out)) = recorder {
                        match out.write_all(&encode_frame(payload)) {
                            Ok(()) => counters.recorded_messages += 1,
                            Err(e) => {
                                counters
                                    .warnings
                                    .push(format!("{}: recording stopped: {e}", path.display()));
                                *recorder = None;
                            }
                        }
                    }
                    on_message(env);
                }
                Err(e) => {
                    counters.messages_undecodable += 1;
                    if !*warned {
                        *warned = true;
                        counters.warnings.push(format!("undecodable message: {e}"));
                    }
                }
            },
            Err(FrameError::Oversize { .. }) => counters.frames_oversize += 1,
            Err(_) => counters.frames_corrupt += 1,
        });
    }

    /// A connection ended: a partial frame is dropped (and counted), the
    /// next connection starts clean.
    pub fn end_connection(&mut self, counters: &mut LinkCounters) {
        if self.frames.pending_bytes() > 0 {
            counters.connections_cut_mid_frame += 1;
        }
        self.frames = FrameDecoder::new(self.max_frame_bytes);
    }

    /// Flushes the recording.
    pub fn finish(&mut self, counters: &mut LinkCounters) {
        if let Some((path, out)) = &mut self.recorder
            && let Err(e) = out.flush()
        {
            counters
                .warnings
                .push(format!("{}: recording incomplete: {e}", path.display()));
        }
    }
}

/// What the receiving thread hands the pipeline.
#[derive(Debug)]
pub enum LinkEvent {
    Message(Box<Envelope>),
    /// A connection ended without a goodbye; the agent may reconnect.
    Closed(String),
}

/// Where the stream comes from.
#[derive(Debug)]
pub enum LinkInput {
    Tcp(TcpListener),
    Serial { path: String, baud: u32 },
}

impl LinkInput {
    pub fn describe(&self) -> String {
        match self {
            Self::Tcp(l) => format!(
                "tcp:{}",
                l.local_addr().map(|a| a.to_string()).unwrap_or_default()
            ),
            Self::Serial { path, baud } => format!("serial:{path}@{baud}"),
        }
    }
}

/// Reads connection after connection until the agent says goodbye, `stop`
/// is set, or the pipeline hangs up.
pub fn receive(
    input: LinkInput,
    mut decoder: StreamDecoder,
    tx: SyncSender<LinkEvent>,
    counters: Arc<Mutex<LinkCounters>>,
    stop: Arc<AtomicBool>,
) {
    let mut buf = vec![0u8; 1 << 16];
    let mut backoff = Duration::from_millis(20);
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let (mut reader, peer): (Box<dyn Read>, String) = match &input {
            LinkInput::Tcp(listener) => match listener.accept() {
                Ok((s, peer)) => {
                    // Short timeouts let the thread notice Ctrl-C.
                    let ok = s.set_nonblocking(false).is_ok()
                        && s.set_read_timeout(Some(Duration::from_millis(200))).is_ok();
                    if !ok {
                        continue;
                    }
                    (Box::new(s), peer.to_string())
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Err(e) => {
                    counters
                        .lock()
                        .unwrap()
                        .warnings
                        .push(format!("accept: {e}"));
                    std::thread::sleep(Duration::from_millis(100));
                    continue;
                }
            },
            LinkInput::Serial { path, baud } => {
                match serialport::new(path, *baud)
                    .timeout(Duration::from_millis(200))
                    .open_native()
                {
                    Ok(p) => {
                        backoff = Duration::from_millis(20);
                        (Box::new(p), path.clone())
                    }
                    Err(e) => {
                        let mut c = counters.lock().unwrap();
                        let w = format!("serial:{path}: {e}; retrying");
                        if c.warnings.last() != Some(&w) {
                            eprintln!("rhocap live: {w}");
                            c.warnings.push(w);
                        }
                        drop(c);
                        std::thread::sleep(backoff);
                        backoff = (backoff * 2).min(Duration::from_secs(1));
                        continue;
                    }
                }
            }
        };
        counters.lock().unwrap().connections += 1;
        eprintln!("rhocap live: agent connected ({peer})");
        let mut said_bye = false;
        let mut hung_up = false;
        let why = loop {
            if stop.load(Ordering::Relaxed) {
                break "stopped".to_string();
            }
            let n = match reader.read(&mut buf) {
                Ok(0) => break "closed by the agent".to_string(),
                Ok(n) => n,
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock
                            | std::io::ErrorKind::TimedOut
                            | std::io::ErrorKind::Interrupted
                    ) =>
                {
                    continue;
                }
                Err(e) => break e.to_string(),
            };
            let mut envelopes = Vec::new();
            decoder.feed(&buf[..n], &mut counters.lock().unwrap(), |env| {
                envelopes.push(env)
            });
            for env in envelopes {
                said_bye |= env.message == Message::ByeV1;
                // Blocks while the pipeline is busy: the back-pressure.
                if tx.send(LinkEvent::Message(Box::new(env))).is_err() {
                    hung_up = true;
                }
                if said_bye || hung_up {
                    break;
                }
            }
            if said_bye || hung_up {
                break String::new();
            }
        };
        let mut c = counters.lock().unwrap();
        decoder.end_connection(&mut c);
        if said_bye || hung_up || stop.load(Ordering::Relaxed) {
            decoder.finish(&mut c);
            return;
        }
        drop(c);
        if tx
            .send(LinkEvent::Closed(format!("{peer}: {why}")))
            .is_err()
        {
            break;
        }
    }
    decoder.finish(&mut counters.lock().unwrap());
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_shared::framing::encode_envelope;

    fn messages(n: u32) -> Vec<u8> {
        (0..n)
            .flat_map(|i| encode_envelope(&Envelope::new(i, Message::ByeV1)))
            .collect()
    }

    #[test]
    fn garbage_never_panics_and_is_counted() {
        // A deterministic xorshift: every byte value, every frame length.
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut noise = vec![0u8; 200_000];
        for b in &mut noise {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            *b = (x >> 24) as u8;
        }
        let mut d = StreamDecoder::new(1 << 10);
        let mut c = LinkCounters::default();
        let mut got = 0;
        for chunk in noise.chunks(997) {
            d.feed(chunk, &mut c, |_| got += 1);
        }
        assert!(c.frames_corrupt > 100, "{c:?}");
        // After the noise, a clean message still comes through.
        d.feed(&[0], &mut c, |_| {});
        let before = got;
        d.feed(&messages(1), &mut c, |_| got += 1);
        assert_eq!(got, before + 1);
    }

    #[test]
    fn oversize_frames_are_refused_and_gaps_counted() {
        let mut d = StreamDecoder::new(64);
        let mut c = LinkCounters::default();
        let big = Envelope::new(
            0,
            Message::ErrorV1(rhocap_shared::wire::WireError {
                code: rhocap_shared::wire::ErrorCode::Internal,
                detail: "x".repeat(1000),
            }),
        );
        let mut bytes = encode_envelope(&big);
        bytes.extend(encode_envelope(&Envelope::new(1, Message::ByeV1)));
        bytes.extend(encode_envelope(&Envelope::new(5, Message::ByeV1)));
        let mut seqs = Vec::new();
        d.feed(&bytes, &mut c, |e| seqs.push(e.seq));
        assert_eq!(seqs, [1, 5]);
        assert_eq!((c.frames_oversize, c.messages_missing), (1, 3));
    }

    #[test]
    fn a_connection_cut_mid_frame_is_counted_and_the_next_starts_clean() {
        let mut d = StreamDecoder::new(1 << 10);
        let mut c = LinkCounters::default();
        let bytes = messages(3);
        let mut n = 0;
        d.feed(&bytes[..bytes.len() - 3], &mut c, |_| n += 1);
        d.end_connection(&mut c);
        d.feed(&messages(2), &mut c, |_| n += 1);
        assert_eq!(n, 4);
        assert_eq!((c.connections_cut_mid_frame, c.frames_corrupt), (1, 0));
    }

    #[test]
    fn what_is_received_is_recorded_as_a_replayable_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("live.rhorec");
        let mut d = StreamDecoder::new(1 << 10);
        let mut c = LinkCounters::default();
        d.record_to(&path).unwrap();
        let mut bytes = messages(2);
        bytes.insert(3, 0x55); // damage the first frame
        d.feed(&bytes, &mut c, |_| {});
        d.finish(&mut c);
        assert_eq!(c.recorded_messages, 1);
        let file = std::fs::read(&path).unwrap();
        let mut r = rhocap_shared::recording::RecordingDecoder::new(1 << 10);
        let mut got = Vec::new();
        r.push(&file, |m| got.push(m.unwrap().seq)).unwrap();
        assert_eq!(got, [1]);
    }
}
