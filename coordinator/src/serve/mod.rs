//! The coordinator: leases tiles to workers over TCP, verifies and journals their
//! results, and assembles the image.
//!
//! [`run`] takes its listener and its shutdown future from the caller (as in tokio's
//! mini-redis), so tests bind `127.0.0.1:0`. Each connection is a task; the tasks share
//! one `State` behind a mutex that is never held across an `.await`. Journal writes
//! and their fsyncs run on a dedicated thread that commits tiles in batches (group
//! commit), so thousands of results per second cost a few fsyncs, and a tile counts as
//! done only after its record is durable. The coordinator renders only to check: the
//! tiles of the local sample, disputed tiles, and tiles no other host can confirm
//! (`arbiter`).
//!
//! The threat model is in docs/DISTRIBUTED.md: every worker holds the token, so any
//! of them may lie, and several connections may be one attacker. Results count only on
//! a lease ([`kugel_shared::scheduler`]); votes and exclusions are per host.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc as std_mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use kugel_protocol::{hex, AuthKey, CoordMsg, JobInfo, PROTOCOL_VERSION};
use kugel_shared::image::Image;
use kugel_shared::scheduler::WorkerId;
use tokio::net::TcpListener;
use tokio::sync::Notify;
use tracing::{info, warn};

use crate::manifest::{self, Manifest, MANIFEST_FORMAT};
use crate::progress::Progress;

mod arbiter;
mod chunks;
mod frames;
mod job;
mod journal_writer;
mod session;
mod state;
mod status;
mod verdict;

pub use frames::FrameOutput;
pub use job::{check_of, in_sample, Job, JobSpec};
use journal_writer::journal_loop;
use session::handle_peer;
use state::{Conns, Peer, RateLimit, Shared, State};

/// Deadlines and intervals of the protocol.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    /// A lease lapses this long after it was granted or last renewed by a heartbeat, and
    /// a worker silent this long is dropped.
    pub lease_timeout: Duration,
    /// A lease lapses this long after it was granted, heartbeats or not (hung renders,
    /// hoarders).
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

/// Caps on connections and the coordinator's own checking work.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Connections (authenticated or not) from one address.
    pub conns_per_addr: usize,
    /// Connections still in their handshake from one address.
    pub preauth_per_addr: usize,
    /// Connections still in their handshake, in total.
    pub preauth_total: usize,
    /// Threads the coordinator renders its checks with.
    pub verify_threads: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            conns_per_addr: 64,
            preauth_per_addr: 8,
            preauth_total: 256,
            verify_threads: 1,
        }
    }
}

/// The result of a finished job.
pub struct Rendered {
    /// The still's image (for an animation, each frame's image was written to its file
    /// as it completed, and this is empty).
    pub image: Image,
    pub manifest: Manifest,
    /// Tiles restored from the journal rather than rendered in this run.
    pub resumed: usize,
    /// Tiles verified and committed in this run.
    pub committed: usize,
    /// Bytes of the scene's files sent to workers (none for workers that had them).
    pub scene_bytes_sent: u64,
}

