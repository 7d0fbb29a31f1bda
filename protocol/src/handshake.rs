//! The handshake: the shared token, and the Noise protocol
//! `Noise_NNpsk0_25519_AESGCM_BLAKE2s` keyed with it.
//!
//! ```text
//! W → C: preamble  MAGIC ‖ u32 version                         (plaintext, 12 bytes)
//! C → W: preamble  MAGIC ‖ u32 version ‖ u16 n ‖ refusal[n]    (plaintext; n = 0: go on)
//! W → C: u16 len ‖ Noise message 1   (psk, e)                  W proves the token
//! C → W: u16 len ‖ Noise message 2   (e, ee)                   C proves the token
//! then every frame is encrypted and authenticated (`frame`), starting with
//! W → C: Hello { role, name, threads }
//! ```
//!
//! The pre-shared key `psk = derive_key(PSK_CONTEXT, token)` is mixed into the
//! handshake before anything else (`psk0`), so message 1 is authenticated under a key
//! that only token holders can compute, and a coordinator that cannot decrypt it closes
//! the connection without sending a byte more. What a client without the token sees is
//! the constant preamble and a close: nothing that depends on the token, so it cannot
//! test a guess offline; each guess costs a connection, and those are capped and
//! logged. Both preambles are the Noise prologue, so a peer that altered them fails the
//! handshake. The ephemeral Diffie-Hellman gives every connection fresh keys: a recorded
//! session cannot be replayed or decrypted later without the token *and* the ephemeral
//! secrets.
//!
//! Tokens are 256-bit random values, 64 hexadecimal digits (`kugel token`); anything
//! else is refused, because a passive eavesdropper of one handshake could test guesses
//! of a weak token offline against message 1.

use std::fmt;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

use crate::frame::{expect_frame, Connection, ProtocolError, MAX_FRAME};
use crate::hex::{hex, parse_hex};
#[cfg(test)]
use crate::message::CoordMsg;
use crate::message::{Role, WorkerMsg, MAGIC, PROTOCOL_VERSION};

/// The Noise protocol name. AES-256-GCM rather than ChaCha20-Poly1305: with AES and
/// carry-less multiply in hardware (x86-64 AES-NI/VAES, ARMv8 crypto), ring's AES-GCM
/// costs a third of its ChaCha20-Poly1305 (0.24 against 0.81 CPU-s per GB sealed,
/// `cargo run --release -p kugel-protocol --example aead_bench`), and every byte of the
/// scene's files goes through it on both sides.
pub const NOISE_PARAMS: &str = "Noise_NNpsk0_25519_AESGCM_BLAKE2s";
/// The key-derivation context for the Noise pre-shared key (BLAKE3 `derive_key`).
pub const PSK_CONTEXT: &str = "kugel 2026-12 noise psk v2";
/// The key-derivation context for the journal's record key.
pub const JOURNAL_KEY_CONTEXT: &str = "kugel 2026-12 journal record key v2";
/// The environment variable that carries the shared token.
pub const TOKEN_ENV: &str = "KUGEL_TOKEN";
/// The largest Noise handshake message accepted (NN messages are 48 bytes).
pub const MAX_HANDSHAKE_MESSAGE: usize = 1024;
/// The longest refusal a coordinator sends in its preamble.
pub const MAX_REFUSAL: usize = 512;
const PREAMBLE_LEN: usize = 12;

/// The shared secret: the token's 32 bytes.
#[derive(Clone)]
pub struct AuthKey([u8; 32]);

impl fmt::Debug for AuthKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("AuthKey(..)")
    }
}

impl AuthKey {
    /// Parse a token: exactly 64 hexadecimal digits (256 bits), as `kugel token` makes.
    /// Surrounding whitespace (a file's trailing newline) is not part of the token. A
    /// token that is not that, or that is visibly not random (fewer than 8 distinct
    /// digits, which a random token has with probability below 1e-20), is refused.
    pub fn from_token(token: &str) -> Result<AuthKey, String> {
        let t = token.trim();
        let Some(bytes) = parse_hex::<32>(t) else {
            return Err(format!(
                "the token must be 64 hexadecimal digits (256 random bits), got {} characters; make one with `kugel token`",
                t.chars().count()
            ));
        };
        let mut seen = [false; 16];
        for c in t.bytes() {
            seen[(c as char).to_digit(16).expect("checked hex") as usize] = true;
        }
        if seen.iter().filter(|&&s| s).count() < 8 {
            return Err("the token is not random (too few distinct digits); make one with `kugel token`".into());
        }
        Ok(AuthKey(bytes))
    }

