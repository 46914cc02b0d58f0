//! The host's end of the agent's link: a TCP listener or a serial device,
//! read on threads of its own and decoded into envelopes.
//!
//! Network input is untrusted: damaged frames are counted and skipped (the
//! framing resynchronises at the next delimiter), frames over the size
//! limit are refused before they are buffered, and undecodable payloads are
//! counted — nothing here panics on what arrives. Decoded envelopes go to
//! the pipeline through a bounded channel, so a host slower than the link
//! stops reading and the back-pressure reaches the agent (which then drops
//! observation frames rather than the host growing without bound).
//!
//! The session has one owner. With a link key (`--key`), every connection
//! must complete the Noise handshake of [`rhocap_shared::secure`] and is
//! read as encrypted records; without one (loopback, or serial, only) it is
//! read as it comes. Either way a TCP connection is *admitted* only once its
//! hello has arrived, within [`HANDSHAKE_DEADLINE`], on a thread of its own
//! (at most [`MAX_PENDING_CONNECTIONS`] at once; a new one evicts the one
//! that has waited longest), so clients that connect and say nothing never
//! hold the agent up: to keep its connection out they would have to open
//! that many connections during its handshake. The first hello's session id
//! owns the session; the owner's reconnect replaces its old connection
//! (which may be half-open), and a connection or hello with another id is a
//! stranger's: refused and counted, nothing of it reaches the session.

use rhocap_shared::framing::{
    FrameDecoder, FrameError, ProtocolError, decode_envelope, encode_frame,
};
use rhocap_shared::recording::recording_header;
use rhocap_shared::secure::{Channel, LinkKey, MAX_RECORD_BYTES, Record, parse_record, respond};
use rhocap_shared::wire::{Envelope, HelloV2, LinkStatsV1, Message};
use serde::Serialize;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{RecvTimeoutError, SyncSender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Envelopes waiting for the pipeline (a few frames: the back-pressure point).
pub const CHANNEL_DEPTH: usize = 8;
/// A TCP connection's time to authenticate and say hello.
pub const HANDSHAKE_DEADLINE: Duration = Duration::from_secs(5);
/// Connections in their handshake at once; beyond, the oldest is closed.
pub const MAX_PENDING_CONNECTIONS: usize = 64;
/// Plaintext a connection may send before its hello.
const MAX_BYTES_BEFORE_HELLO: usize = 64 << 10;
/// Characters kept of a peer's name and of each error it reports.
pub const MAX_PEER_NAME_CHARS: usize = 64;
pub const MAX_PEER_ERROR_CHARS: usize = 512;
/// Errors the agent reported that are kept (the rest are counted).
pub const MAX_AGENT_ERRORS: usize = 32;
/// Warnings kept (the rest are counted).
pub const MAX_WARNINGS: usize = 100;
/// A jump in sequence numbers beyond this is a reset, not a count of lost messages.
const MAX_PLAUSIBLE_GAP: u32 = 1 << 20;

/// What the link saw, for the log, `live.json` and the report.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LinkCounters {
    /// The agent's connections admitted into the session.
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
    /// Sequence numbers that went back or jumped implausibly far (not counted as missing).
    pub sequence_resets: u64,
    /// Connections that ended inside a frame.
    pub connections_cut_mid_frame: u64,
    /// Whether the link is authenticated and encrypted (`--key`).
    pub encrypted: bool,
    /// The session's owner: the first hello's session id (none from a protocol-2 agent).
    pub session_id: Option<u64>,
    /// Connections refused: the Noise handshake failed (no key, another key, not Noise).
    pub handshakes_failed: u64,
    /// Connections refused: no hello within the deadline, or something else first.
    pub connections_without_hello: u64,
    /// Connections in their handshake closed to make room for a newer one.
    pub connections_evicted: u64,
    /// Connections refused: another agent session's hello.
    pub strangers_refused: u64,
    /// Messages refused on a line (serial) after another session's hello.
    pub stranger_messages: u64,
    /// Encrypted records refused: damaged, not decrypting, replayed, or before a handshake.
    pub records_rejected: u64,
    /// Connections of the owner replaced by its newer one (the old was likely half-open).
    pub connections_replaced: u64,
    /// Connections of the owner that passed their handshake after a newer
    /// one had joined (both were accepted at once): closed, never replacing it.
    pub connections_stale: u64,
    /// The agent's name (control characters removed, shortened).
    pub agent_name: Option<String>,
    /// The agent's latest counters (its drops).
    pub agent: Option<LinkStatsV1>,
    /// Errors the agent reported (a lost camera), cleaned like the name.
    pub agent_errors: Vec<String>,
    /// Errors beyond [`MAX_AGENT_ERRORS`], counted only.
    pub agent_errors_dropped: u64,
    /// Messages recorded to `--record`.
    pub recorded_messages: u64,
    /// What the assembler let go to stay bounded (poses and light frames
    /// beyond its caps, warnings beyond its list).
    pub assembler_drops: crate::ingest::assembler::AssemblerDrops,
    pub warnings: Vec<String>,
    /// Warnings beyond [`MAX_WARNINGS`], counted only.
    pub warnings_dropped: u64,
    /// How the stream ended.
    pub ended: Option<String>,
}

