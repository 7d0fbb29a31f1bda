//! The coordinator: leases tiles to workers over TCP, verifies and journals their
//! results, and assembles the image.
//!
//! [`run`] takes its listener and its shutdown future from the caller (as in tokio's
//! mini-redis), so tests bind `127.0.0.1:0`. Each connection is a task; the tasks share
//! one [`State`] behind a mutex that is never held across an `.await`. Journal writes
//! and their fsyncs run on a dedicated thread that commits tiles in batches (group
//! commit), so thousands of results per second cost a few fsyncs, and a tile counts as
//! done only after its record is durable. The coordinator never renders.

use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{mpsc as std_mpsc, Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::{Image, Tile, TileImage};
use kugel_shared::protocol::{
    expect_frame, hex, random_bytes, tile_from_canonical, worker_msg_name, AuthKey, Bytes, Connection, CoordMsg, JobId,
    JobInfo, LeasedTile, ProtocolError, Role, StatusReport, TileResult, WorkerMsg, WorkerStatus, MAGIC, MAX_FRAME,
    PROTOCOL_VERSION,
};
use kugel_shared::scheduler::{LeasePolicy, Scheduler, Verdict, WorkerId};
use kugel_shared::settings::RenderSettings;
use kugel_shared::Scene;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, Notify};
use tracing::{debug, info, warn};

use crate::journal::{JobHeader, Journal, Record, JOURNAL_FORMAT};
use crate::manifest::{self, FaultReport, Manifest, MANIFEST_FORMAT};

/// The most tiles one `Request` can lease.
const MAX_LEASE_PER_REQUEST: u32 = 1024;
/// How long a worker is told to wait when nothing can be leased right now.
const WAIT_RETRY_MS: u32 = 50;

/// Deadlines and intervals of the protocol.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    /// A lease lapses this long after it was granted or last renewed by a heartbeat, and
    /// a worker silent this long is dropped.
    pub lease_timeout: Duration,
    /// A lease lapses this long after it was granted, heartbeats or not (hung renders).
    pub max_lease: Duration,
    /// How often workers send heartbeats.
    pub heartbeat: Duration,
    /// Time allowed for a peer to complete the handshake.
    pub handshake: Duration,
}

impl Default for Timing {
    fn default() -> Self {
        Timing {
            lease_timeout: Duration::from_secs(30),
            max_lease: Duration::from_secs(30 * 60),
            heartbeat: Duration::from_secs(5),
            handshake: Duration::from_secs(10),
        }
    }
}

/// What to render and how to distribute it.
#[derive(Clone, Debug)]
pub struct JobSpec {
    pub scene: Scene,
    pub scene_path: Option<PathBuf>,
    /// The image path recorded in the journal (for `kugel resume DIR`).
    pub output: PathBuf,
    pub settings: RenderSettings,
    pub bvh: BvhPreset,
    pub tile_size: u32,
    /// Fraction of tiles rendered twice on different workers, `0 ..= 1`.
    pub verify_fraction: f64,
    /// Seed of the verification sample; random if `None`.
    pub verify_seed: Option<u64>,
    /// Journal directory; without one, nothing survives a crash.
    pub journal: Option<PathBuf>,
    pub timing: Timing,
}

/// A job ready to serve: journal replayed, scheduler and image seeded with its tiles.
pub struct Job {
    header: JobHeader,
    bvh: BvhPreset,
    timing: Timing,
    tiles: Vec<Tile>,
    scene_bytes: Arc<Vec<u8>>,
    sched: Scheduler,
    image: Image,
    journal: Option<Journal>,
    /// Tiles restored from the journal.
    pub resumed: usize,
    /// Bytes of a torn journal tail discarded on replay.
    pub discarded_bytes: u64,
}

/// Whether tile `index` is in the verification sample of `seed` and `fraction`.
pub fn in_sample(seed: u64, fraction: f64, index: u32) -> bool {
    if fraction <= 0.0 {
        return false;
    }
    let mut h = blake3::Hasher::new();
    h.update(b"kugel-verify-sample\0")
        .update(&seed.to_le_bytes())
        .update(&index.to_le_bytes());
    let x = u64::from_le_bytes(h.finalize().as_bytes()[..8].try_into().expect("8 bytes"));
    (x as f64) < fraction * 18_446_744_073_709_551_616.0
}

