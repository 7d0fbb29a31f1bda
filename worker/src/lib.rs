//! The `kugel-worker` process: joins a coordinator, loads the job's scene, renders the
//! tiles it leases and returns each with the BLAKE3 hash of its canonical bytes.
//!
//! The async runtime only talks to the coordinator; tiles render on a dedicated rayon
//! pool and come back over a channel, so a long tile never delays a heartbeat.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use kugel_protocol::{
    client_handshake, coord_msg_name, expect_frame, hex, AuthKey, Bytes, Connection, CoordMsg, JobInfo, ProtocolError,
    Role, TileResult, WorkerMsg,
};
use kugel_shared::image::TileImage;
use kugel_shared::{render_tile, PreparedScene};

pub mod fetch;
pub mod frames;
use frames::{FrameCache, Placed};
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tracing::{info, warn};

/// The environment variable that makes a worker misbehave on purpose, for testing the
/// coordinator: `flip-bit:N` flips one bit of tile `N`'s first pixel (`flip-bit:all`: of
/// every tile's); `exit-after:N`
/// quits (as a crash would: the socket closes) after sending `N` results; `hang-after:N`
/// goes silent after `N` results, holding its leases and its connection;
/// `corrupt-chunk:N` flips a bit of the `N`-th scene chunk received (0-based), as a
/// corrupting link would; `exit-after-chunks:N` quits after writing `N` chunks of the
/// scene's files (a download cut short); `slow-write:MS` waits `MS` milliseconds before
/// writing each chunk (a slow cache disk).
///
/// Only builds with the cargo feature `fault-injection` (which the integration tests
/// turn on, and release builds do not) obey it; others refuse to start while it is set.
pub const FAULT_ENV: &str = "KUGEL_WORKER_FAULT";

/// A deliberate fault (tests only).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// Flip the lowest bit of the red channel of the first pixel of tile `tile` (of every
    /// tile if `None`), and hash the flipped pixels, so only a second render can notice.
    FlipBit { tile: Option<u32> },
    /// Stop with an error after sending this many results.
    ExitAfter(u64),
    /// Stop all work and all messages after sending this many results, but stay connected.
    HangAfter(u64),
    /// Corrupt the `n`-th chunk of the scene's files received (0-based).
    CorruptChunk(u64),
    /// Stop with an error once this many chunks of the scene's files are written.
    ExitAfterChunks(u64),
    /// Wait this many milliseconds before writing each chunk of the scene's files.
    SlowWrite(u64),
}

impl std::str::FromStr for Fault {
    type Err = String;
    fn from_str(s: &str) -> Result<Fault, String> {
        let (kind, n) = s.split_once(':').unwrap_or((s, ""));
        let bad = || {
            format!("{FAULT_ENV} must be flip-bit:N, flip-bit:all, exit-after:N, hang-after:N, corrupt-chunk:N, exit-after-chunks:N or slow-write:MS with N or MS an integer, got {s:?}")
        };
        if (kind, n) == ("flip-bit", "all") {
            return Ok(Fault::FlipBit { tile: None });
        }
        let n: u64 = n.parse().map_err(|_| bad())?;
        match kind {
            "flip-bit" => Ok(Fault::FlipBit {
                tile: Some(u32::try_from(n).map_err(|_| bad())?),
            }),
            "exit-after" => Ok(Fault::ExitAfter(n)),
            "hang-after" => Ok(Fault::HangAfter(n)),
            "corrupt-chunk" => Ok(Fault::CorruptChunk(n)),
            "exit-after-chunks" => Ok(Fault::ExitAfterChunks(n)),
            "slow-write" => Ok(Fault::SlowWrite(n)),
            _ => Err(bad()),
        }
    }
}

