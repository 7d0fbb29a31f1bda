//! Encrypted, authenticated framing over an async byte stream (after the handshake).
//!
//! One protocol message is postcard 1.x bytes `m`. Its frame is the plaintext
//! `u32 LE len(m) ‖ m`, cut into chunks of at most [`MAX_CHUNK`] bytes; each chunk is one
//! Noise transport message (AES-256-GCM, so at most 65535 bytes with its 16-byte
//! tag), sent as `u16 LE length ‖ ciphertext`. A chunk never spans two frames, and the
//! first chunk of a frame holds at least its 4-byte length.
//!
//! Every chunk is authenticated under the session key with an implicit counter, so a
//! byte changed, dropped, replayed or reordered on the wire fails decryption and ends
//! the connection. The frame length is authenticated too (it is inside the first
//! chunk) and is checked against the connection's limit before a byte of the message
//! is allocated; a chunk on the wire is never more than 64 KiB, so a peer cannot make
//! us allocate by lying about a length.

use serde::de::DeserializeOwned;
use serde::Serialize;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

/// The largest Noise message (ciphertext with tag).
pub const MAX_NOISE_MESSAGE: usize = 65535;
/// Poly1305's tag.
pub const TAG_LEN: usize = 16;
/// The largest plaintext of one chunk.
pub const MAX_CHUNK: usize = MAX_NOISE_MESSAGE - TAG_LEN;
/// The largest frame accepted until the peer's role is known.
pub const MAX_HANDSHAKE_FRAME: u32 = 4096;
/// The largest frame accepted after authentication (a scene of ~16 million particles).
pub const MAX_FRAME: u32 = 1 << 30;
/// Buffers of up to this many bytes are kept for the next frame: a chunk of the scene's
/// files (4 MiB, `kugel_shared::content::CHUNK_SIZE`) then lands in pages already mapped
/// instead of fresh ones, whose first touch costs more than the copy itself. A frame
/// larger than [`SMALL_FRAME`] keeps its buffers only while large frames keep coming.
const KEEP_BUFFER: usize = 8 << 20;
/// Frames up to this size release a large buffer kept from an earlier frame.
const SMALL_FRAME: usize = 1 << 20;
/// Received-frame buffers given back with [`Connection::recycle`] and kept for reuse.
const SPARE_BUFFERS: usize = 16;