impl Job {
    /// Prepare a job; with a journal directory, resume what it holds (a journal of
    /// another scene or other settings is refused).
    pub fn open(spec: JobSpec) -> Result<Job> {
        if !(0.0..=1.0).contains(&spec.verify_fraction) {
            bail!("--verify-fraction must be in [0, 1], got {}", spec.verify_fraction);
        }
        if spec.tile_size == 0 {
            bail!("--tile-size must be at least 1");
        }
        let (w, h) = (spec.scene.image.width, spec.scene.image.height);
        let tiles = Tile::grid(w, h, spec.tile_size);
        if tiles.len() > u32::MAX as usize {
            bail!("{} tiles is too many; use a larger --tile-size", tiles.len());
        }
        let want = JobHeader {
            format: JOURNAL_FORMAT,
            job_id: random_bytes::<16>(),
            scene_hash: *spec.scene.content_hash().as_bytes(),
            settings: spec.settings,
            width: w,
            height: h,
            tile_size: spec.tile_size,
            verify_fraction: spec.verify_fraction,
            verify_seed: spec
                .verify_seed
                .unwrap_or_else(|| u64::from_le_bytes(random_bytes::<8>())),
            renderer_version: kugel_shared::RENDERER_VERSION.to_owned(),
            output: spec.output.clone(),
            scene_path: spec.scene_path.clone(),
        };
        let mut image = Image::new(w, h);
        let (header, journal, restored, discarded_bytes) = match &spec.journal {
            None => (want, None, BTreeMap::new(), 0),
            Some(dir) => {
                let (j, replay) = Journal::open(dir, &want, &spec.scene)?;
                if !replay.created
                    && (replay.header.verify_fraction != want.verify_fraction
                        || spec.verify_seed.is_some_and(|s| s != replay.header.verify_seed))
                {
                    warn!(
                        "resuming with the journal's verification sample (fraction {}, seed {}), not this run's",
                        replay.header.verify_fraction, replay.header.verify_seed
                    );
                }
                (replay.header, Some(j), replay.tiles, replay.discarded_bytes)
            }
        };
        let policy = LeasePolicy {
            timeout: spec.timing.lease_timeout.as_millis() as u64,
            max_age: spec.timing.max_lease.as_millis() as u64,
        };
        let (seed, fraction) = (header.verify_seed, header.verify_fraction);
        let mut sched = Scheduler::new(tiles.len(), |i| in_sample(seed, fraction, i), policy);
        let mut resumed = 0;
        for (index, (hash, canonical)) in restored {
            let tile = tile_from_canonical(&canonical.0).filter(|t| {
                tiles.get(index as usize) == Some(&t.tile) && blake3::hash(&canonical.0).as_bytes() == &hash
            });
            let Some(tile) = tile else {
                warn!("journal record of tile {index} does not fit this job's grid or its hash; rendering it again");
                continue;
            };
            sched.restore(index, hash);
            image.insert(&tile);
            resumed += 1;
        }
        if discarded_bytes > 0 {
            warn!("discarded a torn journal record ({discarded_bytes} bytes) at the end of the journal");
        }
        let scene_bytes = Arc::new(kugel_shared::protocol::encode_scene(&spec.scene));
        Ok(Job {
            header,
            bvh: spec.bvh,
            timing: spec.timing,
            tiles,
            scene_bytes,
            sched,
            image,
            journal,
            resumed,
            discarded_bytes,
        })
    }

    pub fn job_id(&self) -> JobId {
        self.header.job_id
    }

    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }
}

/// The result of a finished job.
pub struct Rendered {
    pub image: Image,
    pub manifest: Manifest,
    /// Tiles restored from the journal rather than rendered in this run.
    pub resumed: usize,
    /// Tiles verified and committed in this run.
    pub committed: usize,
}