impl LinkCounters {
    /// Keeps the first [`MAX_WARNINGS`] warnings and counts the rest.
    pub fn warn(&mut self, w: String) {
        if self.warnings.len() < MAX_WARNINGS {
            self.warnings.push(w);
        } else {
            self.warnings_dropped += 1;
        }
    }

    /// An error the agent reported: cleaned, kept up to [`MAX_AGENT_ERRORS`].
    pub fn agent_error(&mut self, e: &str) -> Option<String> {
        if self.agent_errors.len() >= MAX_AGENT_ERRORS {
            self.agent_errors_dropped += 1;
            return None;
        }
        let e = peer_text(e, MAX_PEER_ERROR_CHARS);
        self.agent_errors.push(e.clone());
        Some(e)
    }
}

/// A peer's text made safe for a terminal and a file: control characters
/// (escape sequences, newlines) become spaces, and it is cut at `max_chars`.
pub fn peer_text(s: &str, max_chars: usize) -> String {
    let mut out: String = s
        .chars()
        .take(max_chars)
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect();
    if s.chars().nth(max_chars).is_some() {
        out.push('…');
    }
    out
}

/// Bytes → envelopes, counting what is wrong; the session's gate (only its
/// owner's messages pass); optionally recording every message that passes.
pub struct StreamDecoder {
    frames: FrameDecoder,
    max_frame_bytes: usize,
    last_seq: Option<u32>,
    recorder: Option<(PathBuf, std::io::BufWriter<std::fs::File>)>,
    warned_version: bool,
    /// The owner's session id, once a hello has named it.
    owner: Option<Option<u64>>,
    /// A stranger's hello came last on this connection: drop until the owner's.
    refusing: bool,
    /// The sequence number of the newest connection's hello: the agent
    /// numbers what it writes across connections, so it orders them.
    newest_hello_seq: Option<u32>,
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
            owner: None,
            refusing: false,
            newest_hello_seq: None,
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

    /// Whether `hello` belongs to the session (the first one makes its owner).
    pub fn admits(&mut self, hello: &HelloV2, counters: &mut LinkCounters) -> bool {
        match self.owner {
            None => {
                self.owner = Some(hello.session_id);
                counters.session_id = hello.session_id;
                true
            }
            Some(owner) => owner == hello.session_id,
        }
    }

    /// Decodes bytes in any chunking; each envelope of the session's owner
    /// goes to `on_message`.
    pub fn feed(
        &mut self,
        bytes: &[u8],
        counters: &mut LinkCounters,
        mut on_message: impl FnMut(Envelope),
    ) {
        let mut decoded = Vec::new();
        let warned = &mut self.warned_version;
        // Frames are megabytes: their bytes are kept only to be recorded.
        let recording = self.recorder.is_some();
        self.frames.push(bytes, |frame| match frame {
            Ok(payload) => match decode_envelope(payload) {
                Ok(env) => decoded.push((env, recording.then(|| payload.to_vec()))),
                Err(e) => {
                    counters.messages_undecodable += 1;
                    if !*warned {
                        *warned = true;
                        counters.warn(format!("undecodable message: {}", describe(&e)));
                    }
                }
            },
            Err(FrameError::Oversize { .. }) => counters.frames_oversize += 1,
            Err(_) => counters.frames_corrupt += 1,
        });
        for (env, payload) in decoded {
            if let Some(hello) = env.message.hello() {
                self.refusing = !self.admits(&hello, counters);
                if self.refusing {
                    counters.warn(format!(
                        "refused another agent session's hello ({}, session {})",
                        peer_text(&hello.agent_name, MAX_PEER_NAME_CHARS),
                        session_name(hello.session_id)
                    ));
                }
            }
            if self.refusing {
                counters.stranger_messages += 1;
                continue;
            }
            counters.messages += 1;
            if let Some(last) = self.last_seq {
                let gap = env.seq.wrapping_sub(last).wrapping_sub(1);
                if env.seq <= last || gap > MAX_PLAUSIBLE_GAP {
                    counters.sequence_resets += 1;
                } else {
                    counters.messages_missing += u64::from(gap);
                }
            }
            self.last_seq = Some(env.seq);
            if let (Some((path, out)), Some(payload)) = (&mut self.recorder, &payload) {
                match out.write_all(&encode_frame(payload)) {
                    Ok(()) => counters.recorded_messages += 1,
                    Err(e) => {
                        counters.warn(format!("{}: recording stopped: {e}", path.display()));
                        self.recorder = None;
                    }
                }
            }
            on_message(env);
        }
    }

