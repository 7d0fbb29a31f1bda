//! Kugel's coordinator–worker wire protocol: messages ([`message`]), length-prefixed
//! framing ([`frame`]), the handshake and its challenge–response authentication
//! ([`handshake`]), the scene's wire format ([`scene`]).
//!
//! The renderer library `kugel-shared` knows nothing of networks; this crate is the only
//! one of the two that depends on tokio.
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

pub mod canonical;
pub mod frame;
pub mod handshake;
pub mod hex;
pub mod message;
pub mod scene;

pub use canonical::tile_from_canonical;
pub use frame::{expect_frame, Connection, ProtocolError, MAX_FRAME, MAX_HANDSHAKE_FRAME};
pub use handshake::{client_handshake, random_bytes, random_token, AuthKey, HandshakeError, TOKEN_CONTEXT, TOKEN_ENV};
pub use hex::{hex, parse_hex};
pub use message::{
    coord_msg_name, worker_msg_name, Bytes, CoordMsg, JobId, JobInfo, LeasedTile, Role, StatusReport, TileResult,
    WorkerMsg, WorkerStatus, MAGIC, PROTOCOL_VERSION,
};
pub use scene::{decode_scene, encode_scene};