/// Why a connection was dropped.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
    #[error("frame of {len} bytes exceeds the limit of {limit} bytes")]
    Oversized { len: u32, limit: u32 },
    #[error("connection closed in the middle of a frame ({have} of {want} bytes received)")]
    Truncated { have: usize, want: usize },
    #[error("undecodable message: {0}")]
    Decode(String),
    #[error("message has {0} trailing bytes after its end")]
    Trailing(usize),
    #[error("not a Kugel peer (wrong magic number)")]
    BadMagic,
    #[error("protocol version {theirs}, this program speaks {ours}: use matching kugel and kugel-worker builds")]
    Version { theirs: u32, ours: u32 },
    #[error("authentication failed: the peer does not hold the same token (check KUGEL_TOKEN or --token-file on both sides)")]
    BadProof,
    #[error("a frame failed authentication (altered, replayed or reordered on the wire): {0}")]
    Tampered(String),
    #[error("malformed frame: {0}")]
    Malformed(&'static str),
    #[error("unexpected message {got} while waiting for {expected}")]
    Unexpected { got: String, expected: &'static str },
    #[error("peer closed the connection while waiting for {0}")]
    Closed(&'static str),
    #[error("timed out waiting for {0}")]
    Timeout(&'static str),
}

/// One end of an encrypted, framed connection: owns the stream, the Noise session and
/// read and write buffers.
///
/// `read_frame` is cancellation safe (it only awaits `read`; received bytes, decrypted
/// chunks and the cipher state live in `self` and change only between awaits), so it can
/// sit in a `tokio::select!` beside timers and channels. `write_frame` only encrypts into
/// the write buffer; `flush` sends it, so several messages leave in one system call.
pub struct Connection<S> {
    stream: S,
    noise: snow::TransportState,
    /// Received ciphertext; `rbuf[start..]` is not yet decrypted.
    rbuf: Vec<u8>,
    start: usize,
    /// Decrypted bytes of the frame being received (its 4-byte length first).
    plain: Vec<u8>,
    /// Bytes of `plain` decrypted so far (beyond them, `plain` holds stale bytes: a
    /// reused buffer is not zeroed before it is decrypted into).
    plen: usize,
    /// Buffers for the plaintext of the next frames received (see [`Connection::recycle`]).
    spares: Vec<Vec<u8>>,
    /// Encrypted bytes to send: `wbuf[..wlen]` (the rest is stale, never zeroed again).
    wbuf: Vec<u8>,
    wlen: usize,
    /// Scratch for the plaintext of outgoing frames.
    out_plain: Vec<u8>,
    max_frame: u32,
}

/// A received frame's plaintext: one message's postcard bytes (`payload`), in a buffer
/// that can go back to its connection ([`Connection::recycle`]) once used.
pub struct Frame {
    /// `buf[..len]`: the frame's 4-byte length, then its payload (stale bytes after).
    buf: Vec<u8>,
    len: usize,
}

impl Frame {
    pub fn payload(&self) -> &[u8] {
        &self.buf[4..self.len]
    }

    pub fn payload_mut(&mut self) -> &mut [u8] {
        &mut self.buf[4..self.len]
    }

    /// Decode the payload as one message `T`, all of it.
    pub fn decode<T: DeserializeOwned>(&self) -> Result<T, ProtocolError> {
        match postcard::take_from_bytes::<T>(self.payload()) {
            Err(e) => Err(ProtocolError::Decode(e.to_string())),
            Ok((_, rest)) if !rest.is_empty() => Err(ProtocolError::Trailing(rest.len())),
            Ok((msg, _)) => Ok(msg),
        }
    }

    /// The buffer, for [`Connection::recycle`].
    pub fn into_buffer(self) -> Vec<u8> {
        self.buf
    }

    #[cfg(test)]
    pub(crate) fn for_tests(payload: &[u8]) -> Frame {
        let mut buf = (payload.len() as u32).to_le_bytes().to_vec();
        buf.extend_from_slice(payload);
        Frame { len: buf.len(), buf }
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin> Connection<S> {
    /// A connection over `stream` with the session `noise` from a completed handshake,
    /// accepting frames up to [`MAX_HANDSHAKE_FRAME`] until [`Connection::set_max_frame`].
    pub fn new(stream: S, noise: snow::TransportState) -> Connection<S> {
        Connection {
            stream,
            noise,
            rbuf: Vec::with_capacity(8192),
            start: 0,
            plain: Vec::new(),
            plen: 0,
            spares: Vec::new(),
            wbuf: Vec::with_capacity(8192),
            wlen: 0,
            out_plain: Vec::new(),
            max_frame: MAX_HANDSHAKE_FRAME,
        }
    }

    pub fn set_max_frame(&mut self, limit: u32) {
        self.max_frame = limit;
    }

    pub fn get_ref(&self) -> &S {
        &self.stream
    }

    /// The next message, or `None` if the peer closed the connection between frames. A
    /// close inside a frame is [`ProtocolError::Truncated`].
    pub async fn read_frame<T: DeserializeOwned>(&mut self) -> Result<Option<T>, ProtocolError> {
        let Some(frame) = self.read_raw_frame().await? else {
            return Ok(None);
        };
        let msg = frame.decode::<T>();
        self.recycle(frame.into_buffer());
        msg.map(Some)
    }

    /// The next frame's plaintext, undecoded (`None` as for [`Connection::read_frame`]),
    /// for a message whose bytes the caller uses in place: a scene chunk is checked
    /// and written from this buffer, without a copy. Cancellation safe, as `read_frame`.
    pub async fn read_raw_frame(&mut self) -> Result<Option<Frame>, ProtocolError> {
        loop {
            if let Some(frame) = self.parse_frame()? {
                return Ok(Some(frame));
            }
            if self.start > 0 {
                self.rbuf.drain(..self.start);
                self.start = 0;
            }
            // At most one Noise message is ever buffered beyond what was read.
            self.rbuf
                .reserve((2 + MAX_NOISE_MESSAGE).saturating_sub(self.rbuf.len()).min(1 << 16));
            // `read_buf` appends only when data has arrived, so dropping this future
            // midway (a `select!` taking another branch) loses nothing.
            let n = self.stream.read_buf(&mut self.rbuf).await?;
            if n == 0 {
                let have = self.plen + self.rbuf.len();
                if have == 0 {
                    return Ok(None);
                }
                return Err(ProtocolError::Truncated {
                    have,
                    want: self.wanted_len(),
                });
            }
        }
    }

    /// Bytes of the frame being received, as far as known (for error messages).
    fn wanted_len(&self) -> usize {
        if self.plen >= 4 {
            4 + u32::from_le_bytes(self.plain[..4].try_into().expect("4 bytes")) as usize
        } else {
            4
        }
    }

    /// Give back a frame's buffer (from [`Frame::into_buffer`]) for the frames to come;
    /// kept if there is room and it is not larger than a chunk frame needs.
    pub fn recycle(&mut self, buf: Vec<u8>) {
        // Not cleared: its length stays, so the next frame decrypts into it without
        // zeroing it first.
        if self.spares.len() < SPARE_BUFFERS && buf.capacity() <= KEEP_BUFFER && buf.capacity() > 0 {
            self.spares.push(buf);
        }
    }

    /// Drop the kept buffers (after the scene's transfer, when frames are small again).
    pub fn release_buffers(&mut self) {
        self.spares = Vec::new();
        if self.plen == 0 {
            self.plain = Vec::new();
        }
    }

    /// Decrypt every complete chunk in the buffer; return the frame once it is complete.
    fn parse_frame(&mut self) -> Result<Option<Frame>, ProtocolError> {
        loop {
            let avail = &self.rbuf[self.start..];
            if avail.len() < 2 {
                return Ok(None);
            }
            let clen = u16::from_le_bytes([avail[0], avail[1]]) as usize;
            if clen < TAG_LEN {
                return Err(ProtocolError::Malformed("chunk shorter than its tag"));
            }
            if avail.len() < 2 + clen {
                return Ok(None);
            }
            let first = self.plen == 0;
            let at = self.plen;
            let n = clen - TAG_LEN;
            if first && n < 4 {
                return Err(ProtocolError::Malformed("first chunk shorter than the frame length"));
            }
            if !first {
                // The length was checked when the first chunk arrived.
                let want = self.wanted_len();
                if at + n > want {
                    return Err(ProtocolError::Malformed("chunk runs past the end of its frame"));
                }
            }
            if first && self.plain.capacity() == 0 {
                if let Some(b) = self.spares.pop() {
                    self.plain = b;
                }
            }
            if self.plain.len() < at + n {
                self.plain.resize(at + n, 0);
            }
            let cipher = &self.rbuf[self.start + 2..self.start + 2 + clen];
            let got = self
                .noise
                .read_message(cipher, &mut self.plain[at..at + n])
                .map_err(|e| ProtocolError::Tampered(e.to_string()))?;
            debug_assert_eq!(got, n);
            self.plen = at + n;
            self.start += 2 + clen;
            if first {
                let len = u32::from_le_bytes(self.plain[..4].try_into().expect("4 bytes"));
                if len > self.max_frame {
                    return Err(ProtocolError::Oversized {
                        len,
                        limit: self.max_frame,
                    });
                }
                if self.plen > 4 + len as usize {
                    return Err(ProtocolError::Malformed("chunk runs past the end of its frame"));
                }
                self.plain.reserve((4 + len as usize).saturating_sub(self.plain.len()));
            }
            if self.plen == self.wanted_len() {
                let len = std::mem::replace(&mut self.plen, 0);
                return Ok(Some(Frame {
                    buf: std::mem::take(&mut self.plain),
                    len,
                }));
            }
        }
    }

    /// Encode and encrypt a message into the write buffer; [`Connection::flush`] sends it.
    pub fn write_frame<T: Serialize>(&mut self, msg: &T) -> Result<(), ProtocolError> {
        let mut plain = std::mem::take(&mut self.out_plain);
        plain.clear();
        plain.extend_from_slice(&[0; 4]);
        plain = postcard::to_extend(msg, plain).map_err(|e| ProtocolError::Decode(e.to_string()))?;
        let len = u32::try_from(plain.len() - 4)
            .ok()
            .filter(|&l| l <= MAX_FRAME)
            .ok_or(ProtocolError::Decode("message longer than the frame limit".into()))?;
        plain[..4].copy_from_slice(&len.to_le_bytes());
        let at = self.wlen;
        let mut result = Ok(());
        for chunk in plain.chunks(MAX_CHUNK) {
            if let Err(e) = self.seal(chunk) {
                self.wlen = at;
                result = Err(e);
                break;
            }
        }
        // Keep the scratch for the next large frame (a chunk of the scene's files); a small
        // frame after large ones releases it.
        if plain.capacity() > KEEP_BUFFER || (plain.len() <= SMALL_FRAME && plain.capacity() > SMALL_FRAME) {
            plain = Vec::new();
        }
        self.out_plain = plain;
        result
    }

    /// Encrypt a frame whose payload is `head ‖ tail` into the write buffer, as
    /// [`Connection::write_frame`] would a message that encodes to those bytes, without
    /// first copying `tail` (a chunk of the scene's files) into one plaintext.
    pub fn write_frame_parts(&mut self, head: &[u8], tail: &[u8]) -> Result<(), ProtocolError> {
        let len = u32::try_from(head.len() + tail.len())
            .ok()
            .filter(|&l| l <= MAX_FRAME)
            .ok_or(ProtocolError::Decode("message longer than the frame limit".into()))?;
        let mut pre = std::mem::take(&mut self.out_plain);
        pre.clear();
        pre.extend_from_slice(&len.to_le_bytes());
        pre.extend_from_slice(head);
        let total = pre.len() + tail.len();
        let mut scratch = Vec::new();
        let mut result = Ok(());
        let mut at = 0;
        let wstart = self.wlen;
        while at < total {
            let end = (at + MAX_CHUNK).min(total);
            let plain: &[u8] = if end <= pre.len() {
                &pre[at..end]
            } else if at >= pre.len() {
                &tail[at - pre.len()..end - pre.len()]
            } else {
                scratch.clear();
                scratch.extend_from_slice(&pre[at..]);
                scratch.extend_from_slice(&tail[..end - pre.len()]);
                &scratch
            };
            if let Err(e) = self.seal(plain) {
                self.wlen = wstart;
                result = Err(e);
                break;
            }
            at = end;
        }
        if pre.capacity() <= SMALL_FRAME {
            self.out_plain = pre;
        }
        result
    }

    /// Encrypt one chunk (at most [`MAX_CHUNK`] bytes) onto the end of the write buffer.
    fn seal(&mut self, plain: &[u8]) -> Result<(), ProtocolError> {
        let (w, clen) = (self.wlen, plain.len() + TAG_LEN);
        if self.wbuf.len() < w + 2 + clen {
            self.wbuf.resize(w + 2 + clen, 0);
        }
        self.wbuf[w..w + 2].copy_from_slice(&(clen as u16).to_le_bytes());
        self.noise
            .write_message(plain, &mut self.wbuf[w + 2..w + 2 + clen])
            .map_err(|e| ProtocolError::Decode(format!("encryption failed: {e}")))?;
        self.wlen = w + 2 + clen;
        Ok(())
    }

    /// Send everything written so far.
    pub async fn flush(&mut self) -> Result<(), ProtocolError> {
        if self.wlen > 0 {
            self.stream.write_all(&self.wbuf[..self.wlen]).await?;
            let small = self.wlen <= SMALL_FRAME;
            self.wlen = 0;
            if self.wbuf.capacity() > 2 * KEEP_BUFFER || (small && self.wbuf.capacity() > SMALL_FRAME) {
                self.wbuf = Vec::new();
            }
        }
        self.stream.flush().await?;
        Ok(())
    }

    /// Write one message and flush.
    pub async fn send<T: Serialize>(&mut self, msg: &T) -> Result<(), ProtocolError> {
        self.write_frame(msg)?;
        self.flush().await
    }

    /// Bytes waiting in the write buffer.
    pub fn pending_write(&self) -> usize {
        self.wlen
    }
}

/// Wait for the next frame, treating a clean close and a timeout as errors naming what
/// was expected.
pub async fn expect_frame<S, T>(
    conn: &mut Connection<S>,
    expected: &'static str,
    timeout: std::time::Duration,
) -> Result<T, ProtocolError>
where
    S: AsyncRead + AsyncWrite + Unpin,
    T: DeserializeOwned,
{
    match tokio::time::timeout(timeout, conn.read_frame::<T>()).await {
        Err(_) => Err(ProtocolError::Timeout(expected)),
        Ok(Ok(Some(m))) => Ok(m),
        Ok(Ok(None)) => Err(ProtocolError::Closed(expected)),
        Ok(Err(e)) => Err(e),
    }
}

#[cfg(test)]
mod tests;