    /// Whether a connection whose hello has sequence number `seq` is newer
    /// than every one taken so far (and if so it is now the newest). Two
    /// connections accepted together finish their handshakes in either
    /// order; the older must not replace the newer.
    pub fn is_newest_connection(&mut self, seq: u32) -> bool {
        let newer = self
            .newest_hello_seq
            .is_none_or(|n| (seq.wrapping_sub(n) as i32) > 0);
        if newer {
            self.newest_hello_seq = Some(seq);
        }
        newer
    }

    /// A connection ended: a partial frame is dropped (and counted), the
    /// next connection starts clean.
    pub fn end_connection(&mut self, counters: &mut LinkCounters) {
        if self.frames.pending_bytes() > 0 {
            counters.connections_cut_mid_frame += 1;
        }
        self.frames = FrameDecoder::new(self.max_frame_bytes);
        self.refusing = false;
    }

    /// Flushes the recording.
    pub fn finish(&mut self, counters: &mut LinkCounters) {
        if let Some((path, out)) = &mut self.recorder
            && let Err(e) = out.flush()
        {
            counters.warn(format!("{}: recording incomplete: {e}", path.display()));
        }
    }
}

/// A protocol error as a line: short, whatever the peer put in it.
fn describe(e: &ProtocolError) -> String {
    peer_text(&e.to_string(), MAX_PEER_ERROR_CHARS)
}

fn session_name(id: Option<u64>) -> String {
    id.map_or_else(|| "without id".into(), |id| format!("{id:016x}"))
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

/// One connection's bytes as the plaintext message stream: opened from
/// encrypted records when the link has a key, as they come otherwise.
struct Conn {
    peer: String,
    io: Box<dyn Read + Send>,
    /// For the handshake's reply.
    back: Box<dyn Write + Send>,
    secure: Option<Secure>,
    /// Bytes read from it so far.
    received: u64,
}

struct Secure {
    key: LinkKey,
    records: FrameDecoder,
    channel: Option<Channel>,
    /// Handshakes on this connection that did not authenticate.
    failed: u64,
}

fn transient(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::Interrupted
    )
}

impl Conn {
    fn new(
        peer: String,
        io: Box<dyn Read + Send>,
        back: Box<dyn Write + Send>,
        key: Option<&LinkKey>,
    ) -> Self {
        Self {
            peer,
            io,
            back,
            received: 0,
            secure: key.map(|k| Secure {
                key: k.clone(),
                records: FrameDecoder::new(MAX_RECORD_BYTES),
                channel: None,
                failed: 0,
            }),
        }
    }

    /// One read (up to the stream's read timeout): the plaintext that
    /// arrived goes to `out`. `Ok(false)`: the connection ended.
    fn read_some(
        &mut self,
        buf: &mut [u8],
        out: &mut Vec<u8>,
        counters: &Mutex<LinkCounters>,
    ) -> std::io::Result<bool> {
        let n = match self.io.read(buf) {
            Ok(0) => return Ok(false),
            Ok(n) => n,
            Err(e) if transient(&e) => return Ok(true),
            Err(e) => return Err(e),
        };
        self.received += n as u64;
        let Some(s) = &mut self.secure else {
            out.extend_from_slice(&buf[..n]);
            return Ok(true);
        };
        let (mut replies, mut rejected) = (Vec::new(), 0u64);
        let Secure {
            key,
            records,
            channel,
            failed,
        } = s;
        records.push(&buf[..n], |record| {
            let Ok(payload) = record else {
                rejected += 1;
                return;
            };
            match parse_record(payload) {
                // The agent's (re)connection: on a serial line it comes mid-stream.
                Ok(Record::Init(_)) => match respond(key, payload) {
                    Ok((c, reply)) => {
                        *channel = Some(c);
                        replies.push(reply);
                    }
                    Err(_) => *failed += 1,
                },
                Ok(Record::Data { .. }) => match channel.as_mut().map(|c| c.open(payload)) {
                    Some(Ok(plain)) => out.extend_from_slice(&plain),
                    _ => rejected += 1,
                },
                _ => rejected += 1,
            }
        });
        if rejected > 0 {
            counters.lock().unwrap().records_rejected += rejected;
        }
        for r in replies {
            self.back.write_all(&r)?;
            self.back.flush()?;
        }
        Ok(true)
    }

    fn authenticated(&self) -> bool {
        self.secure.as_ref().is_none_or(|s| s.channel.is_some())
    }

    /// Why a connection that ended (or ran out of time) before its hello is
    /// refused: it sent something, but never authenticated; or it said nothing.
    fn refusal(&self, nothing: &str) -> Refusal {
        if self.authenticated() || self.received == 0 {
            Refusal::NoHello(nothing.into())
        } else {
            Refusal::HandshakeFailed
        }
    }
}

/// A connection past its handshake and hello, for the session.
struct Admitted {
    conn: Conn,
    hello: HelloV2,
    /// The hello envelope's sequence number (orders the agent's connections).
    hello_seq: u32,
    /// Everything it sent so far (the hello included), for the decoder.
    plaintext: Vec<u8>,
}

