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
use std::sync::{mpsc as std_mpsc, Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use kugel_protocol::{hex, AuthKey, CoordMsg, JobInfo, PROTOCOL_VERSION};
use kugel_shared::image::{Image, Tile};
use kugel_shared::scheduler::{Scheduler, WorkerId};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, Notify};
use tracing::{info, warn};

use crate::manifest::{self, FaultReport, Manifest, MANIFEST_FORMAT};

mod job;
mod journal_writer;
mod session;
mod status;
mod verdict;

pub use job::{in_sample, Job, JobSpec};
use journal_writer::{journal_loop, JournalCmd};
use session::handle_peer;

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
