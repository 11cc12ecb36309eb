//! PyRPL's monitor protocol: how a host reads and writes the FPGA's 32-bit registers on
//! a Red Pitaya over TCP (the board's `monitor_server`, port 2222 by default).
//!
//! Every request starts with an 8-byte header: one command byte (`r` read, `w` write,
//! `c` close), a zero byte, the number of 32-bit words as a little-endian `u16`, and the
//! byte address of the first word as a little-endian `u32`. A read is answered by the
//! header echoed and then the words; a write carries its words after the header and is
//! answered by the header echoed. Words are little-endian and consecutive words sit 4
//! bytes apart. A client that gets back anything but its own header is out of step with
//! the server and must not trust what follows (PyRPL's `redpitaya_client.py` empties the
//! socket and retries). Written from those facts; none of PyRPL's code is used.

use std::io::{Read, Write};

/// The monitor server's default port.
pub const DEFAULT_PORT: u16 = 2222;

/// The header's length, bytes.
pub const HEADER_LEN: usize = 8;

/// The most words one read may ask for (the length field's range).
pub const MAX_READ_WORDS: usize = 65_535;

/// The most words one write carries (PyRPL's client stops two short of the field's range).
pub const MAX_WRITE_WORDS: usize = 65_533;

/// What a request asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// `r`: read words.
    Read,
    /// `w`: write words.
    Write,
    /// `c`: close the connection.
    Close,
}

impl Command {
    fn byte(self) -> u8 {
        match self {
            Command::Read => b'r',
            Command::Write => b'w',
            Command::Close => b'c',
        }
    }
}

/// One request's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// The command.
    pub command: Command,
    /// Words that follow (write) or are asked for (read).
    pub words: u16,
    /// Byte address of the first word.
    pub address: u32,
}

impl Header {
    /// The header's bytes.
    pub fn to_bytes(self) -> [u8; HEADER_LEN] {
        let [l0, l1] = self.words.to_le_bytes();
        let [a0, a1, a2, a3] = self.address.to_le_bytes();
        [self.command.byte(), 0, l0, l1, a0, a1, a2, a3]
    }

    /// Parses a header, or says what is wrong with it.
    pub fn parse(bytes: [u8; HEADER_LEN]) -> Result<Self, MonitorError> {
        let command = match bytes[0] {
            b'r' => Command::Read,
            b'w' => Command::Write,
            b'c' => Command::Close,
            other => return Err(MonitorError::UnknownCommand { byte: other }),
        };
        if bytes[1] != 0 {
            return Err(MonitorError::BadHeader { bytes });
        }
        Ok(Self {
            command,
            words: u16::from_le_bytes([bytes[2], bytes[3]]),
            address: u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]),
        })
    }
}

/// What went wrong on a monitor link.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    /// The socket failed or closed.
    #[error("the monitor link failed: {0}")]
    Io(#[from] std::io::Error),
    /// A header with a command byte the protocol does not have.
    #[error("the monitor link sent command byte 0x{byte:02x}, which is none of r, w, c")]
    UnknownCommand {
        /// The byte.
        byte: u8,
    },
    /// A header whose reserved byte is not 0.
    #[error("the monitor link sent a malformed header {bytes:02x?}")]
    BadHeader {
        /// The header.
        bytes: [u8; HEADER_LEN],
    },
    /// The server answered with another header than the request's.
    #[error("the monitor server is out of step: it answered {got:02x?} to the request {sent:02x?}")]
    OutOfStep {
        /// The request's header.
        sent: [u8; HEADER_LEN],
        /// What came back.
        got: [u8; HEADER_LEN],
    },
    /// A request larger than one transaction can carry.
    #[error("{words} words in one {what}: the protocol carries at most {max}")]
    TooLong {
        /// What was asked.
        what: &'static str,
        /// Its length.
        words: usize,
        /// The limit.
        max: usize,
    },
    /// An address that is not word aligned or runs past the 32-bit space.
    #[error("address 0x{address:08x} with {words} words is not a word-aligned range")]
    BadAddress {
        /// The address.
        address: u32,
        /// Its length.
        words: usize,
    },
    /// The register map refused an access.
    #[error("register 0x{address:08x}: {reason}")]
    Register {
        /// The address.
        address: u32,
        /// Why.
        reason: String,
    },
}

/// Whether `words` consecutive words from `address` are a word-aligned range.
fn check_range(address: u32, words: usize) -> Result<(), MonitorError> {
    let end = u64::from(address) + 4 * words as u64;
    if !address.is_multiple_of(4) || end > 1 << 32 {
        return Err(MonitorError::BadAddress { address, words });
    }
    Ok(())
}