    /// Read the token from `file` if given, else from the `KUGEL_TOKEN` variable.
    pub fn load(file: Option<&std::path::Path>) -> Result<AuthKey, String> {
        let token = match file {
            Some(path) => {
                std::fs::read_to_string(path).map_err(|e| format!("cannot read token file {}: {e}", path.display()))?
            }
            None => std::env::var(TOKEN_ENV).map_err(|_| {
                format!(
                    "no token: set {TOKEN_ENV} or pass --token-file FILE (the same token on coordinator and workers; make one with `kugel token`)"
                )
            })?,
        };
        AuthKey::from_token(&token).map_err(|e| match file {
            Some(p) => format!("{}: {e}", p.display()),
            None => format!("{TOKEN_ENV}: {e}"),
        })
    }

    /// The Noise pre-shared key.
    pub fn psk(&self) -> [u8; 32] {
        blake3::derive_key(PSK_CONTEXT, &self.0)
    }

    /// The key of the journal's record MACs.
    pub fn journal_key(&self) -> [u8; 32] {
        blake3::derive_key(JOURNAL_KEY_CONTEXT, &self.0)
    }
}

/// Fresh random bytes from the operating system.
pub fn random_bytes<const N: usize>() -> [u8; N] {
    let mut b = [0u8; N];
    getrandom::fill(&mut b).expect("the operating system's random number generator is unavailable");
    b
}

/// A new token: 256 random bits as 64 hexadecimal digits.
pub fn random_token() -> String {
    loop {
        let t = hex(&random_bytes::<32>());
        if AuthKey::from_token(&t).is_ok() {
            return t;
        }
    }
}

fn preamble() -> [u8; PREAMBLE_LEN] {
    let mut p = [0u8; PREAMBLE_LEN];
    p[..8].copy_from_slice(&MAGIC);
    p[8..].copy_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    p
}

fn check_preamble(p: &[u8; PREAMBLE_LEN]) -> Result<(), ProtocolError> {
    if p[..8] != MAGIC {
        return Err(ProtocolError::BadMagic);
    }
    let version = u32::from_le_bytes(p[8..].try_into().expect("4 bytes"));
    if version != PROTOCOL_VERSION {
        return Err(ProtocolError::Version {
            theirs: version,
            ours: PROTOCOL_VERSION,
        });
    }
    Ok(())
}

fn prologue(client: &[u8], server: &[u8]) -> Vec<u8> {
    let mut p = b"kugel noise prologue v2\0".to_vec();
    p.extend_from_slice(client);
    p.extend_from_slice(server);
    p
}

fn builder<'a>(psk: &'a [u8; 32], prologue: &'a [u8]) -> Result<snow::Builder<'a>, snow::Error> {
    let params: snow::params::NoiseParams = NOISE_PARAMS.parse().expect("a valid Noise protocol name");
    snow::Builder::new(params).psk(0, psk)?.prologue(prologue)
}

fn noise_err(e: snow::Error) -> ProtocolError {
    ProtocolError::Decode(format!("noise: {e}"))
}

async fn read_message<S: AsyncRead + Unpin>(stream: &mut S) -> Result<Vec<u8>, ProtocolError> {
    let mut len = [0u8; 2];
    stream.read_exact(&mut len).await?;
    let len = u16::from_le_bytes(len) as usize;
    if len > MAX_HANDSHAKE_MESSAGE {
        return Err(ProtocolError::Oversized {
            len: len as u32,
            limit: MAX_HANDSHAKE_MESSAGE as u32,
        });
    }
    let mut msg = vec![0u8; len];
    stream.read_exact(&mut msg).await?;
    Ok(msg)
}

async fn write_message<S: AsyncWrite + Unpin>(stream: &mut S, msg: &[u8]) -> Result<(), ProtocolError> {
    let mut out = Vec::with_capacity(2 + msg.len());
    out.extend_from_slice(&(msg.len() as u16).to_le_bytes());
    out.extend_from_slice(msg);
    stream.write_all(&out).await?;
    stream.flush().await?;
    Ok(())
}

/// Why a client's handshake failed.
#[derive(Debug, thiserror::Error)]
pub enum HandshakeError {
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error("the coordinator refused us: {0}")]
    Refused(String),
    #[error("the coordinator closed the connection during the handshake: the two sides hold different tokens (KUGEL_TOKEN / --token-file), or it is not a Kugel coordinator")]
    Rejected,
    #[error("the coordinator could not prove it holds our token: wrong token on one side (KUGEL_TOKEN / --token-file), or not our coordinator")]
    CoordinatorProof,
}