/// Why a connection was not admitted.
enum Refusal {
    HandshakeFailed,
    NoHello(String),
    /// Closed to make room (counted when it was chosen).
    Evicted,
}

/// Reads a connection until its hello (authenticating first with a key),
/// within [`HANDSHAKE_DEADLINE`].
fn admit(
    conn: &mut Conn,
    counters: &Mutex<LinkCounters>,
    stop: &AtomicBool,
    evicted: &AtomicBool,
) -> Result<(HelloV2, u32, Vec<u8>), Refusal> {
    let t0 = Instant::now();
    let mut probe = FrameDecoder::new(MAX_BYTES_BEFORE_HELLO);
    let mut plaintext = Vec::new();
    let mut buf = vec![0u8; 1 << 14];
    let mut first: Option<Result<Envelope, String>> = None;
    loop {
        if evicted.load(Ordering::SeqCst) {
            return Err(Refusal::Evicted);
        }
        if t0.elapsed() >= HANDSHAKE_DEADLINE || stop.load(Ordering::Relaxed) {
            return Err(conn.refusal(&format!("no hello within {HANDSHAKE_DEADLINE:?}")));
        }
        let before = plaintext.len();
        match conn.read_some(&mut buf, &mut plaintext, counters) {
            Ok(true) => {}
            Ok(false) => return Err(conn.refusal("closed before its hello")),
            Err(e) => return Err(Refusal::NoHello(e.to_string())),
        }
        if conn.secure.as_ref().is_some_and(|s| s.failed > 0) {
            return Err(Refusal::HandshakeFailed);
        }
        probe.push(&plaintext[before..], |f| {
            if first.is_none() {
                first = Some(match f {
                    Ok(p) => decode_envelope(p).map_err(|e| describe(&e)),
                    Err(e) => Err(e.to_string()),
                });
            }
        });
        match first.take() {
            None if plaintext.len() > MAX_BYTES_BEFORE_HELLO => {
                return Err(Refusal::NoHello("no hello in its first 64 KiB".into()));
            }
            None => {}
            Some(Ok(env)) => {
                return match env.message.hello() {
                    Some(hello) => Ok((hello, env.seq, plaintext)),
                    None => Err(Refusal::NoHello("its first message was not a hello".into())),
                };
            }
            Some(Err(e)) => return Err(Refusal::NoHello(format!("its first frame: {e}"))),
        }
    }
}

/// Connections in their handshake, oldest first, each with its accept
/// number and eviction flag.
type Pending = Mutex<VecDeque<(u64, Arc<AtomicBool>)>>;

