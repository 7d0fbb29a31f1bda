//! One connection: the handshake, then a worker's session (lease requests, results,
//! heartbeats) or a status query.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::{bail, Result};
use kugel_protocol::{
    expect_frame, hex, random_bytes, worker_msg_name, Bytes, Connection, CoordMsg, LeasedTile, ProtocolError, Role,
    WorkerMsg, MAGIC, MAX_FRAME, PROTOCOL_VERSION,
};
use kugel_shared::scheduler::WorkerId;
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tracing::{debug, info, warn};

use super::status::status_session;
use super::verdict::on_result;
use super::{Peer, Shared};

/// The most tiles one `Request` can lease.
pub(super) const MAX_LEASE_PER_REQUEST: u32 = 1024;
/// How long a worker is told to wait when nothing can be leased right now.
pub(super) const WAIT_RETRY_MS: u32 = 50;

pub(super) async fn handle_peer(shared: Arc<Shared>, stream: TcpStream, addr: SocketAddr, id: WorkerId) {
    let _ = stream.set_nodelay(true);
    match session(&shared, stream, addr, id).await {
        Ok(()) => debug!(peer = %addr, "connection closed"),
        Err(e) => warn!(peer = %addr, "dropped connection: {e}"),
    }
    let mut st = shared.lock();
    if let Some(p) = st.peers.get_mut(&id) {
        p.connected = false;
        st.sched.disconnect(id);
    }
    drop(st);
    shared.left.notify_one();
}

/// A refusal: tell the peer why (best effort), then fail with the same reason.
pub(super) async fn refuse(conn: &mut Connection<TcpStream>, reason: String) -> Result<()> {
    let _ = conn.send(&CoordMsg::Refused { reason: reason.clone() }).await;
    bail!("{reason}");
}

pub(super) async fn session(shared: &Arc<Shared>, stream: TcpStream, addr: SocketAddr, id: WorkerId) -> Result<()> {
    let mut conn = Connection::new(stream);
    let hs = shared.timing.handshake;
    let hello: WorkerMsg = expect_frame(&mut conn, "Hello", hs).await?;
    let WorkerMsg::Hello {
        magic,
        version,
        role,
        name,
        threads,
        nonce: worker_nonce,
    } = hello
    else {
        return Err(ProtocolError::Unexpected {
            got: worker_msg_name(&hello).into(),
            expected: "Hello",
        }
        .into());
    };
    if magic != MAGIC {
        return Err(ProtocolError::BadMagic.into());
    }
    if version != PROTOCOL_VERSION {
        let e = ProtocolError::Version {
            theirs: version,
            ours: PROTOCOL_VERSION,
        };
        return refuse(&mut conn, e.to_string()).await;
    }
    let nonce = random_bytes::<32>();
    let proof = *shared.key.coordinator_proof(&worker_nonce, &nonce).as_bytes();
    conn.send(&CoordMsg::Challenge {
        magic: MAGIC,
        version: PROTOCOL_VERSION,
        nonce,
        proof,
    })
    .await?;
    let auth: WorkerMsg = expect_frame(&mut conn, "Auth", hs).await?;
    let WorkerMsg::Auth { proof } = auth else {
        return Err(ProtocolError::Unexpected {
            got: worker_msg_name(&auth).into(),
            expected: "Auth",
        }
        .into());
    };
    // blake3::Hash compares in constant time.
    if shared.key.worker_proof(&nonce, &worker_nonce) != blake3::Hash::from(proof) {
        return refuse(&mut conn, ProtocolError::BadProof.to_string()).await;
    }
    let name: String = name.chars().take(128).collect();
    // Authenticated. Nothing a worker sends is bigger than one tile's result, so an
    // authenticated peer cannot make us allocate more than that either.
    let largest = shared.tiles.iter().map(|t| t.pixel_count()).max().unwrap_or(0);
    let limit = (16 + 20 * largest as u64 + 4096).min(MAX_FRAME as u64) as u32;
    conn.set_max_frame(limit);
    match role {
        Role::Status => status_session(shared, &mut conn).await,
        Role::Worker => {
            info!(peer = %addr, worker = %name, threads, "worker joined");
            let r = worker_session(shared, &mut conn, addr, id, name.clone(), threads).await;
            info!(peer = %addr, worker = %name, "worker left");
            r
        }
    }
}