/// The client's side of the handshake, as a worker or a status client: returns the
/// encrypted connection after sending `Hello`. Fails if the coordinator cannot prove it
/// holds the token.
pub async fn client_handshake<S: AsyncRead + AsyncWrite + Unpin>(
    mut stream: S,
    key: &AuthKey,
    role: Role,
    name: &str,
    threads: u32,
) -> Result<Connection<S>, HandshakeError> {
    let hs = std::time::Duration::from_secs(30);
    let timed = |what| move |_| ProtocolError::Timeout(what);
    let ours = preamble();
    stream.write_all(&ours).await.map_err(ProtocolError::Io)?;
    let mut theirs = [0u8; PREAMBLE_LEN];
    tokio::time::timeout(hs, stream.read_exact(&mut theirs))
        .await
        .map_err(timed("the coordinator's preamble"))?
        .map_err(|e| match e.kind() {
            std::io::ErrorKind::UnexpectedEof => ProtocolError::Closed("the coordinator's preamble"),
            _ => ProtocolError::Io(e),
        })?;
    check_preamble(&theirs)?;
    let mut n = [0u8; 2];
    stream.read_exact(&mut n).await.map_err(ProtocolError::Io)?;
    let n = u16::from_le_bytes(n) as usize;
    if n > 0 {
        let mut reason = vec![0u8; n.min(MAX_REFUSAL)];
        stream.read_exact(&mut reason).await.map_err(ProtocolError::Io)?;
        return Err(HandshakeError::Refused(crate::escape(&String::from_utf8_lossy(
            &reason,
        ))));
    }
    let psk = key.psk();
    let pro = prologue(&ours, &theirs);
    let mut noise = builder(&psk, &pro)
        .and_then(|b| b.build_initiator())
        .map_err(noise_err)?;
    let mut buf = [0u8; MAX_HANDSHAKE_MESSAGE];
    let len = noise.write_message(&[], &mut buf).map_err(noise_err)?;
    write_message(&mut stream, &buf[..len]).await?;
    let msg2 = match tokio::time::timeout(hs, read_message(&mut stream)).await {
        Err(_) => return Err(ProtocolError::Timeout("Noise message 2").into()),
        Ok(Err(ProtocolError::Io(e))) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
            return Err(HandshakeError::Rejected)
        }
        Ok(r) => r?,
    };
    noise
        .read_message(&msg2, &mut buf)
        .map_err(|_| HandshakeError::CoordinatorProof)?;
    let transport = noise.into_transport_mode().map_err(noise_err)?;
    let mut conn = Connection::new(stream, transport);
    conn.set_max_frame(MAX_FRAME);
    conn.send(&WorkerMsg::Hello {
        role,
        name: name.to_owned(),
        threads,
    })
    .await?;
    Ok(conn)
}

/// What the coordinator decided after reading a client's preamble.
pub enum Admission {
    Accept,
    /// Refuse with this reason (sent in plaintext: it must not depend on the token).
    Refuse(String),
}

/// The coordinator's side of the handshake, up to and including the client's `Hello`:
/// the encrypted connection and the hello. `admit` runs after the preamble, before any
/// cryptography, and may refuse the peer (too many connections, an excluded host).
pub async fn server_handshake<S: AsyncRead + AsyncWrite + Unpin>(
    mut stream: S,
    key: &AuthKey,
    timeout: std::time::Duration,
    admit: impl FnOnce() -> Admission,
) -> Result<(Connection<S>, Role, String, u32), ProtocolError> {
    let run = async {
        let mut theirs = [0u8; PREAMBLE_LEN];
        stream.read_exact(&mut theirs).await?;
        let ours = preamble();
        let checked = check_preamble(&theirs);
        let refusal = match (&checked, admit()) {
            (Err(ProtocolError::BadMagic), _) => return Err(ProtocolError::BadMagic),
            (Err(e), _) => e.to_string(),
            (Ok(()), Admission::Refuse(r)) => r,
            (Ok(()), Admission::Accept) => String::new(),
        };
        let refusal = &refusal.as_bytes()[..refusal.len().min(MAX_REFUSAL)];
        let mut out = ours.to_vec();
        out.extend_from_slice(&(refusal.len() as u16).to_le_bytes());
        out.extend_from_slice(refusal);
        stream.write_all(&out).await?;
        stream.flush().await?;
        checked?;
        if !refusal.is_empty() {
            return Err(ProtocolError::Unexpected {
                got: String::from_utf8_lossy(refusal).into_owned(),
                expected: "an admissible peer",
            });
        }
        let psk = key.psk();
        let pro = prologue(&theirs, &ours);
        let mut noise = builder(&psk, &pro)
            .and_then(|b| b.build_responder())
            .map_err(noise_err)?;
        let msg1 = read_message(&mut stream).await?;
        let mut buf = [0u8; MAX_HANDSHAKE_MESSAGE];
        noise
            .read_message(&msg1, &mut buf)
            .map_err(|_| ProtocolError::BadProof)?;
        let len = noise.write_message(&[], &mut buf).map_err(noise_err)?;
        write_message(&mut stream, &buf[..len]).await?;
        let transport = noise.into_transport_mode().map_err(noise_err)?;
        Ok(Connection::new(stream, transport))
    };
    let mut conn = tokio::time::timeout(timeout, run)
        .await
        .map_err(|_| ProtocolError::Timeout("the handshake"))??;
    let hello: WorkerMsg = expect_frame(&mut conn, "Hello", timeout).await?;
    match hello {
        WorkerMsg::Hello { role, name, threads } => Ok((conn, role, name, threads)),
        other => Err(ProtocolError::Unexpected {
            got: crate::message::worker_msg_name(&other).into(),
            expected: "Hello",
        }),
    }
}

