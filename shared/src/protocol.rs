//! The coordinator–worker wire protocol: messages, length-prefixed framing, the
//! handshake and its challenge–response authentication.
//!
//! A frame is a little-endian `u32` payload length followed by the payload: one message
//! encoded with postcard 1.x. The length is checked against the connection's limit
//! before a single byte of the payload is allocated, so a peer cannot make us allocate
//! by lying about a length. Before authentication the limit is
//! [`MAX_HANDSHAKE_FRAME`]; after it, [`MAX_FRAME`] (the scene, which can be large,
//! travels in one frame).
//!
//! The conversation (`W` worker, `C` coordinator):
//!
//! ```text
//! W: Hello { magic, version, role, nonce_w }
//! C: Challenge { magic, version, nonce_c, proof_c = H_k("coordinator" ‖ nonce_w ‖ nonce_c) }
//! W: Auth { proof_w = H_k("worker" ‖ nonce_c ‖ nonce_w) }          (W checks proof_c first)
//! C: Welcome(JobInfo)                                               (C checks proof_w first)
//! W: NeedScene            C: Scene { bytes }                        (unless W has it cached)
//! W: Ready { scene_hash } (C refuses a hash other than the job's)
//! W: Request { max }      C: Lease { tiles } | Wait { retry_ms } | Done
//! W: Result(TileResult) … Heartbeat …
//! ```
//!
//! `H_k` is BLAKE3 in keyed mode with `k = derive_key(TOKEN_CONTEXT, token)`. Both sides
//! contribute a fresh random nonce, so a recorded exchange cannot be replayed, and each
//! side proves knowledge of the token to the other without sending it. After the
//! handshake the frames are not authenticated individually: the protocol assumes the
//! network between coordinator and workers is not actively tampered with (use a private
//! network or a tunnel across untrusted ones).

use std::fmt;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

use crate::bvh::BvhPreset;
use crate::image::{Tile, TileImage};
use crate::settings::RenderSettings;

/// The first bytes of every `Hello` and `Challenge`: "this is Kugel's protocol".
pub const MAGIC: [u8; 8] = *b"KUGEL\x00D\x01";
/// Bumped on any change to the messages below; peers of other versions are refused.
pub const PROTOCOL_VERSION: u32 = 1;
/// The largest frame accepted before the peer has authenticated.
pub const MAX_HANDSHAKE_FRAME: u32 = 4096;
/// The largest frame accepted after authentication (a scene of ~16 million particles).
pub const MAX_FRAME: u32 = 1 << 30;
/// The key-derivation context for the shared token (BLAKE3 `derive_key`).
pub const TOKEN_CONTEXT: &str = "kugel 2026-12 coordinator-worker token v1";
/// The environment variable that carries the shared token.
pub const TOKEN_ENV: &str = "KUGEL_TOKEN";

/// A render job's identity: random per `kugel serve` run, kept across a resume.
pub type JobId = [u8; 16];

/// What a connecting peer wants to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    /// Lease and render tiles.
    Worker,
    /// Ask for a progress report (`kugel status`), then leave.
    Status,
}

/// Messages to the coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum WorkerMsg {
    /// Must stay variant 0 with `magic` and `version` first, in every protocol version, so
    /// that any version can recognise and refuse any other.
    Hello {
        magic: [u8; 8],
        version: u32,
        role: Role,
        /// A human-readable name for logs and `kugel status` (host name and process id).
        name: String,
        threads: u32,
        nonce: [u8; 32],
    },
    Auth {
        proof: [u8; 32],
    },
    /// The worker does not have the job's scene cached: send it.
    NeedScene,
    /// The worker has loaded the scene whose `Scene::content_hash` is `scene_hash`.
    Ready {
        scene_hash: [u8; 32],
    },
    /// Lease up to `max` more tiles.
    Request {
        max: u32,
    },
    Result(TileResult),
    /// "Still alive and working": renews this worker's leases.
    Heartbeat,
    /// A status client's question (role `Status` only).
    StatusQuery,
}

