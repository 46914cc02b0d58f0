//! An authenticated, encrypted link: any [`Transport`] with a way back, wrapped in the
//! Noise handshake and records of [`rhocap_shared::secure`].
//!
//! Each (re)connection opens with a fresh handshake under the link key; then every write
//! of the ordinary framed stream goes out in `DATA` records of at most
//! [`MAX_RECORD_PLAINTEXT`] bytes, one record per flush at least, so a small message is
//! not held back. A host without the key cannot answer the handshake, and `open` fails
//! with the reason, which the stream loop retries with backoff like any refused link.

use super::transport::{LinkReader, LinkWriter, Transport};
use rhocap_shared::framing::FrameDecoder;
use rhocap_shared::secure::{Channel, Initiator, LinkKey, MAX_RECORD_BYTES, MAX_RECORD_PLAINTEXT};
use std::io::{self, Read, Write};
use std::path::Path;
use std::time::{Duration, Instant};

/// The longest a handshake may take before the connection is given up (and retried).
pub const HANDSHAKE_DEADLINE: Duration = Duration::from_secs(5);

/// Reads a link key file (`rhocap live --pair` writes one).
pub fn read_key_file(path: &Path) -> io::Result<LinkKey> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
    LinkKey::parse(&text).map_err(|e| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!("{}: {e}", path.display()),
        )
    })
}

/// `inner`, authenticated and encrypted under `key`.
#[derive(Debug)]
pub struct SecureTransport<T> {
    pub inner: T,
    pub key: LinkKey,
}

impl<T: Transport> Transport for SecureTransport<T> {
    fn open(&mut self) -> io::Result<LinkWriter> {
        let (mut w, mut r) = self.inner.open_duplex()?;
        let refused = |why: String| {
            io::Error::new(
                io::ErrorKind::PermissionDenied,
                format!("{}: {why}", self.inner.describe()),
            )
        };
        let (initiator, first) = Initiator::start(&self.key).map_err(|e| refused(e.to_string()))?;
        // A lone delimiter ends whatever partial record the host holds.
        w.write_all(&[0])?;
        w.write_all(&first)?;
        w.flush()?;
        let reply = read_record(&mut r, HANDSHAKE_DEADLINE).map_err(|e| refused(e.to_string()))?;
        let channel = initiator
            .finish(&reply)
            .map_err(|e| refused(e.to_string()))?;
        Ok(Box::new(SecureWriter {
            inner: w,
            channel,
            pending: Vec::with_capacity(MAX_RECORD_PLAINTEXT),
        }))
    }

    fn describe(&self) -> String {
        format!("{} (encrypted)", self.inner.describe())
    }
}

/// The first intact record's payload from `r`, within `deadline`.
fn read_record(r: &mut LinkReader, deadline: Duration) -> io::Result<Vec<u8>> {
    let t0 = Instant::now();
    let mut records = FrameDecoder::new(MAX_RECORD_BYTES);
    let mut buf = [0u8; 512];
    let mut got = None;
    let mut read = 0usize;
    while got.is_none() {
        if t0.elapsed() >= deadline {
            return Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "the host did not answer the handshake",
            ));
        }
        let n = match r.read(&mut buf) {
            Ok(0) => {
                return Err(io::Error::new(
                    io::ErrorKind::ConnectionAborted,
                    "the host closed the link during the handshake (does it hold this link's key?)",
                ));
            }
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                continue;
            }
            Err(e) => return Err(e),
        };
        read += n;
        // The host answers with one short record; a stream of anything else is not it.
        if read > 4 * MAX_RECORD_BYTES {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "the host sent no handshake reply",
            ));
        }
        records.push(&buf[..n], |f| {
            if let (Ok(p), None) = (f, &got) {
                got = Some(p.to_vec());
            }
        });
    }
    Ok(got.expect("loop ends with a record"))
}

/// Plaintext in, `DATA` records out.
struct SecureWriter {
    inner: LinkWriter,
    channel: Channel,
    pending: Vec<u8>,
}

