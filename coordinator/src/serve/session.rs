//! One connection: admission (connection caps, excluded hosts), the Noise handshake,
//! then a worker's session (lease requests, results, heartbeats) or a status query.

use std::collections::HashSet;
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use anyhow::{bail, Result};
use kugel_protocol::{
    escape, hex, server_handshake, worker_msg_name, Admission, Connection, CoordMsg, LeasedTile, ProtocolError, Role,
    WorkerMsg,
};
use kugel_shared::scheduler::WorkerId;
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tracing::{debug, info, warn};

use super::chunks::send_chunk;
use super::status::status_session;
use super::verdict::on_result;
use super::{Peer, Shared};

/// The most tiles one `Request` can lease (the scheduler's per-worker cap is lower).
pub(super) const MAX_LEASE_PER_REQUEST: u32 = 1024;
/// How long a worker is told to wait when nothing can be leased right now.
pub(super) const WAIT_RETRY_MS: u32 = 50;

/// A connection that passed the caps; `refusal` is set if it is to be told no.
pub(super) struct Admitted {
    refusal: Option<String>,
}

/// Count a new connection against the caps. `None`: drop it at once (too many
/// connections in their handshake, in total or from this address); a refusal is sent
/// in the preamble for too many connections from the address or an excluded host.
pub(super) fn admit(shared: &Shared, addr: SocketAddr) -> Option<Admitted> {
    let ip = addr.ip();
    let limits = shared.limits;
    let mut st = shared.lock();
    let preauth_here = st.conns.preauth.get(&ip).copied().unwrap_or(0);
    if st.conns.preauth_total >= limits.preauth_total || preauth_here >= limits.preauth_per_addr {
        let (log, held) = st.handshake_log.allow();
        if let Some(n) = held {
            warn!("{n} more refused or failed handshake(s) not logged");
        }
        if log {
            warn!(peer = %addr, "dropped a connection: {} connections are in their handshake ({preauth_here} from this address); caps {} in total, {} per address", st.conns.preauth_total, limits.preauth_total, limits.preauth_per_addr);
        }
        st.incident(
            "connection-cap",
            ip.to_string(),
            String::new(),
            None,
            "too many connections in their handshake".into(),
        );
        return None;
    }
    let open_here = st.conns.open.get(&ip).copied().unwrap_or(0);
    let refusal = if st.sched.is_host_excluded(ip) {
        Some(format!(
            "host {ip} is excluded from this job: a worker there returned a tile that differs from the coordinator's own render"
        ))
    } else if open_here >= limits.conns_per_addr {
        Some(format!(
            "too many connections from {ip} ({open_here}, the cap is {})",
            limits.conns_per_addr
        ))
    } else {
        None
    };
    *st.conns.open.entry(ip).or_default() += 1;
    *st.conns.preauth.entry(ip).or_default() += 1;
    st.conns.preauth_total += 1;
    Some(Admitted { refusal })
}

fn authenticated(shared: &Shared, addr: SocketAddr) {
    let mut st = shared.lock();
    let ip = addr.ip();
    if let Some(n) = st.conns.preauth.get_mut(&ip) {
        *n -= 1;
        if *n == 0 {
            st.conns.preauth.remove(&ip);
        }
    }
    st.conns.preauth_total -= 1;
}