/// A rendered tile: its canonical bytes (`TileImage::canonical_bytes`, which start with
/// the tile rectangle) and the worker's BLAKE3 hash of them. Sending the canonical bytes
/// themselves means the coordinator hashes exactly what arrived, and decodes nothing
/// field by field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileResult {
    pub job_id: JobId,
    /// The tile's index in `Tile::grid(width, height, tile_size)`.
    pub index: u32,
    /// BLAKE3 of `canonical`, as computed by the worker.
    pub hash: [u8; 32],
    pub canonical: Bytes,
}

/// A byte string that serializes as one (postcard: a length, then the raw bytes), not
/// as a sequence of numbers: large payloads then cost a copy, not a loop over bytes.
#[derive(Clone, Default, PartialEq, Eq)]
pub struct Bytes(pub Vec<u8>);

impl fmt::Debug for Bytes {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Bytes({} bytes)", self.0.len())
    }
}

impl Serialize for Bytes {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(&self.0)
    }
}

impl<'de> Deserialize<'de> for Bytes {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Bytes, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Bytes;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a byte string")
            }
            fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<Bytes, E> {
                Ok(Bytes(v.to_vec()))
            }
            fn visit_byte_buf<E: serde::de::Error>(self, v: Vec<u8>) -> Result<Bytes, E> {
                Ok(Bytes(v))
            }
        }
        d.deserialize_byte_buf(V)
    }
}

/// Parse `TileImage::canonical_bytes` back into a tile; `None` if the length does not
/// fit the rectangle in its first 16 bytes.
pub fn tile_from_canonical(bytes: &[u8]) -> Option<TileImage> {
    if bytes.len() < 16 {
        return None;
    }
    let u = |i: usize| u32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().expect("4 bytes"));
    let f = |at: usize| f32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
    let tile = Tile {
        x0: u(0),
        y0: u(1),
        width: u(2),
        height: u(3),
    };
    let n = (tile.width as u64).checked_mul(tile.height as u64)?;
    if bytes.len() as u64 != 16 + 20 * n {
        return None;
    }
    let pixels = (0..n as usize)
        .map(|k| {
            let at = 16 + 20 * k;
            crate::image::Pixel {
                rgba: [f(at), f(at + 4), f(at + 8), f(at + 12)],
                error: f(at + 16),
            }
        })
        .collect();
    Some(TileImage { tile, pixels })
}

/// What a worker needs to know about the job before it loads the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobInfo {
    pub job_id: JobId,
    /// `Scene::content_hash` of the job's scene.
    pub scene_hash: [u8; 32],
    /// Size of the encoded scene ([`encode_scene`]) the coordinator would send.
    pub scene_bytes: u64,
    pub settings: RenderSettings,
    /// The tree the worker should build (changes speed, never pixels).
    pub bvh: BvhPreset,
    /// How often the worker must send a heartbeat while it holds leases.
    pub heartbeat_ms: u64,
}

/// One tile of a lease.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeasedTile {
    pub index: u32,
    pub tile: Tile,
}

/// Messages to a worker (or a status client).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum CoordMsg {
    /// Must stay variant 0, like `WorkerMsg::Hello`.
    Challenge {
        magic: [u8; 8],
        version: u32,
        nonce: [u8; 32],
        proof: [u8; 32],
    },
    Welcome(JobInfo),
    /// The validated scene, as [`encode_scene`] writes it.
    Scene {
        bytes: Bytes,
    },
    Lease {
        job_id: JobId,
        tiles: Vec<LeasedTile>,
    },
    /// Nothing to lease right now (everything is leased or being verified): ask again later.
    Wait {
        retry_ms: u32,
    },
    /// A result was not accepted; the connection stays open.
    Rejected {
        index: u32,
        reason: String,
    },
    /// The job is complete: disconnect.
    Done,
    /// The coordinator will not work with this peer, and why; it closes the connection.
    Refused {
        reason: String,
    },
    Status(StatusReport),
}