/// The addresses of `words` consecutive words from `address`, if the range is sound.
fn word_addresses(address: u32, words: usize) -> Result<impl Iterator<Item = u32>, MonitorError> {
    check_range(address, words)?;
    Ok((0..words as u32).map(move |i| address + 4 * i))
}

/// A client of the monitor protocol over any byte stream (a `TcpStream` to a board).
#[derive(Debug)]
pub struct MonitorClient<S> {
    stream: S,
}

impl<S: Read + Write> MonitorClient<S> {
    /// A client over `stream`.
    pub fn new(stream: S) -> Self {
        Self { stream }
    }

    /// Reads `words` consecutive registers from `address`.
    pub fn reads(&mut self, address: u32, words: usize) -> Result<Vec<u32>, MonitorError> {
        if words > MAX_READ_WORDS {
            return Err(MonitorError::TooLong {
                what: "read",
                words,
                max: MAX_READ_WORDS,
            });
        }
        check_range(address, words)?;
        let header = Header {
            command: Command::Read,
            words: words as u16,
            address,
        }
        .to_bytes();
        self.stream.write_all(&header)?;
        self.stream.flush()?;
        self.expect_echo(header)?;
        let mut body = vec![0u8; 4 * words];
        self.stream.read_exact(&mut body)?;
        Ok(body
            .chunks_exact(4)
            .map(|w| u32::from_le_bytes([w[0], w[1], w[2], w[3]]))
            .collect())
    }

    /// Reads one register.
    pub fn read(&mut self, address: u32) -> Result<u32, MonitorError> {
        Ok(self.reads(address, 1)?[0])
    }

    /// Writes consecutive registers from `address`.
    pub fn writes(&mut self, address: u32, values: &[u32]) -> Result<(), MonitorError> {
        if values.len() > MAX_WRITE_WORDS {
            return Err(MonitorError::TooLong {
                what: "write",
                words: values.len(),
                max: MAX_WRITE_WORDS,
            });
        }
        check_range(address, values.len())?;
        let header = Header {
            command: Command::Write,
            words: values.len() as u16,
            address,
        }
        .to_bytes();
        let mut message = Vec::with_capacity(HEADER_LEN + 4 * values.len());
        message.extend_from_slice(&header);
        for v in values {
            message.extend_from_slice(&v.to_le_bytes());
        }
        self.stream.write_all(&message)?;
        self.stream.flush()?;
        self.expect_echo(header)
    }

    /// Writes one register.
    pub fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError> {
        self.writes(address, &[value])
    }

    /// Tells the server this connection is done.
    pub fn close(mut self) -> Result<(), MonitorError> {
        let header = Header {
            command: Command::Close,
            words: 0,
            address: 0,
        };
        self.stream.write_all(&header.to_bytes())?;
        Ok(self.stream.flush()?)
    }

    fn expect_echo(&mut self, sent: [u8; HEADER_LEN]) -> Result<(), MonitorError> {
        let mut got = [0u8; HEADER_LEN];
        self.stream.read_exact(&mut got)?;
        if got == sent {
            Ok(())
        } else {
            Err(MonitorError::OutOfStep { sent, got })
        }
    }
}

/// What a monitor server serves: 32-bit registers by byte address.
pub trait RegisterBus {
    /// The register at `address`.
    fn read(&mut self, address: u32) -> Result<u32, MonitorError>;
    /// Sets the register at `address`.
    fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError>;
    /// Called by [`serve`] as each request arrives, before its words: a server that
    /// models time (or faults) per request does it here.
    fn request(&mut self, _command: Command, _words: usize) -> Result<(), MonitorError> {
        Ok(())
    }
}

impl<S: Read + Write> RegisterBus for MonitorClient<S> {
    fn read(&mut self, address: u32) -> Result<u32, MonitorError> {
        MonitorClient::read(self, address)
    }

    fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError> {
        MonitorClient::write(self, address, value)
    }
}