/// Serve `job` on `listener` until every tile is verified and committed (returning the
/// image and manifest), the job fails, or `shutdown` completes (an error that says how
/// to resume).
pub async fn run(
    listener: TcpListener,
    key: AuthKey,
    job: Job,
    limits: Limits,
    shutdown: impl Future<Output = ()>,
) -> Result<Rendered> {
    let Job {
        header,
        bvh,
        timing,
        tiles,
        scene,
        max_frame,
        sched,
        book,
        frames,
        initial_writes,
        provenance,
        journal,
        resumed,
        progress,
        ..
    } = job;
    let files = chunks::open_files(&scene.files)?;
    let info = JobInfo {
        job_id: header.job_id,
        scene_hash: header.scene_hash,
        files: scene.files,
        settings: header.settings,
        bvh,
        heartbeat_ms: timing.heartbeat.as_millis() as u64,
        frames,
    };
    let animated = book.animated();
    let (frame_tx, frame_rx) = std_mpsc::channel();
    for w in initial_writes {
        let _ = frame_tx.send(w);
    }
    let journal_dir = journal.as_ref().and_then(|j| j.path().parent().map(|p| p.to_owned()));
    let (journal_tx, journal_rx) = std_mpsc::channel();
    let has_journal = journal.is_some();
    let (arbiter, arbiter_rx) = arbiter::Arbiter::new();
    let shared = Arc::new(Shared {
        state: Mutex::new(State {
            sched,
            book,
            frame_tx: animated.then_some(frame_tx),
            still: None,
            peers: BTreeMap::new(),
            provenance,
            faults: Vec::new(),
            incidents: BTreeMap::new(),
            fatal: None,
            committed: 0,
            first_commit: None,
            journal_tx: has_journal.then_some(journal_tx),
            conns: Conns::default(),
            handshake_log: RateLimit::new(),
            violation_log: RateLimit::new(),
        }),
        changed: Notify::new(),
        left: Notify::new(),
        key,
        info,
        tiles,
        files,
        scene_bytes_sent: AtomicU64::new(0),
        loading: AtomicU64::new(0),
        first_ready: std::sync::OnceLock::new(),
        max_frame,
        progress,
        timing,
        limits,
        epoch: Instant::now(),
        resumed,
        arbiter,
    });
    let journal_thread = journal.map(|j| {
        let shared = shared.clone();
        std::thread::Builder::new()
            .name("kugel-journal".into())
            .spawn(move || journal_loop(j, journal_rx, &shared))
            .expect("spawning the journal thread")
    });
    let writer_thread = animated.then(|| {
        let shared = shared.clone();
        std::thread::Builder::new()
            .name("kugel-frames".into())
            .spawn(move || frames::writer_loop(frame_rx, &shared))
            .expect("spawning the frame writer thread")
    });
    let arbiter_thread = {
        let shared = shared.clone();
        std::thread::Builder::new()
            .name("kugel-verify".into())
            .spawn(move || arbiter::arbiter_loop(&shared, bvh, arbiter_rx))
            .expect("spawning the verification thread")
    };
    let addr = listener.local_addr().ok();
    let (units, frame_count) = {
        let st = shared.lock();
        (st.sched.tile_count(), st.book.frame_count())
    };
    info!(
        "job {} on {}: {} work units ({} tiles x {} frame(s)), {} restored from the journal",
        hex(&header.job_id),
        addr.map(|a| a.to_string()).unwrap_or_default(),
        units,
        shared.tiles.len(),
        frame_count,
        resumed
    );

    let outcome = serve_until_done(&listener, &shared, shutdown).await;

    // Tell every connected worker that we are done (or going away), then stop the
    // journal and the verification thread.
    let peers: Vec<_> = {
        let mut st = shared.lock();
        st.journal_tx = None; // ends the journal thread once it has drained
        st.frame_tx = None; // and the frame writer once it has written what it has
        st.peers
            .values()
            .filter(|p| p.connected)
            .map(|p| p.tx.clone())
            .collect()
    };
    shared.arbiter.stop();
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
    if let Some(t) = writer_thread {
        tokio::task::spawn_blocking(move || t.join())
            .await
            .context("joining the frame writer thread")?
            .map_err(|_| anyhow::anyhow!("the frame writer thread panicked"))?;
    }
    tokio::task::spawn_blocking(move || arbiter_thread.join())
        .await
        .context("joining the verification thread")?
        .map_err(|_| anyhow::anyhow!("the verification thread panicked"))?;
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
    if let Some(p) = &shared.progress {
        p.finish(&progress_of(&shared));
    }
    let mut st = shared.lock();
    let hashes = st.sched.hashes().context("the job ended with tiles missing")?;
    let per = shared.tiles.len().max(1);
    let (tiles, image_hash, frames) = if st.book.animated() {
        let image_hashes = st.book.hashes().context("the job ended with frames not written")?;
        let frames: Vec<manifest::ManifestFrame> = shared
            .info
            .frames
            .iter()
            .enumerate()
            .map(|(k, f)| {
                let range = k * per..(k + 1) * per;
                let exr = st.book.output(k as u32).map(|o| o.exr.clone()).unwrap_or_default();
                manifest::ManifestFrame {
                    frame: f.frame,
                    image: manifest::relative_to_manifest(&header.output, &exr),
                    scene_hash: hex(&f.content_hash),
                    image_hash: image_hashes[k].clone(),
                    tiles_root: manifest::tiles_root(&hashes[range.clone()]).to_hex().to_string(),
                    tiles: manifest::tile_entries(&shared.tiles, &hashes[range.clone()], &st.provenance[range]),
                }
            })
            .collect();
        let roots: Vec<(u64, [u8; 32])> = frames
            .iter()
            .map(|f| {
                let h = kugel_protocol::parse_hex::<32>(&f.image_hash).unwrap_or([0; 32]);
                (f.frame, h)
            })
            .collect();
        (Vec::new(), manifest::frames_root(&roots).to_hex().to_string(), frames)
    } else {
        let image = st.book.take_still();
        let h = image.hash().to_hex().to_string();
        st.still = Some(image);
        (
            manifest::tile_entries(&shared.tiles, &hashes, &st.provenance),
            h,
            Vec::new(),
        )
    };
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
        tiles,
        tiles_root: manifest::tiles_root(&hashes).to_hex().to_string(),
        image_hash,
        verify_local: header.verify_local,
        excluded_hosts: st.sched.excluded_hosts().map(|h| h.to_string()).collect(),
        faults: st.faults.clone(),
        incidents: st.incidents.values().cloned().collect(),
        frames,
    };
    Ok(Rendered {
        // Moved, not copied: the coordinator's memory is one image.
        image: st.still.take().unwrap_or_else(|| Image::new(0, 0)),
        manifest,
        resumed: shared.resumed,
        committed: st.committed,
        scene_bytes_sent: shared.scene_bytes_sent.load(Ordering::Relaxed),
    })
}