/// How a worker runs.
#[derive(Clone, Debug)]
pub struct WorkerOptions {
    /// Rendering threads (default: all cores).
    pub threads: usize,
    /// Name for the coordinator's logs and `kugel status`.
    pub name: String,
    /// Directory of the scene's files by hash; a file found here is not fetched again.
    pub cache_dir: Option<PathBuf>,
    /// Read the scene's files where the coordinator reads them, if this machine sees
    /// them and they hash right (default); else always fetch them.
    pub shared_paths: bool,
    pub fault: Option<Fault>,
}

impl WorkerOptions {
    /// Defaults: all cores, `host:pid`, no cache, the fault from `KUGEL_WORKER_FAULT`.
    pub fn from_env(threads: Option<usize>) -> Result<WorkerOptions> {
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_owned())
            .unwrap_or_else(|_| "worker".into());
        let fault = match std::env::var(FAULT_ENV) {
            Ok(v) if !v.is_empty() => {
                if !cfg!(feature = "fault-injection") {
                    bail!("{FAULT_ENV} is set, but this kugel-worker was built without the `fault-injection` feature; unset it");
                }
                Some(v.parse().map_err(|e: String| anyhow!(e))?)
            }
            _ => None,
        };
        let max = kugel_shared::scheduler::MAX_THREADS as usize;
        if let Some(t) = threads.filter(|t| !(1..=max).contains(t)) {
            bail!("--threads {t}: a worker renders with 1 to {max} threads");
        }
        Ok(WorkerOptions {
            threads: threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
            name: format!("{host}:{}", std::process::id()),
            cache_dir: None,
            shared_paths: true,
            fault,
        })
    }
}

/// What a worker did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct WorkerReport {
    pub tiles_rendered: u64,
    /// Bytes of the scene's files fetched from the coordinator.
    pub scene_bytes_fetched: u64,
    /// Chunks that failed their hash on arrival and were fetched again.
    pub chunks_refetched: u64,
}