/// Serves one connection until the client closes it (or the stream ends): each request
/// on `bus`, each answer as the protocol gives it. A malformed request, or a register
/// the bus refuses, ends the connection with that error, as nothing after it on the
/// stream can be trusted.
pub fn serve<S: Read + Write, B: RegisterBus>(
    stream: &mut S,
    bus: &mut B,
) -> Result<(), MonitorError> {
    loop {
        let mut bytes = [0u8; HEADER_LEN];
        match stream.read_exact(&mut bytes) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(()),
            Err(e) => return Err(e.into()),
        }
        let header = Header::parse(bytes)?;
        let words = usize::from(header.words);
        bus.request(header.command, words)?;
        match header.command {
            Command::Close => return Ok(()),
            Command::Read => {
                let mut reply = Vec::with_capacity(HEADER_LEN + 4 * words);
                reply.extend_from_slice(&bytes);
                for a in word_addresses(header.address, words)? {
                    reply.extend_from_slice(&bus.read(a)?.to_le_bytes());
                }
                stream.write_all(&reply)?;
            }
            Command::Write => {
                let mut body = vec![0u8; 4 * words];
                stream.read_exact(&mut body)?;
                for (a, w) in word_addresses(header.address, words)?.zip(body.chunks_exact(4)) {
                    bus.write(a, u32::from_le_bytes([w[0], w[1], w[2], w[3]]))?;
                }
                stream.write_all(&bytes)?;
            }
        }
        stream.flush()?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;
    use std::net::{TcpListener, TcpStream};

    /// Plain memory, refusing one address to show how a refusal travels.
    #[derive(Default)]
    struct Memory(HashMap<u32, u32>);

    impl RegisterBus for Memory {
        fn read(&mut self, address: u32) -> Result<u32, MonitorError> {
            Ok(self.0.get(&address).copied().unwrap_or(0))
        }
        fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError> {
            if address == 0x4030_0208 {
                return Err(MonitorError::Register {
                    address,
                    reason: "read-only".into(),
                });
            }
            self.0.insert(address, value);
            Ok(())
        }
    }

    #[test]
    fn headers_are_the_protocols_bytes() {
        let h = Header {
            command: Command::Read,
            words: 0x0102,
            address: 0x4030_0200,
        };
        assert_eq!(h.to_bytes(), [b'r', 0, 0x02, 0x01, 0x00, 0x02, 0x30, 0x40]);
        assert_eq!(Header::parse(h.to_bytes()).unwrap(), h);
        assert!(matches!(
            Header::parse([b'x', 0, 0, 0, 0, 0, 0, 0]),
            Err(MonitorError::UnknownCommand { byte: b'x' })
        ));
        assert!(matches!(
            Header::parse([b'r', 1, 0, 0, 0, 0, 0, 0]),
            Err(MonitorError::BadHeader { .. })
        ));
    }

    #[test]
    fn a_client_and_a_server_on_loopback_read_back_what_was_written() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let mut memory = Memory::default();
            let first = {
                let (mut stream, _) = listener.accept().unwrap();
                serve(&mut stream, &mut memory)
            };
            // The refused write ended the connection; the next one is served afresh.
            let (mut stream, _) = listener.accept().unwrap();
            let second = serve(&mut stream, &mut memory);
            (first, second, memory)
        });
        let stream = TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let mut client = MonitorClient::new(stream);
        let words: Vec<u32> = (0..112).map(|i| 0x1000_0000 + i * 0x0101).collect();
        client.writes(0x4030_8000, &words).unwrap();
        assert_eq!(client.reads(0x4030_8000, 112).unwrap(), words);
        client.write(0x4030_0100, 1023).unwrap();
        assert_eq!(client.read(0x4030_0100).unwrap(), 1023);
        assert!(matches!(
            client.reads(0x4030_0101, 1),
            Err(MonitorError::BadAddress { .. })
        ));
        // A refused register: the server ends the connection, the client sees it closed.
        assert!(client.write(0x4030_0208, 7).is_err());
        let stream = TcpStream::connect(addr).unwrap();
        let mut client = MonitorClient::new(stream);
        assert_eq!(client.read(0x4030_0100).unwrap(), 1023);
        client.close().unwrap();
        let (first, second, memory) = server.join().unwrap();
        assert!(matches!(
            first,
            Err(MonitorError::Register {
                address: 0x4030_0208,
                ..
            })
        ));
        assert!(second.is_ok());
        assert_eq!(memory.0.len(), 113);
    }

    #[test]
    fn a_server_that_answers_another_header_is_out_of_step() {
        // A canned stream: the client's request goes to `written`, the reply is fixed.
        struct Canned {
            reply: std::io::Cursor<Vec<u8>>,
            written: Vec<u8>,
        }
        impl Read for Canned {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                self.reply.read(buf)
            }
        }
        impl Write for Canned {
            fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
                self.written.extend_from_slice(buf);
                Ok(buf.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let mut reply = Header {
            command: Command::Read,
            words: 1,
            address: 0x4030_0104,
        }
        .to_bytes()
        .to_vec();
        reply.extend_from_slice(&[1, 0, 0, 0]);
        let mut client = MonitorClient::new(Canned {
            reply: std::io::Cursor::new(reply),
            written: Vec::new(),
        });
        let err = client.read(0x4030_0100).unwrap_err();
        assert!(matches!(err, MonitorError::OutOfStep { .. }), "{err}");
        assert!(err.to_string().contains("out of step"));
    }
}