/// Progress of a job, for `kugel status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    pub job_id: JobId,
    pub tiles_total: u32,
    /// Tiles verified and journalled.
    pub tiles_done: u32,
    pub tiles_leased: u32,
    /// Verified tiles per second since this coordinator started.
    pub tiles_per_second: f64,
    /// Seconds until all tiles are done at the current rate (`None` before the first tile).
    pub eta_seconds: Option<f64>,
    pub workers: Vec<WorkerStatus>,
}

/// One connected or formerly connected worker, for `kugel status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorkerStatus {
    pub id: u64,
    pub name: String,
    pub address: String,
    pub threads: u32,
    pub connected: bool,
    pub tiles_submitted: u64,
    /// Set when the worker's result lost a verification vote.
    pub excluded: bool,
}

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

/// The shared secret, as a BLAKE3 key derived from the token text.
#[derive(Clone)]
pub struct AuthKey([u8; 32]);

impl fmt::Debug for AuthKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("AuthKey(..)")
    }
}

impl AuthKey {
    /// Derive the key from a token. Surrounding whitespace (a file's trailing newline) is
    /// not part of the token.
    pub fn from_token(token: &str) -> Result<AuthKey, String> {
        let t = token.trim();
        if t.len() < 16 {
            return Err(format!("the token is {} characters long; use at least 16 random characters (e.g. `head -c 32 /dev/urandom | base64`)", t.len()));
        }
        Ok(AuthKey(blake3::derive_key(TOKEN_CONTEXT, t.as_bytes())))
    }

    /// Read the token from `file` if given, else from the `KUGEL_TOKEN` variable.
    pub fn load(file: Option<&std::path::Path>) -> Result<AuthKey, String> {
        let token = match file {
            Some(path) => {
                std::fs::read_to_string(path).map_err(|e| format!("cannot read token file {}: {e}", path.display()))?
            }
            None => std::env::var(TOKEN_ENV).map_err(|_| {
                format!(
                    "no token: set {TOKEN_ENV} or pass --token-file FILE (the same token on coordinator and workers)"
                )
            })?,
        };
        AuthKey::from_token(&token)
    }

    /// The coordinator's proof: `H_k("coordinator" ‖ nonce_w ‖ nonce_c)`.
    pub fn coordinator_proof(&self, worker_nonce: &[u8; 32], coord_nonce: &[u8; 32]) -> blake3::Hash {
        self.proof(b"coordinator", worker_nonce, coord_nonce)
    }

    /// The worker's proof: `H_k("worker" ‖ nonce_c ‖ nonce_w)`.
    pub fn worker_proof(&self, coord_nonce: &[u8; 32], worker_nonce: &[u8; 32]) -> blake3::Hash {
        self.proof(b"worker", coord_nonce, worker_nonce)
    }

    fn proof(&self, label: &[u8], a: &[u8; 32], b: &[u8; 32]) -> blake3::Hash {
        let mut h = blake3::Hasher::new_keyed(&self.0);
        h.update(label).update(&[0]).update(a).update(b);
        h.finalize()
    }
}

/// Fresh random bytes from the operating system.
pub fn random_bytes<const N: usize>() -> [u8; N] {
    let mut b = [0u8; N];
    getrandom::fill(&mut b).expect("the operating system's random number generator is unavailable");
    b
}

/// A random token (hex) for one-machine runs, where workers get it by environment.
pub fn random_token() -> String {
    hex(&random_bytes::<32>())
}