/// Connect to `addr`, retrying until `timeout` (the coordinator may still be starting);
/// from the local address `source` if given (a multi-homed host choosing its network).
pub async fn connect(addr: &str, timeout: Duration, source: Option<std::net::IpAddr>) -> Result<TcpStream> {
    let deadline = tokio::time::Instant::now() + timeout;
    let attempt = || async {
        let Some(ip) = source else {
            return TcpStream::connect(addr).await;
        };
        let target = tokio::net::lookup_host(addr)
            .await?
            .find(|a| a.is_ipv4() == ip.is_ipv4())
            .ok_or_else(|| std::io::Error::other(format!("{addr} has no address of the same family as {ip}")))?;
        let socket = if ip.is_ipv4() {
            tokio::net::TcpSocket::new_v4()?
        } else {
            tokio::net::TcpSocket::new_v6()?
        };
        socket.bind(std::net::SocketAddr::new(ip, 0))?;
        socket.connect(target).await
    };
    loop {
        match attempt().await {
            Ok(s) => {
                let _ = s.set_nodelay(true);
                return Ok(s);
            }
            Err(e) if tokio::time::Instant::now() >= deadline => {
                bail!(
                    "cannot connect to the coordinator at {addr} within {} s: {e}",
                    timeout.as_secs()
                )
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// Work for the coordinator on `stream` until it says the job is done.
pub async fn run(stream: TcpStream, key: &AuthKey, opts: &WorkerOptions) -> Result<WorkerReport> {
    let pool = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(opts.threads.max(1))
            .thread_name(|i| format!("kugel-render-{i}"))
            .build()
            .context("building the render thread pool")?,
    );
    let mut conn = client_handshake(stream, key, Role::Worker, &opts.name, opts.threads as u32).await?;
    let info = match expect_frame::<_, CoordMsg>(&mut conn, "Welcome", Duration::from_secs(30)).await? {
        CoordMsg::Welcome(info) => info,
        CoordMsg::Refused { reason } => bail!("the coordinator refused us: {reason}"),
        other => {
            return Err(ProtocolError::Unexpected {
                got: coord_msg_name(&other).into(),
                expected: "Welcome",
            }
            .into())
        }
    };
    info!(job = %hex(&info.job_id), scene = %hex(&info.scene_hash), "joined");
    let heartbeat = Duration::from_millis(info.heartbeat_ms.max(10));
    let fetch_opts = fetch::FetchOptions {
        cache_dir: opts.cache_dir.clone(),
        shared_paths: opts.shared_paths,
        corrupt_chunk: match opts.fault {
            Some(Fault::CorruptChunk(n)) => Some(n),
            _ => None,
        },
        exit_after_chunks: match opts.fault {
            Some(Fault::ExitAfterChunks(n)) => Some(n),
            _ => None,
        },
        slow_write: match opts.fault {
            Some(Fault::SlowWrite(ms)) => Some(Duration::from_millis(ms)),
            _ => None,
        },
    };
    let files = fetch::obtain(&mut conn, &info.files, &fetch_opts, heartbeat).await?;
    if !info.frames.is_empty() {
        // An animation: each frame is loaded when its first tile is leased.
        if kugel_shared::animation::animation_hash(&info.frames).as_bytes() != &info.scene_hash {
            bail!("the job's frames do not make the job's animation hash: the coordinator sent an inconsistent job");
        }
        conn.send(&WorkerMsg::Ready {
            scene_hash: info.scene_hash,
        })
        .await?;
        let local = Arc::new(files.local.clone());
        let mut report = render_loop(conn, pool, FrameCache::default(), local, &info, opts).await?;
        drop(files._temp);
        report.scene_bytes_fetched = files.fetched;
        report.chunks_refetched = files.refetched;
        return Ok(report);
    }
    // Load and prepare on the render pool, heartbeating meanwhile (a big scene takes
    // minutes). The particles are parsed straight into the scene's array and converted
    // in place; the files' pages are released window by window.
    let (job_files, want, bvh) = (info.files.clone(), info.scene_hash, info.bvh);
    let settings = info.settings;
    let local = files.local.clone();
    let prepare = on_pool(&pool, move || -> Result<PreparedScene> {
        let scene = job_files.load(&local).map_err(|e| anyhow!("{e}"))?;
        let got = scene.content_hash();
        if got.as_bytes() != &want {
            bail!(
                "the scene loaded from its files hashes to {}, the job's to {}: this worker's build reads the files differently (use the coordinator's version, renderer {})",
                got.to_hex(),
                hex(&want),
                kugel_shared::RENDERER_VERSION
            );
        }
        // A lit job's light grids are built here, under the heartbeat, not in its
        // first tile; a closed-form job builds none.
        let prepared = PreparedScene::new(scene, bvh);
        prepared.ready_for(&settings);
        Ok(prepared)
    });
    let prepared = {
        tokio::pin!(prepare);
        let mut beat = tokio::time::interval(heartbeat);
        beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                r = &mut prepare => break r??,
                _ = beat.tick() => conn.send(&WorkerMsg::Heartbeat).await?,
            }
        }
    };
    drop(files._temp);
    conn.send(&WorkerMsg::Ready { scene_hash: want }).await?;
    let cache = FrameCache::still(Arc::new(prepared));
    let mut report = render_loop(conn, pool, cache, Arc::new(Vec::new()), &info, opts).await?;
    report.scene_bytes_fetched = files.fetched;
    report.chunks_refetched = files.refetched;
    Ok(report)
}

/// Run `f` on the render pool and await its result without blocking the runtime.
async fn on_pool<T: Send + 'static>(pool: &rayon::ThreadPool, f: impl FnOnce() -> T + Send + 'static) -> Result<T> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    pool.spawn(move || {
        let _ = tx.send(f());
    });
    rx.await.map_err(|_| anyhow!("a render thread panicked"))
}