/// A snapshot of the job's progress (one short hold of the lock).
fn progress_of(shared: &Shared) -> Progress {
    let st = shared.lock();
    let per = shared.tiles.len().max(1);
    let units = st.sched.tile_count();
    let pixels_done = (0..units as u32)
        .filter(|&i| st.sched.is_done(i))
        .map(|i| shared.tiles[i as usize % per].pixel_count() as u64)
        .sum();
    let frame_pixels: u64 = shared.tiles.iter().map(|t| t.pixel_count() as u64).sum();
    let frames = st.book.frame_count() as u64;
    Progress {
        tiles_total: units as u64,
        tiles_done: st.sched.done_count() as u64,
        pixels_total: frame_pixels * frames,
        pixels_done,
        resumed_tiles: shared.resumed as u64,
        workers_connected: st.peers.values().filter(|p| p.connected).count() as u64,
        workers_loading: shared.loading.load(Ordering::Relaxed),
        scene_bytes_sent: shared.scene_bytes_sent.load(Ordering::Relaxed),
        elapsed: shared.epoch.elapsed(),
        rendering: shared.first_ready.get().map(|t| t.elapsed()),
        frames_total: if st.book.animated() { frames } else { 0 },
        frames_done: if st.book.animated() {
            st.book.frames_written() as u64
        } else {
            0
        },
    }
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
    let mut progress_tick = tokio::time::interval(Duration::from_millis(200));
    progress_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut next_id: WorkerId = 1;
    // The shutdown signal came while only the coordinator's own work was left.
    let mut draining = false;
    loop {
        {
            let st = shared.lock();
            if let Some(f) = &st.fatal {
                bail!("{f}");
            }
            if st.finished() {
                return Ok(());
            }
        }
        tokio::select! {
            _ = &mut shutdown, if !draining => {
                // Workers see the job complete (and exit) once every tile is committed,
                // which can be before the last frames are written (an animation): that
                // is the coordinator's own work, so finish it rather than lose it. The
                // ticker below wakes the loop until it is done.
                let st = shared.lock();
                if st.finished() {
                    return Ok(());
                }
                if !st.sched.is_complete() {
                    bail!("interrupted");
                }
                draining = true;
            }
            _ = shared.changed.notified() => {}
            _ = progress_tick.tick(), if shared.progress.is_some() => {
                if let Some(p) = &shared.progress {
                    p.update(&progress_of(shared));
                }
            }
            _ = ticker.tick() => on_tick(shared),
            accepted = listener.accept() => match accepted {
                Ok((stream, addr)) => {
                    if let Some(admitted) = session::admit(shared, addr) {
                        let id = next_id;
                        next_id += 1;
                        let shared = shared.clone();
                        tokio::spawn(async move { handle_peer(shared, stream, addr, id, admitted).await });
                    }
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

/// Lapse overdue leases, and hand tiles no other host can confirm to the arbiter.
fn on_tick(shared: &Shared) {
    let now = shared.now();
    let mut st = shared.lock();
    let released = st.sched.expire(now);
    if !released.is_empty() {
        info!(
            "{} lease(s) lapsed (worker silent, too slow, or holding tiles it does not render); tiles {:?} go to workers on other hosts first",
            released.len(),
            released.iter().take(8).map(|r| r.0).collect::<Vec<_>>()
        );
        for &(tile, w) in &released {
            let (name, address) = st.peer_label(w);
            st.incident(
                "lease-lapsed",
                address,
                name,
                Some(tile),
                "a lease ran out without a result".into(),
            );
        }
    }
    let grace = shared.timing.lease_timeout.as_millis() as u64;
    let local = st.sched.unconfirmable(now, grace);
    drop(st);
    if !local.is_empty() {
        info!(
            "no connected worker on another host can confirm {} tile(s) of the peer sample; the coordinator renders them itself",
            local.len()
        );
        for t in local {
            shared.arbiter.request(t);
        }
    }
}
