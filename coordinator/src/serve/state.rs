//! What the coordinator's connection tasks share: the job's [`State`] behind one mutex
//! (never held across an `.await`), the fixed [`Shared`] context around it, and the
//! per-worker and per-address books the caps and logs keep.

use std::collections::BTreeMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::AtomicU64;
use std::sync::{mpsc as std_mpsc, Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use kugel_protocol::{AuthKey, CoordMsg, JobInfo};
use kugel_shared::image::{Image, Tile};
use kugel_shared::scheduler::{Scheduler, WorkerId};
use tokio::sync::{mpsc, Notify};
use tracing::warn;

use super::frames::{FrameBook, FrameWrite};
use super::journal_writer::JournalCmd;
use super::{arbiter, chunks, Limits, Timing};
use crate::manifest::{FaultReport, Incident, Provenance};
use crate::progress::ProgressSink;

/// A worker as the coordinator sees it.
pub(super) struct Peer {
    /// The name it gave, escaped for logs and terminals.
    pub(super) name: String,
    pub(super) address: SocketAddr,
    pub(super) threads: u32,
    pub(super) connected: bool,
    pub(super) submitted: u64,
    pub(super) excluded: bool,
    /// Bytes of the scene's files it fetched from us.
    pub(super) fetched: u64,
    pub(super) tx: mpsc::UnboundedSender<CoordMsg>,
}

impl Peer {
    pub(super) fn label(&self) -> String {
        format!("{}@{}", self.name, self.address)
    }
}

/// Counts of connections per address, for the caps.
#[derive(Default)]
pub(super) struct Conns {
    pub(super) open: BTreeMap<IpAddr, usize>,
    pub(super) preauth: BTreeMap<IpAddr, usize>,
    pub(super) preauth_total: usize,
}

/// Logs at most `burst` lines per window, then one line saying how many it held back.
pub(super) struct RateLimit {
    window: Instant,
    logged: u32,
    held: u64,
}

impl RateLimit {
    const BURST: u32 = 10;
    const WINDOW: Duration = Duration::from_secs(10);

    pub(super) fn new() -> RateLimit {
        RateLimit {
            window: Instant::now(),
            logged: 0,
            held: 0,
        }
    }

    /// Whether to log this event; `Some(n)` when `n` held-back events should be reported.
    pub(super) fn allow(&mut self) -> (bool, Option<u64>) {
        if self.window.elapsed() >= Self::WINDOW {
            let held = std::mem::take(&mut self.held);
            self.window = Instant::now();
            self.logged = 1;
            return (true, (held > 0).then_some(held));
        }
        if self.logged < Self::BURST {
            self.logged += 1;
            (true, None)
        } else {
            self.held += 1;
            (false, None)
        }
    }
}

/// Everything the connection tasks share.
pub(super) struct State {
    pub(super) sched: Scheduler,
    /// Per-frame progress and the images in progress.
    pub(super) book: FrameBook,
    /// To the frame writer thread (animations).
    pub(super) frame_tx: Option<std_mpsc::Sender<FrameWrite>>,
    /// The finished still's image, on its way out.
    pub(super) still: Option<Image>,
    pub(super) peers: BTreeMap<WorkerId, Peer>,
    pub(super) provenance: Vec<Provenance>,
    pub(super) faults: Vec<FaultReport>,
    /// Protocol violations by (kind, address, worker).
    pub(super) incidents: BTreeMap<(String, String, String), Incident>,
    /// Set when the job cannot finish; `run` returns it as the error.
    pub(super) fatal: Option<String>,
    pub(super) committed: usize,
    /// When this run committed its first tile (for the rate and ETA).
    pub(super) first_commit: Option<Instant>,
    pub(super) journal_tx: Option<std_mpsc::Sender<JournalCmd>>,
    pub(super) conns: Conns,
    pub(super) handshake_log: RateLimit,
    pub(super) violation_log: RateLimit,
}

impl State {
    /// Record a protocol violation (and log it, rate-limited).
    pub(super) fn incident(&mut self, kind: &str, address: String, worker: String, tile: Option<u32>, detail: String) {
        let (log, held) = self.violation_log.allow();
        if let Some(n) = held {
            warn!("{n} more protocol violation(s) not logged individually (see the manifest's incidents)");
        }
        if log {
            warn!(peer = %address, worker = %worker, tile = ?tile, "{kind}: {detail}");
        }
        let e = self
            .incidents
            .entry((kind.to_owned(), address.clone(), worker.clone()))
            .or_insert_with(|| Incident {
                kind: kind.to_owned(),
                address,
                worker,
                count: 0,
                first_tile: tile,
                detail,
            });
        e.count += 1;
    }

    /// Every unit is committed and, for an animation, every frame's file written.
    pub(super) fn finished(&self) -> bool {
        self.sched.is_complete() && (!self.book.animated() || self.book.frames_written() == self.book.frame_count())
    }

    pub(super) fn peer_label(&self, w: WorkerId) -> (String, String) {
        match self.peers.get(&w) {
            Some(p) => (p.name.clone(), p.address.to_string()),
            None => (format!("worker {w}"), String::new()),
        }
    }
}

pub(super) struct Shared {
    pub(super) state: Mutex<State>,
    /// Woken when the job completes or fails.
    pub(super) changed: Notify,
    /// Woken when a worker's connection ends.
    pub(super) left: Notify,
    pub(super) key: AuthKey,
    pub(super) info: JobInfo,
    /// One frame's tile grid (a work unit `u` is tile `u % tiles.len()` of frame
    /// `u / tiles.len()`).
    pub(super) tiles: Vec<Tile>,
    /// The scene's files, open for serving chunks.
    pub(super) files: Vec<chunks::ServedFile>,
    pub(super) scene_bytes_sent: AtomicU64,
    /// Workers between `Welcome` and `Ready` (fetching or preparing the scene).
    pub(super) loading: AtomicU64,
    /// When the first worker became ready.
    pub(super) first_ready: std::sync::OnceLock<Instant>,
    /// The largest frame we send or accept.
    pub(super) max_frame: u32,
    pub(super) progress: Option<Arc<dyn ProgressSink>>,
    pub(super) timing: Timing,
    pub(super) limits: Limits,
    pub(super) epoch: Instant,
    pub(super) resumed: usize,
    pub(super) arbiter: arbiter::Arbiter,
}

impl Shared {
    pub(super) fn lock(&self) -> MutexGuard<'_, State> {
        // A panic in another task while holding the lock leaves the state as consistent
        // as the scheduler's single-step methods make it; carry on.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(super) fn now(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }
}