/// A worker as the coordinator sees it.
struct Peer {
    name: String,
    address: String,
    threads: u32,
    connected: bool,
    submitted: u64,
    excluded: bool,
    tx: mpsc::UnboundedSender<CoordMsg>,
}

/// Everything the connection tasks share.
struct State {
    sched: Scheduler,
    image: Image,
    /// Hashes of votes on tiles not yet decided (to report a loser's hash).
    votes: BTreeMap<(u32, WorkerId), [u8; 32]>,
    peers: BTreeMap<WorkerId, Peer>,
    faults: Vec<FaultReport>,
    /// Set when the job cannot finish; `run` returns it as the error.
    fatal: Option<String>,
    committed: usize,
    journal_tx: Option<std_mpsc::Sender<JournalCmd>>,
}

enum JournalCmd {
    Tile {
        index: u32,
        hash: [u8; 32],
        canonical: Bytes,
    },
    Revoke {
        index: u32,
    },
}

struct Shared {
    state: Mutex<State>,
    /// Woken when the job completes or fails.
    changed: Notify,
    /// Woken when a worker's connection ends.
    left: Notify,
    key: AuthKey,
    info: JobInfo,
    tiles: Vec<Tile>,
    scene_bytes: Arc<Vec<u8>>,
    timing: Timing,
    epoch: Instant,
    started: Instant,
    resumed: usize,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic in another task while holding the lock leaves the state as consistent
        // as the scheduler's single-step methods make it; carry on.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn now(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }
}

/// Serve `job` on `listener` until every tile is verified and committed (returning the
/// image and manifest), the job fails, or `shutdown` completes (an error that says how
/// to resume).
pub async fn run(
    listener: TcpListener,
    key: AuthKey,
    job: Job,
    shutdown: impl Future<Output = ()>,
) -> Result<Rendered> {
    let Job {
        header,
        bvh,
        timing,
        tiles,
        scene_bytes,
        sched,
        image,
        journal,
        resumed,
        ..
    } = job;
    let info = JobInfo {
        job_id: header.job_id,
        scene_hash: header.scene_hash,
        scene_bytes: scene_bytes.len() as u64,
        settings: header.settings,
        bvh,
        heartbeat_ms: timing.heartbeat.as_millis() as u64,
    };
    let journal_dir = journal.as_ref().and_then(|j| j.path().parent().map(|p| p.to_owned()));
    let (journal_tx, journal_rx) = std_mpsc::channel();
    let has_journal = journal.is_some();
    let shared = Arc::new(Shared {
        state: Mutex::new(State {
            sched,
            image,
            votes: BTreeMap::new(),
            peers: BTreeMap::new(),
            faults: Vec::new(),
            fatal: None,
            committed: 0,
            journal_tx: has_journal.then_some(journal_tx),
        }),
        changed: Notify::new(),
        left: Notify::new(),
        key,
        info,
        tiles,
        scene_bytes,
        timing,
        epoch: Instant::now(),
        started: Instant::now(),
        resumed,
    });
    let journal_thread = journal.map(|j| {
        let shared = shared.clone();
        std::thread::Builder::new()
            .name("kugel-journal".into())
            .spawn(move || journal_loop(j, journal_rx, &shared))
            .expect("spawning the journal thread")
    });
    let addr = listener.local_addr().ok();
    info!(
        "job {} on {}: {} tiles, {} restored from the journal",
        hex(&header.job_id),
        addr.map(|a| a.to_string()).unwrap_or_default(),
        shared.tiles.len(),
        resumed
    );

    let outcome = serve_until_done(&listener, &shared, shutdown).await;

    // Tell every connected worker that we are done (or going away), then stop the journal.
    let peers: Vec<_> = {
        let mut st = shared.lock();
        st.journal_tx = None; // ends the journal thread once it has drained
        st.peers
            .values()
            .filter(|p| p.connected)
            .map(|p| p.tx.clone())
            .collect()
    };
    for tx in peers {
        let _ = tx.send(match &outcome {
            Ok(()) => CoordMsg::Done,
            Err(e) => CoordMsg::Refused {
                reason: format!("the coordinator is stopping: {e}"),
            },
        });
    } // Let the connections deliver that message before the caller drops the runtime.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(2);
    while shared.lock().peers.values().any(|p| p.connected) {
        if tokio::time::timeout_at(deadline, shared.left.notified()).await.is_err() {
            break;
        }
    }
    if let Some(t) = journal_thread {
        tokio::task::spawn_blocking(move || t.join())
            .await
            .context("joining the journal thread")?
            .map_err(|_| anyhow::anyhow!("the journal thread panicked"))?;
    }
    if let Err(e) = outcome {
        let st = shared.lock();
        let hint = match &journal_dir {
            Some(d) => format!(
                "; {} tiles are journalled, resume with `kugel resume {}`",
                st.sched.done_count(),
                d.display()
            ),
            None => String::new(),
        };
        bail!("{e}{hint}");
    }
    let st = shared.lock();
    let hashes = st.sched.hashes().context("the job ended with tiles missing")?;
    let manifest = Manifest {
        format: MANIFEST_FORMAT.to_owned(),
        renderer_version: header.renderer_version.clone(),
        protocol_version: PROTOCOL_VERSION,
        job_id: hex(&header.job_id),
        scene_hash: hex(&header.scene_hash),
        scene_path: header.scene_path.clone(),
        settings: header.settings,
        width: header.width,
        height: header.height,
        tile_size: header.tile_size,
        verify_fraction: header.verify_fraction,
        verify_seed: header.verify_seed,
        tiles: manifest::tile_entries(&shared.tiles, &hashes),
        tiles_root: manifest::tiles_root(&hashes).to_hex().to_string(),
        image_hash: st.image.hash().to_hex().to_string(),
        faults: st.faults.clone(),
    };
    Ok(Rendered {
        image: st.image.clone(),
        manifest,
        resumed: shared.resumed,
        committed: st.committed,
    })
}