/// Render one tile and hash its canonical bytes (on a pool thread).
fn render_and_hash(
    scene: &PreparedScene,
    info: &JobInfo,
    index: u32,
    tile: kugel_shared::image::Tile,
    fault: Option<Fault>,
) -> TileResult {
    let mut img: TileImage = render_tile(scene, &info.settings, tile);
    if matches!(fault, Some(Fault::FlipBit { tile }) if tile.is_none_or(|t| t == index)) {
        if let Some(p) = img.pixels.first_mut() {
            p.rgba[0] = f32::from_bits(p.rgba[0].to_bits() ^ 1);
        }
    }
    let canonical = img.canonical_bytes();
    TileResult {
        job_id: info.job_id,
        index,
        hash: *blake3::hash(&canonical).as_bytes(),
        canonical: Bytes(canonical),
    }
}

/// Lease, render and return tiles until the coordinator says the job is done. `cache`
/// holds the still's scene, or starts empty for an animation, whose frames are loaded
/// from `local` (the job's files here) as their tiles are leased.
async fn render_loop(
    mut conn: Connection<TcpStream>,
    pool: Arc<rayon::ThreadPool>,
    mut cache: FrameCache,
    local: Arc<Vec<PathBuf>>,
    info: &JobInfo,
    opts: &WorkerOptions,
) -> Result<WorkerReport> {
    let job = Arc::new(info.clone());
    let (prep_tx, mut prep_rx) = mpsc::unbounded_channel::<(u32, Result<Box<PreparedScene>>)>();
    let threads = opts.threads.max(1);
    // Keep twice as many tiles as threads on hand, and ask for more when the queue falls
    // to the thread count, so the pool never waits for the network.
    let depth = (2 * threads) as u32;
    let (tx, mut rx) = mpsc::unbounded_channel::<TileResult>();
    let mut in_flight: u32 = 0;
    let mut requested = true;
    let mut retry_at: Option<tokio::time::Instant> = None;
    let mut report = WorkerReport::default();
    let mut heartbeat = tokio::time::interval(Duration::from_millis(info.heartbeat_ms.max(10)));
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    conn.send(&WorkerMsg::Request { max: depth }).await?;
    loop {
        enum Event {
            Frame(Option<CoordMsg>),
            Rendered(TileResult),
            Prepared(u32, Result<Box<PreparedScene>>),
            Heartbeat,
            Retry,
        }
        let event = tokio::select! {
            f = conn.read_frame::<CoordMsg>() => Event::Frame(f?),
            Some(r) = rx.recv() => Event::Rendered(r),
            Some((k, p)) = prep_rx.recv() => Event::Prepared(k, p),
            _ = heartbeat.tick() => Event::Heartbeat,
            _ = tokio::time::sleep_until(retry_at.unwrap_or_else(tokio::time::Instant::now)), if retry_at.is_some() => Event::Retry,
        };
        match event {
            Event::Frame(None) => {
                bail!("the coordinator closed the connection before the job was done")
            }
            Event::Frame(Some(m)) => match m {
                CoordMsg::Lease { job_id, tiles } => {
                    requested = false;
                    if job_id != info.job_id {
                        bail!(
                            "the coordinator leased tiles of job {} in job {}",
                            hex(&job_id),
                            hex(&info.job_id)
                        );
                    }
                    for t in tiles {
                        in_flight += 1;
                        match cache.place(t) {
                            Placed::Render(scene, t) => spawn_render(&pool, scene, &job, t, &tx, opts.fault),
                            Placed::Waiting => {}
                            Placed::Load(k) => {
                                let (job, local, prep_tx) = (job.clone(), local.clone(), prep_tx.clone());
                                pool.spawn(move || {
                                    let _ = prep_tx.send((k, frames::load_frame(&job, &local, k).map(Box::new)));
                                });
                            }
                        }
                    }
                }
                CoordMsg::Wait { retry_ms } => {
                    requested = false;
                    retry_at =
                        Some(tokio::time::Instant::now() + Duration::from_millis(retry_ms.clamp(1, 10_000) as u64));
                }
                CoordMsg::Done => {
                    info!(tiles = report.tiles_rendered, "job done");
                    return Ok(report);
                }
                CoordMsg::Refused { reason } => bail!("the coordinator refused us: {reason}"),
                CoordMsg::Rejected { index, reason } => {
                    warn!(tile = index, "the coordinator rejected a result: {reason}")
                }
                other => {
                    return Err(ProtocolError::Unexpected {
                        got: coord_msg_name(&other).into(),
                        expected: "Lease, Wait or Done",
                    }
                    .into())
                }
            },
            Event::Prepared(k, prepared) => {
                let prepared = prepared?;
                let number = job.frames.get(k as usize).map_or(0, |f| f.frame);
                info!(frame = number, held = cache.held() + 1, "frame prepared");
                for (scene, t) in cache.prepared(k, Arc::new(*prepared)) {
                    spawn_render(&pool, scene, &job, t, &tx, opts.fault);
                }
            }
            Event::Rendered(r) => {
                // Send every result that is ready in the same write.
                let mut next = Some(r);
                while let Some(r) = next.take() {
                    in_flight -= 1;
                    report.tiles_rendered += 1;
                    cache.sent(r.index);
                    conn.write_frame(&WorkerMsg::Result(r))?;
                    if fault_due(opts.fault, report.tiles_rendered) {
                        break;
                    }
                    next = rx.try_recv().ok();
                }
            }
            Event::Heartbeat => conn.write_frame(&WorkerMsg::Heartbeat)?,
            Event::Retry => retry_at = None,
        }
        if !requested && retry_at.is_none() && in_flight <= threads as u32 {
            conn.write_frame(&WorkerMsg::Request { max: depth - in_flight })?;
            requested = true;
        }
        if conn.pending_write() > 0 {
            conn.flush().await?;
        }
        if fault_due(opts.fault, report.tiles_rendered) {
            let n = report.tiles_rendered;
            if let Some(Fault::ExitAfter(_)) = opts.fault {
                bail!("fault injection ({FAULT_ENV}): exiting after {n} tiles");
            }
            warn!("fault injection ({FAULT_ENV}): hanging after {n} tiles");
            std::future::pending::<()>().await;
        }
    }
}