/// Lower-case hexadecimal.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Parse lower- or upper-case hexadecimal into exactly `N` bytes.
pub fn parse_hex<const N: usize>(s: &str) -> Option<[u8; N]> {
    if s.len() != 2 * N || !s.is_ascii() {
        return None;
    }
    let mut out = [0u8; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// The name of a message's variant, for "unexpected message" errors (never its contents).
pub fn worker_msg_name(m: &WorkerMsg) -> &'static str {
    match m {
        WorkerMsg::Hello { .. } => "Hello",
        WorkerMsg::Auth { .. } => "Auth",
        WorkerMsg::NeedScene => "NeedScene",
        WorkerMsg::Ready { .. } => "Ready",
        WorkerMsg::Request { .. } => "Request",
        WorkerMsg::Result(_) => "Result",
        WorkerMsg::Heartbeat => "Heartbeat",
        WorkerMsg::StatusQuery => "StatusQuery",
    }
}

/// See [`worker_msg_name`].
pub fn coord_msg_name(m: &CoordMsg) -> &'static str {
    match m {
        CoordMsg::Challenge { .. } => "Challenge",
        CoordMsg::Welcome(_) => "Welcome",
        CoordMsg::Scene { .. } => "Scene",
        CoordMsg::Lease { .. } => "Lease",
        CoordMsg::Wait { .. } => "Wait",
        CoordMsg::Rejected { .. } => "Rejected",
        CoordMsg::Done => "Done",
        CoordMsg::Refused { .. } => "Refused",
        CoordMsg::Status(_) => "Status",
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

/// The scene as it travels and as journals store it: postcard of plain structs. (The
/// scene file's `Light` is an internally tagged enum, which only self-describing formats
/// can decode, so lights travel as [`WireLight`].) The `[render]` table is not sent:
/// settings travel on their own in [`JobInfo`].
#[derive(Serialize, Deserialize)]
struct WireScene {
    image: crate::scene::ImageSpec,
    camera: crate::scene::CameraSpec,
    lights: Vec<WireLight>,
    particles: Vec<crate::scene::Particle>,
}

#[derive(Serialize, Deserialize)]
enum WireLight {
    Directional { direction: [f64; 3], intensity: [f64; 3] },
    Point { position: [f64; 3], intensity: [f64; 3] },
}

/// Encode a validated scene for the wire (lossless: `Scene::content_hash` survives).
pub fn encode_scene(scene: &crate::Scene) -> Vec<u8> {
    use crate::scene::Light;
    let wire = WireScene {
        image: scene.image.clone(),
        camera: scene.camera.clone(),
        lights: scene
            .lights
            .iter()
            .map(|l| match *l {
                Light::Directional { direction, intensity } => WireLight::Directional { direction, intensity },
                Light::Point { position, intensity } => WireLight::Point { position, intensity },
            })
            .collect(),
        particles: scene.particles.clone(),
    };
    postcard::to_stdvec(&wire).expect("postcard encodes plain structs into a Vec")
}

/// Decode [`encode_scene`]'s bytes. The caller checks `content_hash` against the job's.
pub fn decode_scene(bytes: &[u8]) -> Result<crate::Scene, ProtocolError> {
    use crate::scene::Light;
    let w: WireScene = postcard::from_bytes(bytes).map_err(|e| ProtocolError::Decode(format!("scene: {e}")))?;
    Ok(crate::Scene {
        image: w.image,
        camera: w.camera,
        lights: w
            .lights
            .into_iter()
            .map(|l| match l {
                WireLight::Directional { direction, intensity } => Light::Directional { direction, intensity },
                WireLight::Point { position, intensity } => Light::Point { position, intensity },
            })
            .collect(),
        particles: w.particles,
        render: Default::default(),
    })
}

/// Why a client's handshake failed.
#[derive(Debug, thiserror::Error)]
pub enum HandshakeError {
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error("the coordinator refused us: {0}")]
    Refused(String),
    #[error("the coordinator could not prove it holds our token: wrong token on one side (KUGEL_TOKEN / --token-file), or not our coordinator")]
    CoordinatorProof,
}

/// The client's side of the handshake, as a worker or a status client: returns the
/// authenticated connection. Fails if the coordinator cannot prove it holds the token.
pub async fn client_handshake(
    stream: tokio::net::TcpStream,
    key: &AuthKey,
    role: Role,
    name: &str,
    threads: u32,
) -> Result<Connection<tokio::net::TcpStream>, HandshakeError> {
    let mut conn = Connection::new(stream);
    let nonce = random_bytes::<32>();
    conn.send(&WorkerMsg::Hello {
        magic: MAGIC,
        version: PROTOCOL_VERSION,
        role,
        name: name.to_owned(),
        threads,
        nonce,
    })
    .await?;
    let hs = std::time::Duration::from_secs(30);
    let challenge: CoordMsg = expect_frame(&mut conn, "Challenge", hs).await?;
    let (cnonce, proof) = match challenge {
        CoordMsg::Challenge {
            magic,
            version,
            nonce: cnonce,
            proof,
        } => {
            if magic != MAGIC {
                return Err(ProtocolError::BadMagic.into());
            }
            if version != PROTOCOL_VERSION {
                return Err(ProtocolError::Version {
                    theirs: version,
                    ours: PROTOCOL_VERSION,
                }
                .into());
            }
            (cnonce, proof)
        }
        CoordMsg::Refused { reason } => return Err(HandshakeError::Refused(reason)),
        other => {
            return Err(ProtocolError::Unexpected {
                got: coord_msg_name(&other).into(),
                expected: "Challenge",
            }
            .into())
        }
    };
    if key.coordinator_proof(&nonce, &cnonce) != blake3::Hash::from(proof) {
        return Err(HandshakeError::CoordinatorProof);
    }
    conn.send(&WorkerMsg::Auth {
        proof: *key.worker_proof(&cnonce, &nonce).as_bytes(),
    })
    .await?;
    conn.set_max_frame(MAX_FRAME);
    Ok(conn)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Pixel;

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

    #[test]
    fn proofs_depend_on_token_role_and_both_nonces() {
        let k = AuthKey::from_token("0123456789abcdef-token").unwrap();
        let other = AuthKey::from_token("0123456789abcdef-other").unwrap();
        let (nw, nc) = ([1u8; 32], [2u8; 32]);
        assert_eq!(k.worker_proof(&nc, &nw), k.worker_proof(&nc, &nw));
        assert_ne!(k.worker_proof(&nc, &nw), other.worker_proof(&nc, &nw));
        assert_ne!(k.worker_proof(&nc, &nw), k.coordinator_proof(&nw, &nc));
        assert_ne!(k.worker_proof(&nc, &nw), k.worker_proof(&[3; 32], &nw));
        assert!(AuthKey::from_token("short").is_err());
        assert_eq!(AuthKey::from_token("0123456789abcdef-token\n").unwrap().0, k.0);
    }

    #[test]
    fn scenes_round_trip_with_their_hash() {
        let text = r#"
            [image]
            width = 8
            height = 4
            [camera]
            eye = [0.0, 0.1, 5.0]
            look_at = [0.0, 0.0, 0.0]
            fov_y_deg = 40.0
            [[light]]
            kind = "point"
            position = [1.0, 2.0, 3.0]
            [[light]]
            kind = "directional"
            direction = [0.0, -1.0, 0.0]
            [[particle]]
            center = [0.1, 0.2, 0.3]
            radius = 0.7
            color = [0.3, 0.2, 0.1]
            opacity = 0.5
        "#;
        let s = crate::Scene::from_toml_str(text, std::path::Path::new("t.toml"), std::path::Path::new(".")).unwrap();
        let back = decode_scene(&encode_scene(&s)).unwrap();
        assert_eq!(back.content_hash(), s.content_hash());
        assert_eq!(
            (back.lights.clone(), back.particles.clone()),
            (s.lights.clone(), s.particles.clone())
        );
        assert!(decode_scene(&[1, 2, 3]).is_err());
    }

    #[test]
    fn hex_round_trips() {
        let b = random_bytes::<16>();
        assert_eq!(parse_hex::<16>(&hex(&b)), Some(b));
        assert_eq!(parse_hex::<2>("zz00"), None);
    }
}
