//! The handshake: the shared token, and the challenge–response by which each side proves
//! it holds the token without sending it.
//!
//! ```text
//! W: Hello { magic, version, role, nonce_w }
//! C: Challenge { magic, version, nonce_c, proof_c = H_k("coordinator" ‖ nonce_w ‖ nonce_c) }
//! W: Auth { proof_w = H_k("worker" ‖ nonce_c ‖ nonce_w) }          (W checks proof_c first)
//! C: Welcome(JobInfo)                                               (C checks proof_w first)
//! ```
//!
//! `H_k` is BLAKE3 in keyed mode with `k = derive_key(TOKEN_CONTEXT, token)`. Both sides
//! contribute a fresh random nonce, so a recorded exchange cannot be replayed.

use std::fmt;

use crate::frame::{expect_frame, Connection, ProtocolError, MAX_FRAME};
use crate::hex::hex;
use crate::message::{coord_msg_name, CoordMsg, Role, WorkerMsg, MAGIC, PROTOCOL_VERSION};

/// The key-derivation context for the shared token (BLAKE3 `derive_key`).
pub const TOKEN_CONTEXT: &str = "kugel 2026-12 coordinator-worker token v1";
/// The environment variable that carries the shared token.
pub const TOKEN_ENV: &str = "KUGEL_TOKEN";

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
}