async fn serve_until_done(
    listener: &TcpListener,
    shared: &Arc<Shared>,
    shutdown: impl Future<Output = ()>,
) -> Result<()> {
    tokio::pin!(shutdown);
    let tick = (shared.timing.lease_timeout / 4).clamp(Duration::from_millis(10), Duration::from_millis(500));
    let mut ticker = tokio::time::interval(tick);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut next_id: WorkerId = 1;
    loop {
        {
            let st = shared.lock();
            if let Some(f) = &st.fatal {
                bail!("{f}");
            }
            if st.sched.is_complete() {
                return Ok(());
            }
        }
        tokio::select! {
            _ = &mut shutdown => {
                // Workers may see the job complete (and exit) a moment before we do.
                if shared.lock().sched.is_complete() {
                    return Ok(());
                }
                bail!("interrupted");
            }
            _ = shared.changed.notified() => {}
            _ = ticker.tick() => {
                let now = shared.now();
                let released = shared.lock().sched.expire(now);
                if !released.is_empty() {
                    info!("{} lease(s) lapsed (worker silent or too slow); tiles {:?} go to other workers", released.len(), &released[..released.len().min(8)]);
                }
            }
            accepted = listener.accept() => match accepted {
                Ok((stream, addr)) => {
                    let id = next_id;
                    next_id += 1;
                    let shared = shared.clone();
                    tokio::spawn(async move { handle_peer(shared, stream, addr, id).await });
                }
                // Running out of file descriptors and the like: log, back off, carry on.
                Err(e) => {
                    warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
        }
    }
}

/// The journal thread: write what arrives in batches, fsync once per batch, then count
/// the batch's tiles as done.
fn journal_loop(mut journal: Journal, rx: std_mpsc::Receiver<JournalCmd>, shared: &Shared) {
    let mut batch = Vec::new();
    while let Ok(first) = rx.recv() {
        batch.push(first);
        while batch.len() < 8192 {
            match rx.try_recv() {
                Ok(c) => batch.push(c),
                Err(_) => break,
            }
        }
        // Decode the pixels now, so that the records can take the bytes without a copy.
        let mut decoded = Vec::new();
        let records: Vec<Record> = batch
            .drain(..)
            .map(|c| match c {
                JournalCmd::Tile { index, hash, canonical } => {
                    if let Some(t) = tile_from_canonical(&canonical.0) {
                        decoded.push((index, t));
                    }
                    Record::Tile { index, hash, canonical }
                }
                JournalCmd::Revoke { index } => Record::Revoke { index },
            })
            .collect();
        if let Err(e) = journal.append(&records) {
            let mut st = shared.lock();
            st.fatal = Some(format!("cannot write the journal {}: {e}", journal.path().display()));
            drop(st);
            shared.changed.notify_one();
            return;
        }
        let mut st = shared.lock();
        for (index, tile) in &decoded {
            mark_committed(&mut st, *index, tile);
        }
        let complete = st.sched.is_complete();
        drop(st);
        if complete {
            shared.changed.notify_one();
        }
    }
}

fn mark_committed(st: &mut State, index: u32, tile: &TileImage) {
    if st.sched.committed(index) {
        st.image.insert(tile);
        st.committed += 1;
    }
}

async fn handle_peer(shared: Arc<Shared>, stream: TcpStream, addr: SocketAddr, id: WorkerId) {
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
async fn refuse(conn: &mut Connection<TcpStream>, reason: String) -> Result<()> {
    let _ = conn.send(&CoordMsg::Refused { reason: reason.clone() }).await;
    bail!("{reason}");
}

async fn session(shared: &Arc<Shared>, stream: TcpStream, addr: SocketAddr, id: WorkerId) -> Result<()> {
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

async fn status_session(shared: &Arc<Shared>, conn: &mut Connection<TcpStream>) -> Result<()> {
    let q: WorkerMsg = expect_frame(conn, "StatusQuery", shared.timing.handshake).await?;
    if q != WorkerMsg::StatusQuery {
        return Err(ProtocolError::Unexpected {
            got: worker_msg_name(&q).into(),
            expected: "StatusQuery",
        }
        .into());
    }
    let report = status_report(shared);
    conn.send(&CoordMsg::Status(report)).await?;
    Ok(())
}

fn status_report(shared: &Shared) -> StatusReport {
    let st = shared.lock();
    let total = st.sched.tile_count() as u32;
    let done = st.sched.done_count() as u32;
    let secs = shared.started.elapsed().as_secs_f64().max(1e-3);
    let rate = st.committed as f64 / secs;
    StatusReport {
        job_id: shared.info.job_id,
        tiles_total: total,
        tiles_done: done,
        tiles_leased: st.sched.leased_count() as u32,
        tiles_per_second: rate,
        eta_seconds: (rate > 0.0).then(|| (total - done) as f64 / rate),
        workers: st
            .peers
            .iter()
            .map(|(&id, p)| WorkerStatus {
                id,
                name: p.name.clone(),
                address: p.address.clone(),
                threads: p.threads,
                connected: p.connected,
                tiles_submitted: p.submitted,
                excluded: p.excluded,
            })
            .collect(),
    }
}

async fn worker_session(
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
fn on_worker_msg(shared: &Shared, id: WorkerId, m: WorkerMsg) -> Result<Option<CoordMsg>> {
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

fn on_result(shared: &Shared, id: WorkerId, r: TileResult) -> Option<CoordMsg> {
    let index = r.index;
    let reject = |reason: String| {
        warn!(worker = id, tile = index, "rejected result: {reason}");
        Some(CoordMsg::Rejected { index, reason })
    };
    if r.job_id != shared.info.job_id {
        return reject(format!(
            "result for job {}, this coordinator runs job {}",
            hex(&r.job_id),
            hex(&shared.info.job_id)
        ));
    }
    let Some(expected) = shared.tiles.get(index as usize) else {
        return reject(format!(
            "unknown tile {index}: the job has {} tiles",
            shared.tiles.len()
        ));
    };
    let bytes = &r.canonical.0;
    let rect = (bytes.len() >= 16).then(|| {
        let u = |i: usize| u32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().expect("4 bytes"));
        Tile {
            x0: u(0),
            y0: u(1),
            width: u(2),
            height: u(3),
        }
    });
    if rect != Some(*expected) || bytes.len() != 16 + 20 * expected.pixel_count() {
        return reject(format!(
            "tile {index}: {} canonical bytes for {:?}, expected {} bytes for {:?}",
            bytes.len(),
            rect,
            16 + 20 * expected.pixel_count(),
            expected
        ));
    }
    // Re-hash: the worker's hash must describe the bytes that arrived.
    let hash = *blake3::hash(bytes).as_bytes();
    if hash != r.hash {
        return reject(format!(
            "tile {index}: the worker's hash {} does not match its pixels ({})",
            hex(&r.hash),
            hex(&hash)
        ));
    }
    let mut st = shared.lock();
    if let Some(p) = st.peers.get_mut(&id) {
        p.submitted += 1;
    }
    match st.sched.submit(id, index, hash) {
        Verdict::Accept { hash, faulty } => {
            for f in faulty {
                let its = st.votes.get(&(index, f)).map(|h| hex(h)).unwrap_or_default();
                exclude(&mut st, f, index, its, hex(&hash));
            }
            st.votes.retain(|k, _| k.0 != index);
            commit(&mut st, index, hash, r.canonical);
            None
        }
        Verdict::Recorded => {
            st.votes.insert((index, id), hash);
            None
        }
        Verdict::Dispute => {
            warn!(tile = index, "two workers disagree on tile {index}; asking a third");
            st.votes.insert((index, id), hash);
            None
        }
        Verdict::Duplicate { matches } => {
            if !matches {
                warn!(worker = id, tile = index, "late result differs from the accepted one");
            }
            None
        }
        Verdict::Repeat => None,
        Verdict::UnknownTile => reject(format!("unknown tile {index}")),
        Verdict::Excluded => reject("this worker is excluded".into()),
        Verdict::Unresolvable => {
            st.fatal = Some(format!(
                "tile {index}: {} renders on different workers and no two agree; check the workers' builds (renderer version {})",
                kugel_shared::scheduler::MAX_RENDERS_PER_TILE,
                kugel_shared::RENDERER_VERSION
            ));
            drop(st);
            shared.changed.notify_one();
            None
        }
    }
}

/// Make an accepted tile durable (journal) or, without a journal, done at once.
fn commit(st: &mut State, index: u32, hash: [u8; 32], canonical: Bytes) {
    match &st.journal_tx {
        Some(tx) => {
            // The journal thread marks the tile done after the fsync. If the thread has
            // died, `fatal` is set and the job is ending anyway.
            let _ = tx.send(JournalCmd::Tile { index, hash, canonical });
        }
        None => {
            if let Some(tile) = tile_from_canonical(&canonical.0) {
                mark_committed(st, index, &tile);
            }
        }
    }
}

/// Exclude a worker that lost a vote: report it, drop its leases and votes, reopen the
/// tiles it decided alone (revoking their journal records), and disconnect it.
fn exclude(st: &mut State, w: WorkerId, tile: u32, its_hash: String, majority_hash: String) {
    let ex = st.sched.exclude(w);
    st.votes.retain(|k, _| k.1 != w);
    let (name, address) = match st.peers.get_mut(&w) {
        Some(p) => {
            p.excluded = true;
            let _ = p.tx.send(CoordMsg::Refused {
                reason: format!("excluded: your render of tile {tile} disagreed with the majority"),
            });
            (p.name.clone(), p.address.clone())
        }
        None => (format!("worker {w}"), String::new()),
    };
    warn!(
        worker = %name, peer = %address, tile,
        "FAULTY WORKER: its tile {tile} hashes to {its_hash}, the majority's to {majority_hash}; excluded, {} tile(s) it decided alone will be rendered again",
        ex.revoked.len()
    );
    st.faults.push(FaultReport {
        worker: name,
        address,
        tile,
        its_hash,
        majority_hash,
    });
    if let Some(tx) = &st.journal_tx {
        for &index in &ex.revoked {
            let _ = tx.send(JournalCmd::Revoke { index });
        }
    }
}