/// Accepts TCP connections and admits each on a thread of its own.
fn accept_loop(
    listener: TcpListener,
    key: Option<LinkKey>,
    admitted: SyncSender<Admitted>,
    counters: Arc<Mutex<LinkCounters>>,
    stop: Arc<AtomicBool>,
    session_over: Arc<AtomicBool>,
) {
    let pending: Arc<Pending> = Arc::default();
    let mut next_id = 0u64;
    while !(stop.load(Ordering::Relaxed) || session_over.load(Ordering::Relaxed)) {
        let (s, peer) = match listener.accept() {
            Ok(c) => c,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            Err(e) => {
                counters.lock().unwrap().warn(format!("accept: {e}"));
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
        };
        let Some(conn) = tcp_conn(s, peer.to_string(), key.as_ref()) else {
            continue;
        };
        let (id, evicted) = (next_id, Arc::new(AtomicBool::new(false)));
        next_id += 1;
        {
            let mut p = pending.lock().unwrap();
            if p.len() >= MAX_PENDING_CONNECTIONS
                && let Some((_, oldest)) = p.pop_front()
            {
                oldest.store(true, Ordering::SeqCst);
                counters.lock().unwrap().connections_evicted += 1;
            }
            p.push_back((id, evicted.clone()));
        }
        let (waiting, admitted, counters, stop) = (
            pending.clone(),
            admitted.clone(),
            counters.clone(),
            stop.clone(),
        );
        let forget = move |pending: &Pending| {
            pending.lock().unwrap().retain(|(i, _)| *i != id);
        };
        let spawned = std::thread::Builder::new()
            .name("rhocap-handshake".into())
            .spawn(move || {
                let mut conn = conn;
                let result = admit(&mut conn, &counters, &stop, &evicted);
                forget(&waiting);
                // Counted before the connection closes (when it is refused).
                match result {
                    // The session takes it (or has ended).
                    Ok((hello, hello_seq, plaintext)) => drop(admitted.send(Admitted {
                        conn,
                        hello,
                        hello_seq,
                        plaintext,
                    })),
                    Err(Refusal::HandshakeFailed) => {
                        let mut c = counters.lock().unwrap();
                        c.handshakes_failed += 1;
                        c.warn(format!(
                            "{peer}: refused: the handshake did not authenticate"
                        ));
                    }
                    Err(Refusal::NoHello(why)) => {
                        let mut c = counters.lock().unwrap();
                        c.connections_without_hello += 1;
                        c.warn(format!("{peer}: refused: {why}"));
                    }
                    Err(Refusal::Evicted) => {}
                }
            });
        if spawned.is_err() {
            forget(&pending);
        }
    }
}

fn tcp_conn(s: TcpStream, peer: String, key: Option<&LinkKey>) -> Option<Conn> {
    // Short timeouts let the threads notice deadlines and Ctrl-C.
    let ok = s.set_nonblocking(false).is_ok()
        && s.set_read_timeout(Some(Duration::from_millis(200))).is_ok()
        && s.set_write_timeout(Some(Duration::from_secs(2))).is_ok();
    let back = s.try_clone().ok().filter(|_| ok)?;
    Some(Conn::new(peer, Box::new(s), Box::new(back), key))
}

fn serial_conn(path: &str, baud: u32, key: Option<&LinkKey>) -> serialport::Result<Conn> {
    let port = serialport::new(path, baud)
        .timeout(Duration::from_millis(200))
        .open_native()?;
    let back = port.try_clone_native()?;
    Ok(Conn::new(
        path.to_owned(),
        Box::new(port),
        Box::new(back),
        key,
    ))
}

/// How reading a connection went.
enum Flow {
    Go,
    /// The agent said goodbye, or the pipeline hung up: the session is over.
    Done,
}

/// Decodes plaintext and hands the owner's envelopes to the pipeline.
fn forward(
    plaintext: &[u8],
    decoder: &mut StreamDecoder,
    counters: &Mutex<LinkCounters>,
    tx: &SyncSender<LinkEvent>,
) -> Flow {
    let mut envelopes = Vec::new();
    decoder.feed(plaintext, &mut counters.lock().unwrap(), |env| {
        envelopes.push(env)
    });
    for env in envelopes {
        let bye = env.message == Message::ByeV1;
        // Blocks while the pipeline is busy: the back-pressure.
        if tx.send(LinkEvent::Message(Box::new(env))).is_err() || bye {
            return Flow::Done;
        }
    }
    Flow::Go
}

/// Serves the session until the agent says goodbye, `stop` is set, or the
/// pipeline hangs up. `key`: the link's key; without one connections are
/// read unauthenticated (the caller allows that on loopback and serial only).
pub fn receive(
    input: LinkInput,
    mut decoder: StreamDecoder,
    tx: SyncSender<LinkEvent>,
    counters: Arc<Mutex<LinkCounters>>,
    stop: Arc<AtomicBool>,
    key: Option<LinkKey>,
) {
    counters.lock().unwrap().encrypted = key.is_some();
    let mut buf = vec![0u8; 1 << 16];
    let mut backoff = Duration::from_millis(20);
    let (admitted_tx, admitted_rx) = std::sync::mpsc::sync_channel::<Admitted>(1);
    let session_over = Arc::new(AtomicBool::new(false));
    let serial = match input {
        LinkInput::Tcp(listener) => {
            let (key, c, stop, over) = (
                key.clone(),
                counters.clone(),
                stop.clone(),
                session_over.clone(),
            );
            let spawned = std::thread::Builder::new()
                .name("rhocap-accept".into())
                .spawn(move || accept_loop(listener, key, admitted_tx, c, stop, over));
            if let Err(e) = spawned {
                counters.lock().unwrap().warn(format!("accept thread: {e}"));
                return;
            }
            None
        }
        LinkInput::Serial { path, baud } => Some((path, baud)),
    };
    let mut current: Option<Conn> = None;
    let mut plaintext = Vec::new();
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // A newly admitted connection: the owner's replaces the current one.
        let next = match (&serial, current.is_some()) {
            (Some(_), _) => None,
            (None, false) => match admitted_rx.recv_timeout(Duration::from_millis(200)) {
                Ok(a) => Some(a),
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
            },
            (None, true) => match admitted_rx.try_recv() {
                Ok(a) => Some(a),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => break,
            },
        };
        if let Some(a) = next {
            if let Flow::Done = take_over(a, &mut current, &mut decoder, &counters, &tx) {
                break;
            }
            continue;
        }
        if current.is_none()
            && let Some((path, baud)) = &serial
        {
            match serial_conn(path, *baud, key.as_ref()) {
                Ok(c) => {
                    backoff = Duration::from_millis(20);
                    counters.lock().unwrap().connections += 1;
                    eprintln!("rhocap live: agent connected ({path})");
                    current = Some(c);
                }
                Err(e) => {
                    let mut c = counters.lock().unwrap();
                    let w = format!("serial:{path}: {e}; retrying");
                    if c.warnings.last() != Some(&w) {
                        eprintln!("rhocap live: {w}");
                        c.warn(w);
                    }
                    drop(c);
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(1));
                    continue;
                }
            }
        }
        let conn = current.as_mut().expect("a connection");
        plaintext.clear();
        let why = match conn.read_some(&mut buf, &mut plaintext, &counters) {
            Ok(true) => {
                if let Flow::Done = forward(&plaintext, &mut decoder, &counters, &tx) {
                    break;
                }
                continue;
            }
            Ok(false) => "closed by the agent".to_string(),
            Err(e) => e.to_string(),
        };
        let peer = current.take().expect("a connection").peer;
        decoder.end_connection(&mut counters.lock().unwrap());
        if tx
            .send(LinkEvent::Closed(format!("{peer}: {why}")))
            .is_err()
        {
            break;
        }
    }
    session_over.store(true, Ordering::Relaxed);
    let mut c = counters.lock().unwrap();
    decoder.end_connection(&mut c);
    decoder.finish(&mut c);
}

