//! Where the framed stream goes: a TCP connection, a serial line, or (for
//! tests) memory. A transport opens a fresh writer each time the link has
//! to be (re)established.

use std::io::{self, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

pub type LinkWriter = Box<dyn Write + Send>;
/// The link's way back, read only during an authenticated link's handshake.
pub type LinkReader = Box<dyn Read + Send>;

/// How long a link's reader waits for the host's answer in a handshake.
pub const HANDSHAKE_READ_TIMEOUT: Duration = Duration::from_secs(5);

pub trait Transport: Send {
    /// Opens the link (again). Errors are retried by the caller with backoff.
    fn open(&mut self) -> io::Result<LinkWriter>;
    /// Opens the link with its way back, for a handshake the host answers
    /// ([`super::secure::SecureTransport`]). Reads time out after
    /// [`HANDSHAKE_READ_TIMEOUT`] or sooner.
    fn open_duplex(&mut self) -> io::Result<(LinkWriter, LinkReader)> {
        Err(io::Error::new(
            io::ErrorKind::Unsupported,
            format!("{}: this link has no way back", self.describe()),
        ))
    }
    /// For messages: `tcp:host:port`, `serial:/dev/ttyUSB0@115200`.
    fn describe(&self) -> String;
}

#[derive(Debug, Clone)]
pub struct TcpTransport {
    pub address: String,
}

impl TcpTransport {
    fn connect(&self) -> io::Result<TcpStream> {
        let mut last = io::Error::new(io::ErrorKind::NotFound, "address resolves to nothing");
        for addr in self.address.to_socket_addrs()? {
            match TcpStream::connect_timeout(&addr, Duration::from_secs(3)) {
                Ok(s) => {
                    // Frames are written whole; waiting to coalesce only adds latency.
                    s.set_nodelay(true)?;
                    return Ok(s);
                }
                Err(e) => last = e,
            }
        }
        Err(last)
    }
}

impl Transport for TcpTransport {
    fn open(&mut self) -> io::Result<LinkWriter> {
        Ok(Box::new(self.connect()?))
    }

    fn open_duplex(&mut self) -> io::Result<(LinkWriter, LinkReader)> {
        let s = self.connect()?;
        let r = s.try_clone()?;
        r.set_read_timeout(Some(HANDSHAKE_READ_TIMEOUT))?;
        Ok((Box::new(s), Box::new(r)))
    }

    fn describe(&self) -> String {
        format!("tcp:{}", self.address)
    }
}

#[derive(Debug, Clone)]
pub struct SerialTransport {
    pub path: String,
    pub baud: u32,
}

impl SerialTransport {
    /// `timeout`: a write that makes no progress for this long means the line is gone.
    fn port(&self, timeout: Duration) -> io::Result<serialport::TTYPort> {
        serialport::new(&self.path, self.baud)
            .timeout(timeout)
            .open_native()
            .map_err(io::Error::from)
    }
}

impl Transport for SerialTransport {
    fn open(&mut self) -> io::Result<LinkWriter> {
        Ok(Box::new(self.port(Duration::from_secs(10))?))
    }

    fn open_duplex(&mut self) -> io::Result<(LinkWriter, LinkReader)> {
        let w = self.port(Duration::from_secs(10))?;
        let mut r = w.try_clone_native().map_err(io::Error::from)?;
        serialport::SerialPort::set_timeout(&mut r, HANDSHAKE_READ_TIMEOUT)
            .map_err(io::Error::from)?;
        Ok((Box::new(w), Box::new(r)))
    }

    fn describe(&self) -> String {
        format!("serial:{}@{}", self.path, self.baud)
    }
}

/// What a [`MemoryTransport`] saw: each connection's bytes.
#[derive(Debug, Default)]
pub struct MemoryLinkState {
    pub connections: Vec<Vec<u8>>,
    /// Fail this many `open` calls before succeeding.
    pub refuse_opens: usize,
    /// Cut the current connection once, after it has carried this many bytes
    /// (the write that crosses the mark is cut in the middle).
    pub cut_after_bytes: Option<usize>,
    /// While false, writes block: a link slower than the cameras.
    pub flowing: bool,
    pub opens: usize,
}

/// An in-memory link for tests: records bytes per connection, can refuse
/// connections, cut one mid-write, and stall.
#[derive(Debug, Clone)]
pub struct MemoryTransport {
    pub state: Arc<(Mutex<MemoryLinkState>, Condvar)>,
}

impl Default for MemoryTransport {
    fn default() -> Self {
        Self {
            state: Arc::new((
                Mutex::new(MemoryLinkState {
                    flowing: true,
                    ..Default::default()
                }),
                Condvar::new(),
            )),
        }
    }
}

impl MemoryTransport {
    pub fn set_flowing(&self, flowing: bool) {
        let (m, c) = &*self.state;
        m.lock().unwrap().flowing = flowing;
        c.notify_all();
    }

    pub fn with<T>(&self, f: impl FnOnce(&mut MemoryLinkState) -> T) -> T {
        f(&mut self.state.0.lock().unwrap())
    }
}

impl Transport for MemoryTransport {
    fn open(&mut self) -> io::Result<LinkWriter> {
        let mut s = self.state.0.lock().unwrap();
        s.opens += 1;
        if s.refuse_opens > 0 {
            s.refuse_opens -= 1;
            return Err(io::Error::new(io::ErrorKind::ConnectionRefused, "refused"));
        }
        s.connections.push(Vec::new());
        let index = s.connections.len() - 1;
        Ok(Box::new(MemoryWriter {
            state: self.state.clone(),
            index,
            dead: false,
        }))
    }

    fn describe(&self) -> String {
        "memory".into()
    }
}

struct MemoryWriter {
    state: Arc<(Mutex<MemoryLinkState>, Condvar)>,
    index: usize,
    dead: bool,
}

impl Write for MemoryWriter {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let (m, c) = &*self.state;
        let mut s = c.wait_while(m.lock().unwrap(), |s| !s.flowing).unwrap();
        // A cut connection stays dead; a newer one replaces it.
        if self.dead || s.connections.len() != self.index + 1 {
            return Err(io::ErrorKind::BrokenPipe.into());
        }
        let carried = s.connections[self.index].len();
        if let Some(limit) = s.cut_after_bytes
            && carried + buf.len() > limit
        {
            let n = limit.saturating_sub(carried);
            s.connections[self.index].extend_from_slice(&buf[..n]);
            s.cut_after_bytes = None;
            self.dead = true;
            return Err(io::ErrorKind::ConnectionReset.into());
        }
        s.connections[self.index].extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}