/// Render a leased tile on the pool; the result comes back on `tx`.
fn spawn_render(
    pool: &rayon::ThreadPool,
    scene: Arc<PreparedScene>,
    info: &Arc<JobInfo>,
    t: kugel_protocol::LeasedTile,
    tx: &mpsc::UnboundedSender<TileResult>,
    fault: Option<Fault>,
) {
    let (info, tx) = (info.clone(), tx.clone());
    pool.spawn_fifo(move || {
        let _ = tx.send(render_and_hash(&scene, &info, t.index, t.tile, fault));
    });
}

/// Whether an `exit-after`/`hang-after` fault should strike now.
fn fault_due(fault: Option<Fault>, sent: u64) -> bool {
    matches!(fault, Some(Fault::ExitAfter(n) | Fault::HangAfter(n)) if sent >= n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_spec_parses() {
        assert_eq!("flip-bit:7".parse::<Fault>(), Ok(Fault::FlipBit { tile: Some(7) }));
        assert_eq!("flip-bit:all".parse::<Fault>(), Ok(Fault::FlipBit { tile: None }));
        assert!("flip-bit:x".parse::<Fault>().is_err());
        assert_eq!("exit-after:3".parse::<Fault>(), Ok(Fault::ExitAfter(3)));
        assert_eq!("hang-after:0".parse::<Fault>(), Ok(Fault::HangAfter(0)));
        assert!("crash".parse::<Fault>().is_err());
        assert_eq!("exit-after-chunks:2".parse::<Fault>(), Ok(Fault::ExitAfterChunks(2)));
        assert_eq!("slow-write:250".parse::<Fault>(), Ok(Fault::SlowWrite(250)));
        assert!("slow-write:".parse::<Fault>().is_err());
    }
}
