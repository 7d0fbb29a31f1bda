//! Length-prefixed framing over an async byte stream.
//!
//! A frame is a little-endian `u32` payload length followed by the payload: one message
//! encoded with postcard 1.x. The length is checked against the connection's limit
//! before a single byte of the payload is allocated, so a peer cannot make us allocate
//! by lying about a length. Before authentication the limit is
//! [`MAX_HANDSHAKE_FRAME`]; after it, [`MAX_FRAME`] (the scene, which can be large,
//! travels in one frame).

use serde::de::DeserializeOwned;
use serde::Serialize;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

/// The largest frame accepted before the peer has authenticated.
pub const MAX_HANDSHAKE_FRAME: u32 = 4096;
/// The largest frame accepted after authentication (a scene of ~16 million particles).
pub const MAX_FRAME: u32 = 1 << 30;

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
    #[error("unexpected message {got} while waiting for {expected}")]
    Unexpected { got: String, expected: &'static str },
    #[error("peer closed the connection while waiting for {0}")]
    Closed(&'static str),
    #[error("timed out waiting for {0}")]
    Timeout(&'static str),
}

/// One end of a framed connection: owns the stream, a read buffer and a write buffer.
///
/// `read_frame` is cancellation safe (it only awaits `read`, and keeps partial frames in
/// its buffer), so it can sit in a `tokio::select!` beside timers and channels.
/// `write_frame` only encodes into the write buffer; `flush` sends it, so several
/// messages leave in one system call.
pub struct Connection<S> {
    stream: S,
    rbuf: Vec<u8>,
    /// Start of unconsumed bytes in `rbuf`; bytes `rbuf[start..]` are received, unparsed.
    start: usize,
    wbuf: Vec<u8>,
    max_frame: u32,
}

impl<S: AsyncRead + AsyncWrite + Unpin> Connection<S> {
    /// A connection accepting frames up to [`MAX_HANDSHAKE_FRAME`] until
    /// [`Connection::set_max_frame`] raises it after authentication.
    pub fn new(stream: S) -> Connection<S> {
        Connection {
            stream,
            rbuf: Vec::with_capacity(8192),
            start: 0,
            wbuf: Vec::with_capacity(8192),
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
        loop {
            if let Some(msg) = self.parse_frame()? {
                return Ok(Some(msg));
            }
            let have = self.rbuf.len() - self.start;
            // Make room: drop consumed bytes, then make sure there is spare capacity. The
            // frame length was checked in `parse_frame`, so this never grows beyond it.
            if self.start > 0 {
                self.rbuf.drain(..self.start);
                self.start = 0;
            }
            let want = self.wanted_len();
            let spare = want.saturating_sub(self.rbuf.len()).clamp(4096, 1 << 20);
            self.rbuf.reserve(spare);
            // `read_buf` appends to the Vec only when data has arrived, so dropping this
            // future midway (a `select!` taking another branch) loses nothing.
            let n = self.stream.read_buf(&mut self.rbuf).await?;
            if n == 0 {
                if have == 0 {
                    return Ok(None);
                }
                return Err(ProtocolError::Truncated { have, want });
            }
        }
    }

    /// Bytes of the frame being received (header plus payload), as far as known.
    fn wanted_len(&self) -> usize {
        let avail = &self.rbuf[self.start..];
        if avail.len() < 4 {
            return 4;
        }
        4 + u32::from_le_bytes([avail[0], avail[1], avail[2], avail[3]]) as usize
    }

    /// Decode one complete frame from the buffer, if there is one. The length is checked
    /// against the limit as soon as its four bytes are in.
    fn parse_frame<T: DeserializeOwned>(&mut self) -> Result<Option<T>, ProtocolError> {
        let avail = &self.rbuf[self.start..];
        if avail.len() < 4 {
            return Ok(None);
        }
        let len = u32::from_le_bytes([avail[0], avail[1], avail[2], avail[3]]);
        if len > self.max_frame {
            return Err(ProtocolError::Oversized {
                len,
                limit: self.max_frame,
            });
        }
        if avail.len() < 4 + len as usize {
            return Ok(None);
        }
        let payload = &avail[4..4 + len as usize];
        let (msg, rest) = postcard::take_from_bytes::<T>(payload).map_err(|e| ProtocolError::Decode(e.to_string()))?;
        if !rest.is_empty() {
            return Err(ProtocolError::Trailing(rest.len()));
        }
        self.start += 4 + len as usize;
        Ok(Some(msg))
    }

    /// Encode a message into the write buffer; [`Connection::flush`] sends it.
    pub fn write_frame<T: Serialize>(&mut self, msg: &T) -> Result<(), ProtocolError> {
        let at = self.wbuf.len();
        self.wbuf.extend_from_slice(&[0; 4]);
        let wbuf = std::mem::take(&mut self.wbuf);
        self.wbuf = postcard::to_extend(msg, wbuf).map_err(|e| ProtocolError::Decode(e.to_string()))?;
        let len = u32::try_from(self.wbuf.len() - at - 4)
            .map_err(|_| ProtocolError::Decode("message longer than 4 GiB".into()))?;
        self.wbuf[at..at + 4].copy_from_slice(&len.to_le_bytes());
        Ok(())
    }

    /// Send everything written so far.
    pub async fn flush(&mut self) -> Result<(), ProtocolError> {
        if !self.wbuf.is_empty() {
            self.stream.write_all(&self.wbuf).await?;
            self.wbuf.clear();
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
        self.wbuf.len()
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
mod tests {
    use super::*;
    use crate::canonical::tile_from_canonical;
    use crate::message::{Bytes, TileResult, WorkerMsg};
    use kugel_shared::image::{Pixel, Tile, TileImage};

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    #[test]
    fn frames_round_trip_across_arbitrary_splits() {
        rt().block_on(async {
            let (a, b) = tokio::io::duplex(7); // a tiny pipe forces partial reads
            let mut tx = Connection::new(a);
            tx.set_max_frame(MAX_FRAME);
            let mut rx = Connection::new(b);
            rx.set_max_frame(MAX_FRAME);
            let tile = Tile {
                x0: 1,
                y0: 2,
                width: 3,
                height: 1,
            };
            let image = TileImage {
                tile,
                pixels: vec![
                    Pixel {
                        rgba: [0.5, 1.0, 2.0, 0.25],
                        error: 1e-6
                    };
                    3
                ],
            };
            assert_eq!(tile_from_canonical(&image.canonical_bytes()), Some(image.clone()));
            assert_eq!(tile_from_canonical(&image.canonical_bytes()[..30]), None);
            let msg = WorkerMsg::Result(TileResult {
                job_id: [7; 16],
                index: 5,
                hash: [1; 32],
                canonical: Bytes(image.canonical_bytes()),
            });
            let sent = msg.clone();
            let writer = tokio::spawn(async move {
                for _ in 0..3 {
                    tx.write_frame(&sent).unwrap();
                }
                tx.flush().await.unwrap();
            });
            for _ in 0..3 {
                assert_eq!(rx.read_frame::<WorkerMsg>().await.unwrap(), Some(msg.clone()));
            }
            writer.await.unwrap();
            assert_eq!(rx.read_frame::<WorkerMsg>().await.unwrap(), None);
        });
    }

    #[test]
    fn a_read_cancelled_midway_loses_no_bytes() {
        rt().block_on(async {
            let (mut a, b) = tokio::io::duplex(64);
            let mut rx = Connection::new(b);
            rx.set_max_frame(MAX_FRAME);
            let mut frame = Connection::new(tokio::io::duplex(1).0);
            frame.write_frame(&WorkerMsg::Request { max: 3 }).unwrap();
            let bytes = frame.wbuf.clone();
            // Half a frame, then a read that is cancelled, then the rest.
            a.write_all(&bytes[..3]).await.unwrap();
            let r = tokio::time::timeout(std::time::Duration::from_millis(20), rx.read_frame::<WorkerMsg>()).await;
            assert!(r.is_err(), "the frame is incomplete, so the read must still be waiting");
            a.write_all(&bytes[3..]).await.unwrap();
            assert_eq!(
                rx.read_frame::<WorkerMsg>().await.unwrap(),
                Some(WorkerMsg::Request { max: 3 })
            );
        });
    }

    #[test]
    fn oversized_length_is_refused_before_allocation() {
        rt().block_on(async {
            let (mut a, b) = tokio::io::duplex(64);
            let mut rx = Connection::new(b);
            a.write_all(&u32::MAX.to_le_bytes()).await.unwrap();
            let err = rx.read_frame::<WorkerMsg>().await.unwrap_err();
            assert!(
                matches!(
                    err,
                    ProtocolError::Oversized {
                        len: u32::MAX,
                        limit: MAX_HANDSHAKE_FRAME
                    }
                ),
                "{err}"
            );
            assert!(rx.rbuf.capacity() < 1 << 21, "buffer grew to {}", rx.rbuf.capacity());
        });
    }

    #[test]
    fn eof_inside_a_frame_is_an_error_and_between_frames_is_not() {
        rt().block_on(async {
            let (mut a, b) = tokio::io::duplex(64);
            let mut rx = Connection::new(b);
            a.write_all(&[10, 0, 0, 0, 1, 2]).await.unwrap();
            drop(a);
            let err = rx.read_frame::<WorkerMsg>().await.unwrap_err();
            assert!(matches!(err, ProtocolError::Truncated { have: 6, want: 14 }), "{err}");
        });
    }

    #[test]
    fn garbage_and_trailing_bytes_are_decode_errors() {
        rt().block_on(async {
            let (mut a, b) = tokio::io::duplex(64);
            let mut rx = Connection::new(b);
            a.write_all(&[3, 0, 0, 0, 0xff, 0xff, 0xff]).await.unwrap();
            assert!(matches!(
                rx.read_frame::<WorkerMsg>().await,
                Err(ProtocolError::Decode(_))
            ));

            let (mut a, b) = tokio::io::duplex(64);
            let mut rx = Connection::new(b);
            // Heartbeat is variant 6, one byte; a second byte is trailing garbage.
            a.write_all(&[2, 0, 0, 0, 6, 0]).await.unwrap();
            assert!(matches!(
                rx.read_frame::<WorkerMsg>().await,
                Err(ProtocolError::Trailing(1))
            ));
        });
    }
}