/// Two ends of a completed Noise session, for tests of the framing layer.
#[doc(hidden)]
pub fn noise_pair_for_tests(key: &AuthKey) -> (snow::TransportState, snow::TransportState) {
    let psk = key.psk();
    let pro = prologue(b"a", b"b");
    let mut i = builder(&psk, &pro).and_then(|b| b.build_initiator()).unwrap();
    let mut r = builder(&psk, &pro).and_then(|b| b.build_responder()).unwrap();
    let (mut m, mut p) = ([0u8; 1024], [0u8; 1024]);
    let n = i.write_message(&[], &mut m).unwrap();
    r.read_message(&m[..n], &mut p).unwrap();
    let n = r.write_message(&[], &mut m).unwrap();
    i.read_message(&m[..n], &mut p).unwrap();
    (i.into_transport_mode().unwrap(), r.into_transport_mode().unwrap())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_must_be_256_random_bits() {
        let t = random_token();
        assert_eq!(t.len(), 64);
        let k = AuthKey::from_token(&format!("{t}\n")).unwrap();
        assert_eq!(k.0, AuthKey::from_token(&t).unwrap().0);
        assert!(AuthKey::from_token("integration-test-token-0123456789").is_err());
        assert!(AuthKey::from_token(&"0".repeat(64)).is_err());
        assert!(AuthKey::from_token(&"01".repeat(32)).is_err(), "two distinct digits");
        assert!(AuthKey::from_token(&t[..62]).is_err());
        let other = AuthKey::from_token(&random_token()).unwrap();
        assert_ne!(k.psk(), other.psk());
        assert_ne!(k.psk(), k.journal_key());
    }

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    #[test]
    fn the_handshake_succeeds_with_one_token_and_fails_with_two() {
        rt().block_on(async {
            let k = AuthKey::from_token(&random_token()).unwrap();
            let (a, b) = tokio::io::duplex(4096);
            let server = {
                let k = k.clone();
                tokio::spawn(async move {
                    server_handshake(b, &k, std::time::Duration::from_secs(5), || Admission::Accept).await
                })
            };
            let mut c = client_handshake(a, &k, Role::Worker, "w", 3).await.unwrap();
            let (mut s, role, name, threads) = server.await.unwrap().unwrap();
            assert_eq!((role, name.as_str(), threads), (Role::Worker, "w", 3));
            s.send(&CoordMsg::Done).await.unwrap();
            assert_eq!(c.read_frame::<CoordMsg>().await.unwrap(), Some(CoordMsg::Done));

            let other = AuthKey::from_token(&random_token()).unwrap();
            let (a, b) = tokio::io::duplex(4096);
            let server = tokio::spawn(async move {
                server_handshake(b, &k, std::time::Duration::from_secs(5), || Admission::Accept).await
            });
            let err = client_handshake(a, &other, Role::Worker, "w", 3).await.err().unwrap();
            assert!(matches!(err, HandshakeError::Rejected), "{err}");
            let err = server.await.unwrap().err().unwrap();
            assert!(matches!(err, ProtocolError::BadProof), "{err}");
        });
    }

    #[test]
    fn a_refusal_in_the_preamble_names_its_reason() {
        rt().block_on(async {
            let k = AuthKey::from_token(&random_token()).unwrap();
            let (a, b) = tokio::io::duplex(4096);
            let k2 = k.clone();
            tokio::spawn(async move {
                let _ = server_handshake(b, &k2, std::time::Duration::from_secs(5), || {
                    Admission::Refuse("too many connections from 127.0.0.1".into())
                })
                .await;
            });
            let err = client_handshake(a, &k, Role::Worker, "w", 3).await.err().unwrap();
            assert!(err.to_string().contains("too many connections"), "{err}");
        });
    }
}
