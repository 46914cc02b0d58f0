//! A hostile crowd on a `rhocap live` listener, for the hardening tests and
//! the load figure: clients that connect and say nothing, send noise,
//! handshake with the wrong key, or speak as another agent. Loopback only,
//! bounded in time and in connections, and it stops by itself.

use rhocap_shared::framing::encode_envelope;
use rhocap_shared::secure::{Initiator, LinkKey};
use rhocap_shared::wire::{Envelope, HelloV2, LinkStatsV1, Message, PROTOCOL_VERSION};
use std::io::{Read as _, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What to send, and for how long.
#[derive(Clone, Debug)]
pub struct FloodOptions {
    pub address: SocketAddr,
    /// Connections held open without a byte (replaced when the host drops one).
    pub silent: usize,
    /// Each attacker's pause between connections.
    pub pause: Duration,
    /// The flood ends after this long, or when `stop` is set.
    pub duration: Duration,
    pub seed: u64,
}

/// What the flood did.
#[derive(Debug, Default)]
pub struct FloodCounts {
    pub silent_opened: AtomicU64,
    pub noise_connections: AtomicU64,
    pub noise_bytes: AtomicU64,
    pub wrong_key_handshakes: AtomicU64,
    pub stranger_hellos: AtomicU64,
    /// Connections the host refused at once or later closed.
    pub closed_by_host: AtomicU64,
}

impl FloodCounts {
    pub fn line(&self) -> String {
        let g = |a: &AtomicU64| a.load(Ordering::SeqCst);
        format!(
            "{} silent, {} noise ({} bytes), {} wrong-key handshakes, {} stranger hellos; {} closed by the host",
            g(&self.silent_opened),
            g(&self.noise_connections),
            g(&self.noise_bytes),
            g(&self.wrong_key_handshakes),
            g(&self.stranger_hellos),
            g(&self.closed_by_host)
        )
    }
}

/// A running flood; dropping it stops it and waits for its threads.
#[derive(Debug)]
pub struct Flood {
    pub counts: Arc<FloodCounts>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Drop for Flood {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn xorshift(x: &mut u64) -> u64 {
    *x ^= *x << 13;
    *x ^= *x >> 7;
    *x ^= *x << 17;
    *x
}

/// Reads until the host closes `s` or `until` passes; true if the host closed it.
fn wait_closed(s: &mut TcpStream, until: Instant) -> bool {
    let _ = s.set_read_timeout(Some(Duration::from_millis(100)));
    let mut buf = [0u8; 256];
    while Instant::now() < until {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return true,
        }
    }
    false
}

impl Flood {
    /// Starts the attackers. Panics unless `address` is on loopback.
    pub fn start(o: FloodOptions) -> Self {
        assert!(
            o.address.ip().is_loopback(),
            "the flood only targets loopback"
        );
        let counts = Arc::new(FloodCounts::default());
        let stop = Arc::new(AtomicBool::new(false));
        let attack = Attack {
            address: o.address,
            counts: counts.clone(),
            stop: stop.clone(),
            end: Instant::now() + o.duration,
            pause: o.pause,
        };
        let mut threads = Vec::new();
        for _ in 0..o.silent {
            let a = attack.clone();
            threads.push(std::thread::spawn(move || a.silent()));
        }
        let (a, seed) = (attack.clone(), o.seed | 1);
        threads.push(std::thread::spawn(move || a.noise(seed)));
        let a = attack.clone();
        threads.push(std::thread::spawn(move || a.wrong_key()));
        let (a, seed) = (attack, o.seed.rotate_left(17) | 1);
        threads.push(std::thread::spawn(move || a.stranger(seed)));
        Self {
            counts,
            stop,
            threads,
        }
    }
}

/// What each attacker thread shares: where, what it tallies, when to stop.
#[derive(Clone)]
struct Attack {
    address: SocketAddr,
    counts: Arc<FloodCounts>,
    stop: Arc<AtomicBool>,
    end: Instant,
    /// Between one connection and the next.
    pause: Duration,
}

impl Attack {
    fn over(&self) -> bool {
        self.stop.load(Ordering::SeqCst) || Instant::now() >= self.end
    }

    /// Waits up to 6 s for the host to close `s`, and counts it if it does.
    fn await_close(&self, s: &mut TcpStream) {
        if wait_closed(s, Instant::now() + Duration::from_secs(6)) {
            self.counts.closed_by_host.fetch_add(1, Ordering::SeqCst);
        }
    }

    /// A silent client: a connection held open without a byte, reopened
    /// when the host drops it.
    fn silent(&self) {
        let c = &self.counts;
        while !self.over() {
            let Ok(mut s) = TcpStream::connect(self.address) else {
                std::thread::sleep(Duration::from_millis(50));
                continue;
            };
            c.silent_opened.fetch_add(1, Ordering::SeqCst);
            while !self.over() {
                if wait_closed(&mut s, Instant::now() + Duration::from_millis(200)) {
                    c.closed_by_host.fetch_add(1, Ordering::SeqCst);
                    break;
                }
            }
        }
    }

    /// Noise: random bytes, zeros among them (frame delimiters).
    fn noise(&self, mut x: u64) {
        let c = &self.counts;
        while !self.over() {
            if let Ok(mut s) = TcpStream::connect(self.address) {
                c.noise_connections.fetch_add(1, Ordering::SeqCst);
                let n = 1 + (xorshift(&mut x) % (64 << 10)) as usize;
                let bytes: Vec<u8> = (0..n)
                    .map(|_| match xorshift(&mut x) % 16 {
                        0 => 0,
                        _ => (x >> 32) as u8,
                    })
                    .collect();
                if s.write_all(&bytes).is_ok() {
                    c.noise_bytes.fetch_add(n as u64, Ordering::SeqCst);
                }
                self.await_close(&mut s);
            }
            std::thread::sleep(self.pause);
        }
    }

    /// The right protocol, the wrong key.
    fn wrong_key(&self) {
        while !self.over() {
            if let (Ok(mut s), Ok(key)) = (TcpStream::connect(self.address), LinkKey::generate())
                && let Ok((_, init)) = Initiator::start(&key)
            {
                self.counts
                    .wrong_key_handshakes
                    .fetch_add(1, Ordering::SeqCst);
                let _ = s.write_all(&[0]).and_then(|()| s.write_all(&init));
                self.await_close(&mut s);
            }
            std::thread::sleep(self.pause);
        }
    }

    /// Another agent's hello, counters and goodbye, in plaintext.
    fn stranger(&self, mut x: u64) {
        while !self.over() {
            if let Ok(mut s) = TcpStream::connect(self.address) {
                self.counts.stranger_hellos.fetch_add(1, Ordering::SeqCst);
                let _ = s.write_all(&stranger_messages(&mut x));
                self.await_close(&mut s);
            }
            std::thread::sleep(self.pause);
        }
    }
}

/// A stranger's framed stream: a hello with a terminal escape in its name,
/// impossible counters and a goodbye, at a random sequence number.
fn stranger_messages(x: &mut u64) -> Vec<u8> {
    let mut bytes = vec![0u8];
    let seq = xorshift(x) as u32;
    for (i, m) in [
        Message::HelloV2(HelloV2 {
            protocol_version: PROTOCOL_VERSION,
            agent_name: "stranger\u{1b}[2J".into(),
            capabilities: Default::default(),
            max_frame_bytes: 1 << 20,
            session_id: Some(xorshift(x)),
        }),
        Message::LinkStatsV1(LinkStatsV1 {
            observation_frames_dropped: u64::MAX,
            ..Default::default()
        }),
        Message::ByeV1,
    ]
    .into_iter()
    .enumerate()
    {
        bytes.extend(encode_envelope(&Envelope::new(
            seq.wrapping_add(i as u32 * 1_000_000),
            m,
        )));
    }
    bytes
}