impl SecureWriter {
    fn seal_pending(&mut self) -> io::Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let record = self
            .channel
            .seal(&self.pending)
            .map_err(|e| io::Error::other(e.to_string()))?;
        self.pending.clear();
        self.inner.write_all(&record)
    }
}

impl Write for SecureWriter {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let room = MAX_RECORD_PLAINTEXT - self.pending.len();
        let n = buf.len().min(room);
        self.pending.extend_from_slice(&buf[..n]);
        if self.pending.len() == MAX_RECORD_PLAINTEXT {
            self.seal_pending()?;
        }
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.seal_pending()?;
        self.inner.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::transport::TcpTransport;
    use rhocap_shared::secure::respond;
    use std::net::TcpListener;

    /// A host on loopback that answers the handshake with `key` and returns the plaintext
    /// of what arrives until the agent closes.
    fn host(key: LinkKey) -> (String, std::thread::JoinHandle<Result<Vec<u8>, String>>) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = l.local_addr().unwrap().to_string();
        let h = std::thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            let mut records = FrameDecoder::new(MAX_RECORD_BYTES);
            let mut channel: Option<Channel> = None;
            let mut plain = Vec::new();
            let mut buf = vec![0u8; 1 << 16];
            let mut err = None;
            loop {
                let n = s.read(&mut buf).unwrap();
                if n == 0 {
                    break;
                }
                let mut replies = Vec::new();
                records.push(&buf[..n], |f| {
                    let p = f.unwrap();
                    match &mut channel {
                        None => match respond(&key, p) {
                            Ok((c, reply)) => {
                                channel = Some(c);
                                replies.push(reply);
                            }
                            Err(e) => err = Some(e.to_string()),
                        },
                        Some(c) => plain.extend(c.open(p).unwrap()),
                    }
                });
                if let Some(e) = err {
                    return Err(e);
                }
                for r in replies {
                    s.write_all(&r).unwrap();
                }
            }
            Ok(plain)
        });
        (address, h)
    }

    #[test]
    fn what_is_written_arrives_whole_through_records_of_any_size() {
        let key = LinkKey::generate().unwrap();
        let (address, h) = host(key.clone());
        let mut t = SecureTransport {
            inner: TcpTransport { address },
            key,
        };
        assert!(t.describe().ends_with("(encrypted)"));
        let mut w = t.open().unwrap();
        let big: Vec<u8> = (0..3 * MAX_RECORD_PLAINTEXT + 17)
            .map(|i| (i % 251) as u8)
            .collect();
        let mut expected = Vec::new();
        for chunk in [&b"small"[..], &big, &[0], &[1, 2, 3]] {
            w.write_all(chunk).unwrap();
            w.flush().unwrap();
            expected.extend_from_slice(chunk);
        }
        drop(w);
        assert_eq!(h.join().unwrap().unwrap(), expected);
    }

    #[test]
    fn a_host_with_another_key_is_refused_with_a_reason() {
        let (address, h) = host(LinkKey::generate().unwrap());
        let mut t = SecureTransport {
            inner: TcpTransport { address },
            key: LinkKey::generate().unwrap(),
        };
        let e = match t.open() {
            Ok(_) => panic!("a host without the key opened the link"),
            Err(e) => e,
        };
        // The host drops the connection: the agent names the likely cause.
        assert!(e.to_string().contains("link's key"), "{e}");
        assert!(h.join().unwrap().unwrap_err().contains("handshake failed"));
    }

    #[test]
    fn key_files_are_read_and_bad_ones_named() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("link.key");
        let key = LinkKey::generate().unwrap();
        std::fs::write(&good, key.to_text()).unwrap();
        assert_eq!(read_key_file(&good).unwrap(), key);
        let bad = dir.path().join("bad.key");
        std::fs::write(&bad, "rhocap-link-key-v1 1234").unwrap();
        let e = read_key_file(&bad).unwrap_err().to_string();
        assert!(e.starts_with(&bad.display().to_string()), "{e}");
        let e = read_key_file(&dir.path().join("none.key"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.key"), "{e}");
    }
}