pub(super) async fn handle_peer(
    shared: Arc<Shared>,
    stream: TcpStream,
    addr: SocketAddr,
    id: WorkerId,
    admitted: Admitted,
) {
    let _ = stream.set_nodelay(true);
    let mut preauth = true;
    match session(&shared, stream, addr, id, admitted, &mut preauth).await {
        Ok(()) => debug!(peer = %addr, "connection closed"),
        Err(e) => warn!(peer = %addr, "dropped connection: {e}"),
    }
    if preauth {
        authenticated(&shared, addr);
    }
    let mut st = shared.lock();
    let ip = addr.ip();
    if let Some(n) = st.conns.open.get_mut(&ip) {
        *n -= 1;
        if *n == 0 {
            st.conns.open.remove(&ip);
        }
    }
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

async fn session(
    shared: &Arc<Shared>,
    stream: TcpStream,
    addr: SocketAddr,
    id: WorkerId,
    admitted: Admitted,
    preauth: &mut bool,
) -> Result<()> {
    let refusal = admitted.refusal.clone();
    let hs = server_handshake(stream, &shared.key, shared.timing.handshake, move || match refusal {
        Some(r) => Admission::Refuse(r),
        None => Admission::Accept,
    })
    .await;
    let (mut conn, role, name, threads) = match hs {
        Ok(x) => x,
        Err(e) => {
            // Failed handshakes are what a guesser or a port scanner produces: counted,
            // and logged at a bounded rate.
            *preauth = false;
            authenticated(shared, addr);
            let mut st = shared.lock();
            let kind = match (&e, &admitted.refusal) {
                (_, Some(_)) => "refused-connection",
                (ProtocolError::BadProof, _) => "wrong-token",
                _ => "failed-handshake",
            };
            let (log, held) = st.handshake_log.allow();
            if let Some(n) = held {
                warn!("{n} more refused or failed handshake(s) not logged");
            }
            if log {
                warn!(peer = %addr, "handshake failed: {e}");
            }
            st.incident(kind, addr.ip().to_string(), String::new(), None, e.to_string());
            return Ok(());
        }
    };
    *preauth = false;
    authenticated(shared, addr);
    let name = escape(&name);
    // Authenticated. Nothing a worker sends is bigger than one tile's result, so an
    // authenticated peer cannot make us allocate more than that either.
    let largest = shared.tiles.iter().map(|t| t.pixel_count() as u64).max().unwrap_or(0);
    let limit = largest
        .checked_mul(20)
        .and_then(|b| b.checked_add(16 + 4096))
        .map_or(shared.max_frame, |b| b.min(shared.max_frame as u64) as u32);
    conn.set_max_frame(limit);
    match role {
        Role::Status => status_session(shared, &mut conn).await,
        Role::Worker => {
            info!(peer = %addr, worker = %name, threads, "worker joined");
            let mut ready = false;
            shared.loading.fetch_add(1, Ordering::Relaxed);
            let r = worker_session(shared, &mut conn, addr, id, name.clone(), threads, &mut ready).await;
            if !ready {
                shared.loading.fetch_sub(1, Ordering::Relaxed);
            }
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
    ready: &mut bool,
) -> Result<()> {
    let (tx, mut rx) = mpsc::unbounded_channel();
    conn.send(&CoordMsg::Welcome(shared.info.clone())).await?;
    // Until `Ready` the worker fetches what it lacks of the scene's files and loads them
    // (heartbeats keep it from looking silent); then it leases tiles.
    let mut fetched = 0u64;
    // The chunks sent so far: one asked for again is hashed before it is sent (chunks.rs).
    // At most one entry per chunk of the job's files, however often a peer asks.
    let mut sent: HashSet<(u32, u32)> = HashSet::new();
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
            Event::Frame(Some(WorkerMsg::Fetch(f))) if !*ready => {
                match send_chunk(shared, conn, f, !sent.insert((f.file, f.chunk))).await {
                    Ok(Some(bytes)) => fetched += bytes,
                    Ok(None) => {
                        conn.flush().await?;
                        return Ok(());
                    }
                    Err(reason) => return refuse(conn, reason).await,
                }
            }
            Event::Frame(Some(WorkerMsg::Heartbeat)) if !*ready => {}
            Event::Frame(Some(WorkerMsg::Ready { scene_hash })) if !*ready => {
                if scene_hash != shared.info.scene_hash {
                    let reason = format!(
                        "worker has scene {}, the job's is {}",
                        hex(&scene_hash),
                        hex(&shared.info.scene_hash)
                    );
                    return refuse(conn, reason).await;
                }
                *ready = true;
                shared.loading.fetch_sub(1, Ordering::Relaxed);
                let _ = shared.first_ready.set(std::time::Instant::now());
                if fetched > 0 {
                    info!(peer = %addr, worker = %name, bytes = fetched, "worker fetched the scene's files");
                }
                let joined = {
                    let mut st = shared.lock();
                    let ok = st.sched.connect(id, addr.ip(), threads);
                    if ok {
                        st.peers.insert(
                            id,
                            Peer {
                                name: name.clone(),
                                address: addr,
                                threads,
                                connected: true,
                                submitted: 0,
                                excluded: false,
                                fetched,
                                tx: tx.clone(),
                            },
                        );
                    }
                    ok
                };
                if !joined {
                    let reason = format!("host {} is excluded from this job", addr.ip());
                    return refuse(conn, reason).await;
                }
            }
            Event::Frame(Some(m)) if *ready => {
                if let Some(reply) = on_worker_msg(shared, id, m)? {
                    let last = matches!(reply, CoordMsg::Done | CoordMsg::Refused { .. });
                    conn.write_frame(&reply)?;
                    if last {
                        conn.flush().await?;
                        return Ok(());
                    }
                }
            }
            Event::Frame(Some(other)) => {
                return Err(ProtocolError::Unexpected {
                    got: worker_msg_name(&other).into(),
                    expected: "Fetch, Heartbeat or Ready",
                }
                .into())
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
                    reason: "excluded: a result from this host differed from the coordinator's own render".into(),
                }));
            }
            if st.sched.is_complete() {
                return Ok(Some(CoordMsg::Done));
            }
            let leased = st.sched.lease(id, now, max.clamp(1, MAX_LEASE_PER_REQUEST) as usize);
            for (tile, holder) in st.sched.take_backed_up() {
                let (name, address) = st.peer_label(holder);
                st.incident(
                    "lease-backed-up",
                    address,
                    name,
                    Some(tile),
                    "held a lease longer than the lease timeout; the tile was leased to another host as well".into(),
                );
            }
            if leased.is_empty() {
                return Ok(Some(CoordMsg::Wait {
                    retry_ms: WAIT_RETRY_MS,
                }));
            }
            let per = shared.tiles.len().max(1) as u32;
            let tiles = leased
                .into_iter()
                .map(|index| LeasedTile {
                    index,
                    tile: shared.tiles[(index % per) as usize],
                    frame: index / per,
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