/// An admitted connection joins the session if it is the owner's.
fn take_over(
    a: Admitted,
    current: &mut Option<Conn>,
    decoder: &mut StreamDecoder,
    counters: &Mutex<LinkCounters>,
    tx: &SyncSender<LinkEvent>,
) -> Flow {
    let peer = a.conn.peer.clone();
    {
        let mut c = counters.lock().unwrap();
        if !decoder.admits(&a.hello, &mut c) {
            c.strangers_refused += 1;
            let w = format!(
                "{peer}: refused: another agent session ({}, session {}) than this one's ({})",
                peer_text(&a.hello.agent_name, MAX_PEER_NAME_CHARS),
                session_name(a.hello.session_id),
                session_name(c.session_id)
            );
            c.warn(w);
            return Flow::Go;
        }
        // Ordered only within a session id: an agent of protocol 2 or older
        // has none, and a restarted one numbers from 0 again.
        if a.hello.session_id.is_some() && !decoder.is_newest_connection(a.hello_seq) {
            c.connections_stale += 1;
            c.warn(format!(
                "{peer}: closed: an older connection of this agent than the one it has since opened"
            ));
            return Flow::Go;
        }
        c.connections += 1;
        if let Some(old) = current.take() {
            c.connections_replaced += 1;
            decoder.end_connection(&mut c);
            drop(c);
            if tx
                .send(LinkEvent::Closed(format!(
                    "{}: replaced by the agent's new connection",
                    old.peer
                )))
                .is_err()
            {
                return Flow::Done;
            }
        }
    }
    eprintln!("rhocap live: agent connected ({peer})");
    *current = Some(a.conn);
    forward(&a.plaintext, decoder, counters, tx)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_shared::framing::encode_envelope;
    use rhocap_shared::wire::HelloV2;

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

    fn hello(session_id: Option<u64>, name: &str) -> Message {
        Message::HelloV2(HelloV2 {
            protocol_version: rhocap_shared::wire::PROTOCOL_VERSION,
            agent_name: name.into(),
            capabilities: Default::default(),
            max_frame_bytes: 1 << 20,
            session_id,
        })
    }

    fn stats(sent: u64) -> Message {
        Message::LinkStatsV1(LinkStatsV1 {
            messages_sent: sent,
            ..Default::default()
        })
    }

    #[test]
    fn on_a_line_a_strangers_hello_and_what_follows_are_refused() {
        let mut d = StreamDecoder::new(1 << 10);
        let mut c = LinkCounters::default();
        let seq = [
            (0, hello(Some(1), "owner")),
            (1, stats(1)),
            // Another agent on the same line: its messages, Bye included, stop here.
            (0, hello(Some(2), "stranger\u{1b}[2J")),
            (1, stats(99)),
            (2, Message::ByeV1),
            // The owner again (its device reopened): its messages pass.
            (5, hello(Some(1), "owner")),
            (6, stats(2)),
        ];
        let bytes: Vec<u8> = seq
            .into_iter()
            .flat_map(|(s, m)| encode_envelope(&Envelope::new(s, m)))
            .collect();
        let mut got = Vec::new();
        d.feed(&bytes, &mut c, |e| got.push(e.seq));
        assert_eq!(got, [0, 1, 5, 6]);
        assert_eq!(c.stranger_messages, 3);
        assert_eq!(c.session_id, Some(1));
        // The owner's gap is counted; nothing of the stranger's numbers is.
        assert_eq!((c.messages, c.messages_missing), (4, 3));
        assert!(!c.warnings[0].contains('\u{1b}'), "{:?}", c.warnings);
    }

    #[test]
    fn forged_sequence_numbers_are_resets_not_missing_messages() {
        let mut d = StreamDecoder::new(1 << 10);
        let mut c = LinkCounters::default();
        let bytes: Vec<u8> = [0u32, 4_000_000_000, 5, u32::MAX, 6, 8]
            .into_iter()
            .flat_map(|s| encode_envelope(&Envelope::new(s, stats(0))))
            .collect();
        d.feed(&bytes, &mut c, |_| {});
        // 4e9 (jump), 5 (back), 2³²−1 (jump), 6 (back); then 8 after 6 is one lost.
        assert_eq!((c.sequence_resets, c.messages_missing), (4, 1));
    }

    #[test]
    fn peer_text_is_cleaned_and_bounded() {
        assert_eq!(peer_text("a\u{1b}[31mb\nc", 64), "a [31mb c");
        assert_eq!(peer_text(&"é".repeat(10), 4), "éééé…");
        assert_eq!(peer_text("short", 5), "short");
        let mut c = LinkCounters::default();
        for i in 0..(MAX_WARNINGS + 7) {
            c.warn(format!("w{i}"));
        }
        for _ in 0..(MAX_AGENT_ERRORS + 3) {
            c.agent_error(&"x".repeat(1 << 20));
        }
        assert_eq!((c.warnings.len(), c.warnings_dropped), (MAX_WARNINGS, 7));
        assert_eq!(c.agent_errors.len(), MAX_AGENT_ERRORS);
        assert_eq!(c.agent_errors_dropped, 3);
        assert!(c.agent_errors[0].chars().count() <= MAX_PEER_ERROR_CHARS + 1);
    }

    /// A client of the host's listener: the handshake when `key` is given,
    /// then `messages` as the agent frames them, sealed with a key.
    fn client(port: u16, key: Option<&LinkKey>, messages: &[Message]) -> TcpStream {
        client_from(port, key, 0, messages)
    }

    /// A client whose first message has sequence number `first_seq` (an
    /// agent numbers on across its connections).
    fn client_from(
        port: u16,
        key: Option<&LinkKey>,
        first_seq: u32,
        messages: &[Message],
    ) -> TcpStream {
        let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        let mut plain = vec![0u8];
        for (i, m) in (first_seq..).zip(messages) {
            plain.extend(encode_envelope(&Envelope::new(i, m.clone())));
        }
        let Some(key) = key else {
            s.write_all(&plain).unwrap();
            return s;
        };
        let (init, first) = rhocap_shared::secure::Initiator::start(key).unwrap();
        s.write_all(&[0]).unwrap();
        s.write_all(&first).unwrap();
        let mut records = FrameDecoder::new(MAX_RECORD_BYTES);
        let mut reply = None;
        let mut buf = [0u8; 256];
        while reply.is_none() {
            let n = s.read(&mut buf).unwrap();
            if n == 0 {
                // Refused: the caller sees the closed connection.
                return s;
            }
            records.push(&buf[..n], |f| reply = f.ok().map(<[u8]>::to_vec));
        }
        let mut channel = init.finish(&reply.unwrap()).unwrap();
        s.write_all(&channel.seal(&plain).unwrap()).unwrap();
        s
    }

    /// Blocks until the host closes `s` (it was refused, or the session ended).
    fn closed_by_host(mut s: TcpStream) {
        let mut buf = [0u8; 64];
        loop {
            match s.read(&mut buf) {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    }

    struct Host {
        port: u16,
        rx: std::sync::mpsc::Receiver<LinkEvent>,
        counters: Arc<Mutex<LinkCounters>>,
        thread: std::thread::JoinHandle<()>,
    }

    fn host(key: Option<LinkKey>) -> Host {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let port = listener.local_addr().unwrap().port();
        let (tx, rx) = std::sync::mpsc::sync_channel(CHANNEL_DEPTH);
        let counters = Arc::new(Mutex::new(LinkCounters::default()));
        let c = counters.clone();
        let thread = std::thread::spawn(move || {
            receive(
                LinkInput::Tcp(listener),
                StreamDecoder::new(1 << 20),
                tx,
                c,
                Arc::new(AtomicBool::new(false)),
                key,
            )
        });
        Host {
            port,
            rx,
            counters,
            thread,
        }
    }

    /// The next event, as a word ("hello 1", "stats 3", "bye", "closed").
    fn next(rx: &std::sync::mpsc::Receiver<LinkEvent>) -> String {
        match rx.recv_timeout(Duration::from_secs(60)).unwrap() {
            LinkEvent::Message(e) => match e.message {
                Message::HelloV2(h) => match h.session_id {
                    Some(id) => format!("hello {id}"),
                    None => "hello none".into(),
                },
                Message::LinkStatsV1(s) => format!("stats {}", s.messages_sent),
                Message::ByeV1 => "bye".into(),
                m => format!("{m:?}"),
            },
            LinkEvent::Closed(_) => "closed".into(),
        }
    }

    #[test]
    fn silent_connections_never_hold_up_the_agent_and_are_dropped() {
        let h = host(None);
        // More than the handshake slots, before the agent, saying nothing.
        let silent: Vec<TcpStream> = (0..MAX_PENDING_CONNECTIONS + 4)
            .map(|_| TcpStream::connect(("127.0.0.1", h.port)).unwrap())
            .collect();
        let agent = client(
            h.port,
            None,
            &[hello(Some(7), "agent"), stats(1), Message::ByeV1],
        );
        let got: Vec<String> = (0..3).map(|_| next(&h.rx)).collect();
        assert_eq!(got, ["hello 7", "stats 1", "bye"]);
        h.thread.join().unwrap();
        // The oldest made room for newer ones (five, unless a deadline freed
        // a slot first), the rest were dropped at their deadline: each
        // silent connection once.
        for s in silent {
            s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
            closed_by_host(s);
        }
        drop(agent);
        let c = h.counters.lock().unwrap().clone();
        assert_eq!(c.connections, 1, "{c:?}");
        assert!((1..=5).contains(&c.connections_evicted), "{c:?}");
        assert_eq!(
            c.connections_evicted + c.connections_without_hello,
            MAX_PENDING_CONNECTIONS as u64 + 4,
            "{c:?}"
        );
        assert!(!c.encrypted);
    }

    #[test]
    fn strangers_and_wrong_keys_get_nothing_into_an_encrypted_session() {
        let key = LinkKey::generate().unwrap();
        let h = host(Some(key.clone()));
        // Another key: the handshake fails and the connection is closed.
        let other = LinkKey::generate().unwrap();
        closed_by_host(client(h.port, Some(&other), &[hello(Some(1), "x")]));
        // Says nothing: not a failed handshake, a connection without a hello.
        let silent = TcpStream::connect(("127.0.0.1", h.port)).unwrap();
        // Plaintext to an encrypted host: never authenticates.
        closed_by_host(client(h.port, None, &[hello(Some(1), "x"), Message::ByeV1]));
        closed_by_host(silent);
        let owner = client(h.port, Some(&key), &[hello(Some(1), "agent"), stats(1)]);
        assert_eq!([next(&h.rx), next(&h.rx)], ["hello 1", "stats 1"]);
        // The same key but another session: refused, its goodbye ends nothing.
        closed_by_host(client(
            h.port,
            Some(&key),
            &[hello(Some(2), "stranger"), Message::ByeV1],
        ));
        // The owner reconnects: the new connection replaces the old.
        let again = client_from(
            h.port,
            Some(&key),
            2,
            &[hello(Some(1), "agent"), stats(2), Message::ByeV1],
        );
        let got: Vec<String> = (0..4).map(|_| next(&h.rx)).collect();
        assert_eq!(got, ["closed", "hello 1", "stats 2", "bye"]);
        drop((owner, again));
        h.thread.join().unwrap();
        let c = h.counters.lock().unwrap().clone();
        assert!(c.encrypted);
        assert_eq!(c.handshakes_failed, 2, "{c:?}");
        assert_eq!(c.connections_without_hello, 1, "{c:?}");
        assert_eq!(c.strangers_refused, 1, "{c:?}");
        assert_eq!((c.connections, c.connections_replaced), (2, 1), "{c:?}");
        assert_eq!(c.session_id, Some(1));
    }

    #[test]
    fn an_older_connection_admitted_after_a_newer_one_never_replaces_it() {
        let h = host(None);
        // Accepted first, but its hello comes after the newer connection's:
        // as when the agent reconnects faster than the host accepts, and
        // the two handshakes finish in either order.
        let mut older = TcpStream::connect(("127.0.0.1", h.port)).unwrap();
        older
            .set_read_timeout(Some(Duration::from_secs(60)))
            .unwrap();
        let mut newer = client_from(h.port, None, 5, &[hello(Some(3), "agent"), stats(5)]);
        assert_eq!([next(&h.rx), next(&h.rx)], ["hello 3", "stats 5"]);
        let mut first = vec![0u8];
        for (i, m) in [hello(Some(3), "agent"), stats(1)].into_iter().enumerate() {
            first.extend(encode_envelope(&Envelope::new(i as u32, m)));
        }
        older.write_all(&first).unwrap();
        closed_by_host(older);
        newer
            .write_all(&encode_envelope(&Envelope::new(7, Message::ByeV1)))
            .unwrap();
        assert_eq!(next(&h.rx), "bye");
        h.thread.join().unwrap();
        let c = h.counters.lock().unwrap().clone();
        assert_eq!(
            (c.connections, c.connections_stale, c.connections_replaced),
            (1, 1, 0),
            "{c:?}"
        );
        assert!(
            c.warnings.iter().any(|w| w.contains("older connection")),
            "{c:?}"
        );
    }

    #[test]
    fn without_a_session_id_the_connection_admitted_last_takes_over() {
        // An agent without a session id (protocol 2) numbers from 0 on a
        // restart: its connections are not ordered, the last one wins.
        let h = host(None);
        let first = client(h.port, None, &[hello(None, "agent"), stats(1)]);
        assert_eq!([next(&h.rx), next(&h.rx)], ["hello none", "stats 1"]);
        let again = client(
            h.port,
            None,
            &[hello(None, "agent"), stats(2), Message::ByeV1],
        );
        let got: Vec<String> = (0..4).map(|_| next(&h.rx)).collect();
        assert_eq!(got, ["closed", "hello none", "stats 2", "bye"]);
        drop((first, again));
        h.thread.join().unwrap();
        let c = h.counters.lock().unwrap().clone();
        assert_eq!(
            (c.connections, c.connections_replaced, c.connections_stale),
            (2, 1, 0),
            "{c:?}"
        );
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
