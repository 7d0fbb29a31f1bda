//! Kugel's coordinator–worker wire protocol: messages ([`message`]), encrypted framing
//! ([`frame`]), the Noise handshake keyed with the shared token ([`handshake`]), the
//! scene's transfer in verified chunks ([`transfer`]), and peer text made safe for logs
//! ([`text`]).
//!
//! The renderer library `kugel-shared` knows nothing of networks; this crate is the only
//! one of the two that depends on tokio.
//!
//! The conversation (`W` worker, `C` coordinator), every message after the Noise
//! handshake encrypted and authenticated:
//!
//! ```text
//! W: preamble             C: preamble (or a refusal)
//! W: Noise message 1      C: Noise message 2       (Noise_NNpsk0_25519_AESGCM_BLAKE2s)
//! W: Hello { role, name, threads }
//! C: Welcome(JobInfo)
//! W: Fetch { file, chunk } …   C: Chunk { file, chunk, bytes } …    (what W has neither
//!                                                                   cached nor on a shared path)
//! W: Ready { scene_hash } (C refuses a hash other than the job's)
//! W: Request { max }      C: Lease { tiles } | Wait { retry_ms } | Done
//! W: Result(TileResult) … Heartbeat …
//! ```

pub mod canonical;
pub mod frame;
pub mod handshake;
pub mod hex;
pub mod message;
pub mod text;
pub mod transfer;

pub use canonical::tile_from_canonical;
pub use frame::{expect_frame, Connection, Frame, ProtocolError, MAX_CHUNK, MAX_FRAME, MAX_HANDSHAKE_FRAME};
pub use handshake::{
    client_handshake, random_bytes, random_token, server_handshake, Admission, AuthKey, HandshakeError, NOISE_PARAMS,
    TOKEN_ENV,
};
pub use hex::{hex, parse_hex};
pub use message::{
    coord_msg_name, worker_msg_name, Bytes, CoordMsg, JobId, JobInfo, LeasedTile, Role, StatusReport, TileResult,
    WorkerMsg, WorkerStatus, MAGIC, PROTOCOL_VERSION,
};
pub use text::escape;
pub use transfer::{chunk_frame_head, ChunkData, ChunkInFrame, FetchChunk};
