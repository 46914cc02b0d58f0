//! Helpers for the hardware-in-the-loop tests: finding and running the real
//! binaries built in this workspace's target folder, and the links between
//! them (a faulty TCP proxy, a PTY pair standing in for a serial cable).

pub mod fisheye;
pub mod flood;

use std::path::PathBuf;
use std::process::{Command, Output};

/// The path of a workspace binary built for the same profile as this test
/// (`cargo build --release --workspace --bins` builds them; scripts/test.sh
/// does so before the tests run).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test knows its own path");
    // target/<profile>/deps/<test> → target/<profile>/<name>; a binary of
    // this crate (rhocap-link-load) is in target/<profile> itself.
    let mut dir = exe.parent().expect("an executable is in a folder");
    if dir.ends_with("deps") {
        dir = dir.parent().expect("deps is in target/<profile>");
    }
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built: run `cargo build --release --workspace --bins` first (scripts/test.sh does)",
        path.display()
    );
    path
}

/// A binary built with the camera stacks (the agent with `--features
/// aravis`, `rhocap-gige-scene`) in `target/devices`, the target folder
/// scripts/test.sh builds them in so that the default build stays
/// feature-free.
pub fn device_binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test knows its own path");
    // target/<profile>/deps/<test> → target/devices/<profile>/<name>
    let profile_dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("tests live in target/<profile>/deps");
    let target = profile_dir.parent().expect("target/<profile>");
    let profile = profile_dir.file_name().expect("a profile folder");
    let path = target.join("devices").join(profile).join(name);
    assert!(
        path.exists(),
        "{} is not built: run `cargo build --release --locked -p rhocap-agent -p rhocap-hil-tests --features rhocap-agent/v4l,rhocap-agent/aravis,rhocap-hil-tests/aravis --bins --target-dir target/devices` first (scripts/test.sh does)",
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

/// A synthetic capture and its recording, in a temporary folder:
/// `rhocap-tools synth --scene checker --atlas-size 64` (or another
/// scene) with `synth_args` added, then `rhocap record`.
#[derive(Debug)]
pub struct RecordedScene {
    _dir: tempfile::TempDir,
    pub dir: PathBuf,
    pub cap: PathBuf,
    pub mesh: PathBuf,
    pub rec: PathBuf,
}

impl RecordedScene {
    pub fn checker(frames: u32, synth_args: &[&str]) -> Self {
        Self::new("checker", frames, synth_args)
    }

    /// As [`Self::checker`], of the synthesizer's `scene`.
    pub fn new(scene: &str, frames: u32, synth_args: &[&str]) -> Self {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let (cap, rec) = (dir.path().join("cap"), dir.path().join("s.rhorec"));
        let frames = frames.to_string();
        let mut a: Vec<&std::ffi::OsStr> = [
            "synth",
            "--scene",
            scene,
            "--atlas-size",
            "64",
            "--frames",
            &frames,
            "--out",
        ]
        .map(std::ffi::OsStr::new)
        .to_vec();
        a.push(cap.as_os_str());
        a.extend(synth_args.iter().map(std::ffi::OsStr::new));
        run("rhocap-tools", &a, true);
        run(
            "rhocap",
            &[
                "record".as_ref(),
                cap.as_os_str(),
                "--out".as_ref(),
                rec.as_os_str(),
            ],
            true,
        );
        Self {
            dir: dir.path().to_owned(),
            _dir: dir,
            mesh: cap.join("mesh.obj"),
            cap,
            rec,
        }
    }
}

/// (MAE, coverage) of an output folder against a capture's truth, from
/// `rhocap eval --json`.
pub fn accuracy(out: &std::path::Path, cap: &std::path::Path) -> (f64, f64) {
    let o = run(
        "rhocap",
        &[
            "eval".as_ref(),
            out.as_os_str(),
            cap.as_os_str(),
            "--json".as_ref(),
        ],
        true,
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("eval --json");
    (
        v["error"]["mae"].as_f64().expect("mae"),
        v["error"]["coverage"].as_f64().expect("coverage"),
    )
}

/// Shorthand for `&OsStr` argument lists.
#[macro_export]
macro_rules! args {
    ($($a:expr),* $(,)?) => { &[$(std::ffi::OsStr::new(&$a)),*] };
}

/// A running binary whose stderr is collected on a thread (so its pipe
/// never fills), with the lines so far readable at any time.
#[derive(Debug)]
pub struct Running {
    pub child: std::process::Child,
    stderr: std::sync::Arc<std::sync::Mutex<String>>,
    stderr_done: Option<std::thread::JoinHandle<()>>,
}

impl Running {
    /// Starts a workspace binary with stdout and stderr captured.
    pub fn start(name: &str, args: &[&std::ffi::OsStr]) -> Self {
        Self::start_path(&binary(name), args)
    }

    /// As [`Self::start`], for a binary at `path` (see [`device_binary`]).
    /// Its stdin is a pipe held open until this is dropped.
    pub fn start_path(path: &std::path::Path, args: &[&std::ffi::OsStr]) -> Self {
        use std::io::BufRead as _;
        let mut child = Command::new(path)
            .args(args)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("the binary starts");
        let stderr = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let pipe = child.stderr.take().expect("piped");
        let sink = stderr.clone();
        let stderr_done = std::thread::spawn(move || {
            for line in std::io::BufReader::new(pipe).lines().map_while(Result::ok) {
                let mut s = sink.lock().unwrap();
                s.push_str(&line);
                s.push('\n');
            }
        });
        Self {
            child,
            stderr,
            stderr_done: Some(stderr_done),
        }
    }

    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Waits (up to `timeout`) for a stderr line containing `needle`; returns it.
    pub fn wait_for_line(&self, needle: &str, timeout: std::time::Duration) -> String {
        let t0 = std::time::Instant::now();
        loop {
            if let Some(l) = self.stderr().lines().find(|l| l.contains(needle)) {
                return l.to_owned();
            }
            assert!(
                t0.elapsed() < timeout,
                "no `{needle}` on stderr within {timeout:?}; stderr so far:\n{}",
                self.stderr()
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    /// Waits for a successful exit, failing the test with both outputs
    /// otherwise; returns (stdout, stderr).
    pub fn finish_ok(self, timeout: std::time::Duration, what: &str) -> (String, String) {
        let (status, stdout, stderr) = self.finish(timeout);
        assert!(
            status.success(),
            "{what}: {status:?}\nstdout:\n{stdout}\nstderr:\n{stderr}"
        );
        (stdout, stderr)
    }

    /// Waits for the exit (killing the process after `timeout`); returns
    /// (status, stdout, stderr).
    pub fn finish(
        mut self,
        timeout: std::time::Duration,
    ) -> (std::process::ExitStatus, String, String) {
        use std::io::Read as _;
        let t0 = std::time::Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait works") {
                break s;
            }
            if t0.elapsed() > timeout {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "process did not exit within {timeout:?}; stderr:\n{}",
                    self.stderr()
                );
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        };
        let mut stdout = String::new();
        if let Some(mut o) = self.child.stdout.take() {
            let _ = o.read_to_string(&mut stdout);
        }
        if let Some(h) = self.stderr_done.take() {
            let _ = h.join();
        }
        (status, stdout, self.stderr())
    }

    /// Resident memory now (kB), from /proc.
    pub fn rss_kib(&self) -> Option<u64> {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).ok()?;
        s.lines()
            .find(|l| l.starts_with("VmRSS:"))?
            .split_whitespace()
            .nth(1)?
            .parse()
            .ok()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        // A failed test must not leave its processes behind.
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Starts `rhocap live` on an ephemeral loopback port; returns it and the port.
pub fn start_live_tcp(extra: &[&std::ffi::OsStr]) -> (Running, u16) {
    let mut args: Vec<&std::ffi::OsStr> =
        vec!["live".as_ref(), "--tcp".as_ref(), "127.0.0.1:0".as_ref()];
    args.extend_from_slice(extra);
    let live = Running::start("rhocap", &args);
    let line = live.wait_for_line("listening on tcp:", std::time::Duration::from_secs(30));
    let port = line
        .rsplit(':')
        .next()
        .and_then(|p| p.trim().parse().ok())
        .unwrap_or_else(|| panic!("no port in `{line}`"));
    (live, port)
}

/// The messages of a recording (every one that decodes), in order.
pub fn recorded_messages(path: &std::path::Path) -> Vec<rhocap_shared::wire::Message> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut messages = Vec::new();
    let mut decoder = rhocap_shared::recording::RecordingDecoder::new(256 << 20);
    decoder
        .push(&bytes, |m| messages.extend(m.ok().map(|e| e.message)))
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    messages
}

/// Writes `messages` as a recording, numbered from 0.
pub fn write_recording(path: &std::path::Path, messages: &[rhocap_shared::wire::Message]) {
    let mut bytes = rhocap_shared::recording::recording_header().to_vec();
    for (seq, m) in messages.iter().enumerate() {
        bytes.extend(rhocap_shared::framing::encode_envelope(
            &rhocap_shared::wire::Envelope::new(seq as u32, m.clone()),
        ));
    }
    std::fs::write(path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

/// What a [`TcpProxy`] does to the bytes it forwards (agent → host).
#[derive(Clone, Copy, Debug, Default)]
pub struct ProxyFaults {
    /// Close the first connection (both sides) after forwarding this many bytes.
    pub cut_first_after_bytes: Option<usize>,
    /// Forward the agent's second connection to the host only after
    /// [`TcpProxy::release_second`]: a test orders the host's two
    /// connections by an event of its choice, not by a race.
    pub hold_second: bool,
    /// Forward at most this many bytes per second (a slow link: the
    /// agent's writes wait, nothing is lost).
    pub bytes_per_sec: Option<f64>,
}

/// A loopback TCP proxy between the agent and `rhocap live`, accepting
/// connection after connection, each forwarded to a fresh host connection.
#[derive(Debug)]
pub struct TcpProxy {
    pub port: u16,
    pub connections: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    /// Bytes forwarded to the host, all connections together.
    pub carried: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    release: std::sync::mpsc::SyncSender<()>,
}

impl TcpProxy {
    pub fn start(target_port: u16, faults: ProxyFaults) -> Self {
        use std::io::{Read as _, Write as _};
        use std::sync::atomic::Ordering;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().unwrap().port();
        let connections = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let count = connections.clone();
        let carried_total = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let total = carried_total.clone();
        let (release, released) = std::sync::mpsc::sync_channel::<()>(1);
        let mut released = Some(released);
        std::thread::spawn(move || {
            for incoming in listener.incoming() {
                let mut from = match incoming {
                    Ok(s) => s,
                    Err(e) => {
                        eprintln!("proxy: accept: {e}");
                        continue;
                    }
                };
                let n = count.fetch_add(1, Ordering::SeqCst);
                if n == 1
                    && faults.hold_second
                    && let Some(r) = released.take()
                {
                    // A dropped proxy releases it too.
                    let _ = r.recv();
                }
                let mut to = match std::net::TcpStream::connect(("127.0.0.1", target_port)) {
                    Ok(s) => s,
                    Err(e) => {
                        eprintln!("proxy: connecting to the host: {e}");
                        continue;
                    }
                };
                let cut = if n == 0 {
                    faults.cut_first_after_bytes
                } else {
                    None
                };
                let total = total.clone();
                std::thread::spawn(move || {
                    // Small reads keep a rate-limited link's pace even.
                    let mut buf = vec![0u8; 4 << 10];
                    let mut carried = 0usize;
                    let t0 = std::time::Instant::now();
                    let why = loop {
                        let want = match cut {
                            Some(c) => buf.len().min(c - carried),
                            None => buf.len(),
                        };
                        let k = match from.read(&mut buf[..want.max(1)]) {
                            Ok(0) => break "the agent closed".to_string(),
                            Err(e) => break format!("reading the agent: {e}"),
                            Ok(k) => k,
                        };
                        if let Some(rate) = faults.bytes_per_sec {
                            // This chunk leaves when the rate has paid for it.
                            let due =
                                std::time::Duration::from_secs_f64((carried + k) as f64 / rate);
                            if let Some(wait) = due.checked_sub(t0.elapsed()) {
                                std::thread::sleep(wait);
                            }
                        }
                        if let Err(e) = to.write_all(&buf[..k]) {
                            break format!("writing to the host: {e}");
                        }
                        carried += k;
                        total.fetch_add(k, Ordering::SeqCst);
                        if cut.is_some_and(|c| carried >= c) {
                            break "cut".to_string();
                        }
                    };
                    eprintln!("proxy: connection {n} ended after {carried} bytes: {why}");
                    let _ = from.shutdown(std::net::Shutdown::Both);
                    let _ = to.shutdown(std::net::Shutdown::Both);
                });
            }
        });
        Self {
            port,
            connections,
            carried: carried_total,
            release,
        }
    }

    /// Lets the held second connection through to the host.
    pub fn release_second(&self) {
        let _ = self.release.try_send(());
    }
}

/// What a [`PtyLine`]'s relay does to the line (agent → host).
#[derive(Clone, Debug, Default)]
pub struct PtyFaults {
    /// Stream offsets whose byte is inverted.
    pub damage_at: Vec<usize>,
    /// Carry at most this many bytes a second (a host that reads slowly; a
    /// PTY buffers little, so the agent feels it at once).
    pub bytes_per_sec: Option<f64>,
    /// Unplug the agent's end once, after carrying this many bytes: the
    /// relay closes that PTY (the agent's writes fail with EIO), removes
    /// the device path, and after `unplugged_for` plugs a new PTY in at
    /// the same path, as a USB serial adapter pulled out and put back.
    pub unplug_after_bytes: Option<usize>,
    pub unplugged_for: std::time::Duration,
}

/// Two PTY pairs and a relay between their masters: the agent opens
/// `agent_path`, the host `host_path`, as they would two ends of a serial
/// cable. The relay can damage bytes on the way (agent → host), be slow,
/// or unplug the agent's end (then `agent_path` is a link to the current
/// PTY); the way back carries the host's handshake replies as they are.
#[derive(Debug)]
pub struct PtyLine {
    pub agent_path: String,
    pub host_path: String,
    /// Bytes the relay damaged.
    pub damaged: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    /// Times the agent's end was unplugged (and plugged in again).
    pub unplugged: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    // The host's slave end stays open here so that its master never sees a
    // hang-up while the host has not opened (or is reopening) the device;
    // the relay holds the agent's for the same reason.
    _host_slave: serialport::TTYPort,
    /// Holds the agent's device link when it can be unplugged.
    link_dir: Option<PathBuf>,
}

impl Drop for PtyLine {
    fn drop(&mut self) {
        if let Some(d) = &self.link_dir {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// The PTY master as a file that programs the test starts do not inherit.
/// serialport opens PTYs without O_CLOEXEC, so every child would hold the
/// master open, and closing it here would hang up nothing: an unplugged
/// agent would block on a full line instead of seeing EIO.
#[allow(unsafe_code)]
fn not_inherited(master: serialport::TTYPort) -> std::fs::File {
    use std::os::fd::{AsRawFd as _, BorrowedFd};
    // SAFETY: `master` owns the descriptor and is alive during the borrow;
    // the copy (F_DUPFD_CLOEXEC) is owned by the file.
    let copy = unsafe { BorrowedFd::borrow_raw(master.as_raw_fd()) }
        .try_clone_to_owned()
        .expect("a copy of the pty master");
    drop(master);
    std::fs::File::from(copy)
}

/// A PTY pair for the agent's end: its master (read blocking by the relay,
/// which holds the slave open too so that the master never reads EIO), the
/// slave, and the slave's path.
fn agent_pty() -> (std::fs::File, serialport::TTYPort, String) {
    use serialport::SerialPort as _;
    let (master, slave) = serialport::TTYPort::pair().expect("a pty");
    let name = slave.name().expect("a pty has a name");
    (not_inherited(master), slave, name)
}

/// One read of a PTY master for the relay: `None` at its end, `Some(0)` to
/// try again (a timeout, or EIO while the other end has the device closed).
fn relay_read(master: &mut impl std::io::Read, buf: &mut [u8]) -> Option<usize> {
    match master.read(buf) {
        Ok(0) => None,
        Ok(k) => Some(k),
        Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Some(0),
        Err(_) => {
            std::thread::sleep(std::time::Duration::from_millis(10));
            Some(0)
        }
    }
}

impl PtyLine {
    /// `damage_at`: stream offsets (agent → host) whose byte is inverted.
    pub fn start(damage_at: &[usize]) -> Self {
        Self::start_with(damage_at, None)
    }

    /// As [`Self::start`], carrying at most `bytes_per_sec`.
    pub fn start_with(damage_at: &[usize], bytes_per_sec: Option<f64>) -> Self {
        Self::start_faulty(PtyFaults {
            damage_at: damage_at.to_vec(),
            bytes_per_sec,
            ..PtyFaults::default()
        })
    }

    pub fn start_faulty(faults: PtyFaults) -> Self {
        use serialport::SerialPort as _;
        let (agent_master, agent_slave, agent_pty_path) = agent_pty();
        let (mut host_master, host_slave) = serialport::TTYPort::pair().expect("a pty");
        host_master
            .set_timeout(std::time::Duration::from_secs(30))
            .unwrap();
        // Unpluggable: the agent opens a link that is removed and remade.
        let link_dir = faults.unplug_after_bytes.map(|_| unplug_dir());
        let device = link_dir.as_ref().map(|d| d.join("ttyRHOCAP0"));
        if let Some(device) = &device {
            std::os::unix::fs::symlink(&agent_pty_path, device).expect("a link to the pty");
        }
        let damaged = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let unplugged = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let mut damage = faults.damage_at.clone();
        damage.sort_unstable();
        let mut damage = damage.into_iter();
        // The way back (host → agent), for the handshake of an encrypted
        // link: undamaged, unthrottled, to whichever agent end is plugged in.
        let agent_back = std::sync::Arc::new(std::sync::Mutex::new(agent_master.try_clone().ok()));
        {
            let agent_back = agent_back.clone();
            let host_in = host_master
                .try_clone_native()
                .expect("a copy of the pty master");
            std::thread::spawn(move || relay_back(host_in, &agent_back));
        }
        let relay = Relay {
            agent_master,
            agent_slave,
            host_master,
            agent_back,
            next_damage: damage.next(),
            damage,
            unplug_at: faults.unplug_after_bytes,
            bytes_per_sec: faults.bytes_per_sec,
            unplugged_for: faults.unplugged_for,
            device: device.clone(),
            damaged: damaged.clone(),
            unplugged: unplugged.clone(),
        };
        std::thread::spawn(move || relay.run());
        Self {
            agent_path: device
                .map(|d| d.to_string_lossy().into_owned())
                .unwrap_or(agent_pty_path),
            host_path: host_slave.name().expect("a pty has a name"),
            damaged,
            unplugged,
            _host_slave: host_slave,
            link_dir,
        }
    }
}

/// A fresh temporary folder for an unpluggable line's device link.
fn unplug_dir() -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static LINES: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "rhocap-pty-{}-{}",
        std::process::id(),
        LINES.fetch_add(1, Ordering::SeqCst)
    ));
    std::fs::create_dir_all(&d).expect("a temporary folder");
    d
}

/// The agent's end as the way back writes to it: the master plugged in now
/// (swapped on an unplug), if it could be copied.
type AgentEnd = std::sync::Arc<std::sync::Mutex<Option<std::fs::File>>>;

/// The way back (host → agent): every byte the host writes, as it is.
fn relay_back(mut host_in: serialport::TTYPort, agent_back: &AgentEnd) {
    use std::io::Write as _;
    let mut buf = vec![0u8; 4 << 10];
    loop {
        let k = match relay_read(&mut host_in, &mut buf) {
            None => break,
            Some(0) => continue,
            Some(k) => k,
        };
        if let Some(a) = agent_back.lock().unwrap().as_mut() {
            let _ = a.write_all(&buf[..k]);
        }
    }
}

/// The way from the agent to the host, and the faults on it.
struct Relay {
    agent_master: std::fs::File,
    agent_slave: serialport::TTYPort,
    host_master: serialport::TTYPort,
    agent_back: AgentEnd,
    /// The stream offsets still to damage, in order, and the next of them.
    damage: std::vec::IntoIter<usize>,
    next_damage: Option<usize>,
    unplug_at: Option<usize>,
    bytes_per_sec: Option<f64>,
    unplugged_for: std::time::Duration,
    /// The agent's device link (an unpluggable line).
    device: Option<PathBuf>,
    damaged: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    unplugged: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl Relay {
    /// Carries the agent's bytes until either end closes.
    fn run(mut self) {
        use std::io::Write as _;
        let mut buf = vec![0u8; 16 << 10];
        let mut offset = 0usize;
        let t0 = std::time::Instant::now();
        loop {
            if let Some(rate) = self.bytes_per_sec {
                let due = std::time::Duration::from_secs_f64(offset as f64 / rate);
                if let Some(wait) = due.checked_sub(t0.elapsed()) {
                    std::thread::sleep(wait);
                }
            }
            let want = match self.unplug_at {
                Some(at) => buf.len().min(at - offset).max(1),
                None => buf.len(),
            };
            let mut k = match relay_read(&mut self.agent_master, &mut buf[..want]) {
                None => break,
                Some(0) => continue,
                Some(k) => k,
            };
            if let Some(at) = self.unplug_at {
                k = k.min(at - offset);
            }
            self.damage_bytes(&mut buf[..k], offset);
            offset += k;
            if self.host_master.write_all(&buf[..k]).is_err() {
                break;
            }
            if self.unplug_at == Some(offset) {
                self.unplug_at = None;
                self.unplug();
            }
        }
        drop(self.agent_slave);
    }

    /// Inverts the bytes due for damage in `bytes`, which start at stream
    /// offset `offset`. A damaged byte never becomes or replaces a frame
    /// delimiter (0x00), so each costs exactly the frame it is in.
    fn damage_bytes(&mut self, bytes: &mut [u8], offset: usize) {
        use std::sync::atomic::Ordering;
        for (j, b) in bytes.iter_mut().enumerate() {
            if self.next_damage.is_some_and(|d| offset + j >= d) && *b != 0 {
                *b = if *b == 0x55 { 0xaa } else { 0x55 };
                self.damaged.fetch_add(1, Ordering::SeqCst);
                self.next_damage = self.damage.next();
            }
        }
    }

    /// Pulls the agent's end out and, after `unplugged_for`, plugs a new
    /// PTY in at the same device path.
    fn unplug(&mut self) {
        use std::sync::atomic::Ordering;
        let device = self.device.as_ref().expect("an unpluggable line");
        // Both ends closed: the agent's next write fails, and what it had
        // written but the relay not read is gone.
        let (master, slave, path) = agent_pty();
        *self.agent_back.lock().unwrap() = master.try_clone().ok();
        drop(std::mem::replace(&mut self.agent_master, master));
        drop(std::mem::replace(&mut self.agent_slave, slave));
        let _ = std::fs::remove_file(device);
        std::thread::sleep(self.unplugged_for);
        std::os::unix::fs::symlink(&path, device).expect("a link to the new pty");
        self.unplugged.fetch_add(1, Ordering::SeqCst);
    }
}