pub(super) async fn worker_session(
    shared: &Arc<Shared>,
    conn: &mut Connection<TcpStream>,
    addr: SocketAddr,
    id: WorkerId,
    name: String,
    threads: u32,
) -> Result<()> {
    let (tx, mut rx) = mpsc::unbounded_channel();
    conn.send(&CoordMsg::Welcome(shared.info.clone())).await?;
    // The worker has the scene cached, or asks for it.
    let hs = shared.timing.handshake;
    let mut msg: WorkerMsg = expect_frame(conn, "NeedScene or Ready", hs).await?;
    if msg == WorkerMsg::NeedScene {
        conn.send(&CoordMsg::Scene {
            bytes: Bytes(shared.scene_bytes.to_vec()),
        })
        .await?;
        // Loading and preparing a big scene takes a while: allow a lease timeout for it.
        msg = expect_frame(conn, "Ready", shared.timing.lease_timeout.max(hs)).await?;
    }
    match msg {
        WorkerMsg::Ready { scene_hash } if scene_hash == shared.info.scene_hash => {}
        WorkerMsg::Ready { scene_hash } => {
            return refuse(
                conn,
                format!(
                    "worker has scene {}, the job's is {}",
                    hex(&scene_hash),
                    hex(&shared.info.scene_hash)
                ),
            )
            .await
        }
        other => {
            return Err(ProtocolError::Unexpected {
                got: worker_msg_name(&other).into(),
                expected: "Ready",
            }
            .into())
        }
    }
    {
        let mut st = shared.lock();
        st.peers.insert(
            id,
            Peer {
                name,
                address: addr.to_string(),
                threads,
                connected: true,
                submitted: 0,
                excluded: false,
                tx,
            },
        );
        st.sched.connect(id);
    }
    let silence = shared.timing.lease_timeout;
    loop {
        enum Event {
            Frame(Option<WorkerMsg>),
            Out(CoordMsg),
        }
        let event = tokio::select! {
            f = tokio::time::timeout(silence, conn.read_frame::<WorkerMsg>()) => match f {
                Err(_) => bail!("worker silent for {} s (no heartbeat)", silence.as_secs_f64()),
                Ok(f) => Event::Frame(f?),
            },
            Some(m) = rx.recv() => Event::Out(m),
        };
        match event {
            Event::Frame(None) => return Ok(()),
            Event::Frame(Some(m)) => {
                if let Some(reply) = on_worker_msg(shared, id, m)? {
                    let last = matches!(reply, CoordMsg::Done | CoordMsg::Refused { .. });
                    conn.write_frame(&reply)?;
                    if last {
                        conn.flush().await?;
                        return Ok(());
                    }
                }
            }
            Event::Out(m) => {
                let last = matches!(m, CoordMsg::Done | CoordMsg::Refused { .. });
                conn.write_frame(&m)?;
                if last {
                    conn.flush().await?;
                    return Ok(());
                }
            }
        }
        if conn.pending_write() > 0 {
            conn.flush().await?;
        }
    }
}

/// Handle one message from an authenticated worker; the reply, if any.
pub(super) fn on_worker_msg(shared: &Shared, id: WorkerId, m: WorkerMsg) -> Result<Option<CoordMsg>> {
    match m {
        WorkerMsg::Request { max } => {
            let now = shared.now();
            let mut st = shared.lock();
            if st.sched.is_excluded(id) {
                return Ok(Some(CoordMsg::Refused {
                    reason: "excluded: this worker's results disagreed with the majority".into(),
                }));
            }
            if st.sched.is_complete() {
                return Ok(Some(CoordMsg::Done));
            }
            let leased = st.sched.lease(id, now, max.clamp(1, MAX_LEASE_PER_REQUEST) as usize);
            if leased.is_empty() {
                return Ok(Some(CoordMsg::Wait {
                    retry_ms: WAIT_RETRY_MS,
                }));
            }
            let tiles = leased
                .into_iter()
                .map(|index| LeasedTile {
                    index,
                    tile: shared.tiles[index as usize],
                })
                .collect();
            Ok(Some(CoordMsg::Lease {
                job_id: shared.info.job_id,
                tiles,
            }))
        }
        WorkerMsg::Heartbeat => {
            let now = shared.now();
            shared.lock().sched.renew(id, now);
            Ok(None)
        }
        WorkerMsg::Result(r) => Ok(on_result(shared, id, r)),
        other => Err(ProtocolError::Unexpected {
            got: worker_msg_name(&other).into(),
            expected: "Request, Result or Heartbeat",
        }
        .into()),
    }
}
