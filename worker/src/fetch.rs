//! Getting the job's scene files: from the cache, from a shared file system, or from the
//! coordinator in verified chunks (`kugel_protocol::transfer`).
//!
//! For each file of `JobInfo::files`, in this order:
//!
//! 1. the cache (`--cache-dir`): `DIR/<BLAKE3 hex>`, used if it hashes to the job's file;
//! 2. the coordinator's own path, if this machine sees it (a shared file system, the
//!    local `kugel render`) and it hashes to the job's file; a file there that differs
//!    is reported and not used;
//! 3. the coordinator: the missing chunks of `DIR/<hex>.part` (in the cache, or a
//!    temporary directory without one) are fetched, each checked against its hash before
//!    it is written, and the file is renamed to `DIR/<hex>` once complete. A partial
//!    file left by an interrupted download keeps the chunks that check out, so the
//!    download resumes.
//!
//! Checking a file by hash reads it once (on all cores); nothing is trusted by name,
//! size or date.

use std::collections::{BTreeMap, VecDeque};
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use kugel_protocol::transfer::{FETCH_RETRIES, FETCH_WINDOW};
use kugel_protocol::{
    coord_msg_name, hex, ChunkInFrame, Connection, CoordMsg, FetchChunk, Frame, ProtocolError, WorkerMsg,
};
use kugel_shared::content::{read_chunk, FileDigest};
use kugel_shared::scene_source::{SceneFileEntry, SceneFiles};
use tokio::net::TcpStream;
use tracing::{info, warn};

/// Where the worker looks for files, and a fault to inject (tests).
#[derive(Clone, Debug, Default)]
pub struct FetchOptions {
    pub cache_dir: Option<PathBuf>,
    /// Use the coordinator's paths where this machine sees them.
    pub shared_paths: bool,
    /// Flip one bit of the `n`-th chunk received (0-based), as a corrupting link would.
    pub corrupt_chunk: Option<u64>,
    /// Fail once this many chunks are written (a download cut short; tests).
    pub exit_after_chunks: Option<u64>,
    /// Wait this long before writing each chunk (a slow disk; tests).
    pub slow_write: Option<Duration>,
}

/// The job's files on this machine.
pub struct Obtained {
    /// `local[k]` holds `files.files[k]`.
    pub local: Vec<PathBuf>,
    /// Bytes fetched from the coordinator.
    pub fetched: u64,
    /// Chunks that failed their hash on arrival and were fetched again.
    pub refetched: u64,
    /// The temporary directory of files fetched without a cache (deleted on drop).
    pub _temp: Option<tempfile::TempDir>,
}

/// Hash a file on a blocking thread.
async fn digest_of(path: &Path, chunk_size: u32) -> std::io::Result<FileDigest> {
    let path = path.to_owned();
    tokio::task::spawn_blocking(move || FileDigest::of_file(&path, chunk_size))
        .await
        .map_err(std::io::Error::other)?
}

/// Whether `path` holds exactly the file of `entry` (read and hashed).
async fn holds(path: &Path, entry: &SceneFileEntry) -> Result<bool, String> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => {}
        _ => return Ok(false),
    }
    let d = digest_of(path, entry.digest.chunk_size)
        .await
        .map_err(|e| format!("{}: {e}", path.display()))?;
    if d.hash() == entry.digest.hash() {
        Ok(true)
    } else {
        Err(format!(
            "{} ({}) has BLAKE3 {} ({} bytes), the job's file has {} ({} bytes)",
            entry.name,
            path.display(),
            d.hash().to_hex(),
            d.len,
            entry.digest.hash().to_hex(),
            entry.digest.len
        ))
    }
}

/// Find or fetch every file of `files`. `heartbeat` is sent while this takes time.
pub async fn obtain(
    conn: &mut Connection<TcpStream>,
    files: &SceneFiles,
    opts: &FetchOptions,
    heartbeat: Duration,
) -> Result<Obtained> {
    files
        .check()
        .map_err(|e| anyhow::anyhow!("the coordinator's file list is invalid: {e}"))?;
    let mut local: Vec<Option<PathBuf>> = vec![None; files.files.len()];
    for (k, entry) in files.files.iter().enumerate() {
        let name = hex(&entry.digest.hash);
        if let Some(dir) = &opts.cache_dir {
            let p = dir.join(&name);
            match holds(&p, entry).await {
                Ok(true) => {
                    info!(file = %entry.name, path = %p.display(), "from the cache");
                    local[k] = Some(p);
                    continue;
                }
                Ok(false) => {}
                Err(e) => warn!("ignoring the cached copy: {e}"),
            }
        }
        if opts.shared_paths {
            match holds(&entry.path, entry).await {
                Ok(true) => {
                    info!(file = %entry.name, "read where the coordinator reads it (shared path)");
                    local[k] = Some(entry.path.clone());
                    continue;
                }
                Ok(false) => {}
                Err(e) => warn!("not using the file at the coordinator's path: {e}; fetching the coordinator's copy"),
            }
        }
    }
    let missing: Vec<usize> = (0..files.files.len()).filter(|&k| local[k].is_none()).collect();
    let mut temp = None;
    let (mut fetched, mut refetched) = (0, 0);
    if !missing.is_empty() {
        let dir = match &opts.cache_dir {
            Some(d) => {
                std::fs::create_dir_all(d)
                    .with_context(|| format!("cannot create the cache folder {}", d.display()))?;
                d.clone()
            }
            None => {
                let t = tempfile::Builder::new()
                    .prefix("kugel-worker-")
                    .tempdir()
                    .context("cannot create a temporary folder for the scene's files")?;
                let p = t.path().to_owned();
                temp = Some(t);
                p
            }
        };
        let mut download = Download::new(files, &missing, &dir, opts)?;
        (fetched, refetched) = download.run(conn, heartbeat).await?;
        for (k, p) in download.finish()? {
            local[k] = Some(p);
        }
    }
    Ok(Obtained {
        local: local
            .into_iter()
            .map(|p| p.expect("every file found or fetched"))
            .collect(),
        fetched,
        refetched,
        _temp: temp,
    })
}

/// One file being downloaded into `DIR/<hex>.part`.
struct Partial {
    index: usize,
    entry: SceneFileEntry,
    file: Arc<File>,
    part: PathBuf,
    done: PathBuf,
}

/// Chunks waiting for the writer thread (each a frame's buffer of up to one chunk).
const WRITE_QUEUE: usize = 6;
/// The writer writes a chunk in pieces of this size. Measured on this project's test
/// machine (Linux 6.18, ext4, in a VM): `write` calls of 4 MiB into a new file cost about
/// 3 CPU-s per GB in the kernel, calls of 64 KiB 0.5 (the page cache takes large folios
/// for large writes, and there fresh large folios are slow to fill); see
/// docs/PERFORMANCE.md, "Scene transfer".
const WRITE_PIECE: usize = 64 << 10;

/// A received chunk for the writer thread: its bytes are `frame.payload()[bytes]`.
struct ToWrite {
    p: usize,
    chunk: u32,
    frame: Frame,
    bytes: std::ops::Range<usize>,
}

/// What the writer did with a chunk; the frame's buffer comes back for reuse.
struct Written {
    p: usize,
    chunk: u32,
    frame: Frame,
    /// `Ok(true)`: checked and written; `Ok(false)`: it failed its hash check.
    outcome: std::io::Result<bool>,
}

/// The downloads of one job: the chunks still wanted, in order.
struct Download {
    partials: Vec<Partial>,
    /// (partial index, chunk) still to request.
    queue: VecDeque<(usize, u32)>,
    /// Failures per (file, chunk).
    failures: BTreeMap<(u32, u32), u32>,
    corrupt_chunk: Option<u64>,
    exit_after_chunks: Option<u64>,
    slow_write: Option<Duration>,
    received: u64,
    written: u64,
}

impl Download {
    fn new(files: &SceneFiles, missing: &[usize], dir: &Path, opts: &FetchOptions) -> Result<Download> {
        let mut partials = Vec::new();
        let mut queue = VecDeque::new();
        for &k in missing {
            let entry = files.files[k].clone();
            let name = hex(&entry.digest.hash);
            let (part, done) = (dir.join(format!("{name}.part")), dir.join(&name));
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&part)
                .with_context(|| format!("cannot open {}", part.display()))?;
            let had = file.metadata()?.len();
            file.set_len(entry.digest.len)
                .with_context(|| format!("cannot size {} to {} bytes", part.display(), entry.digest.len))?;
            // Keep the chunks an interrupted download left that check out.
            let mut buf = Vec::new();
            let mut kept = 0;
            for c in 0..entry.digest.chunk_count() {
                let r = entry.digest.chunk_range(c);
                let ok = r.end <= had
                    && read_chunk(&file, entry.digest.len, entry.digest.chunk_size, c, &mut buf).is_ok()
                    && entry.digest.chunk_matches(c, &buf);
                if ok {
                    kept += 1;
                } else {
                    queue.push_back((partials.len(), c as u32));
                }
            }
            if kept > 0 {
                info!(file = %entry.name, chunks = kept, "resuming a partial download");
            }
            partials.push(Partial {
                index: k,
                entry,
                file: Arc::new(file),
                part,
                done,
            });
        }
        Ok(Download {
            partials,
            queue,
            failures: BTreeMap::new(),
            corrupt_chunk: opts.corrupt_chunk,
            exit_after_chunks: opts.exit_after_chunks,
            slow_write: opts.slow_write,
            received: 0,
            written: 0,
        })
    }

    /// Fetch every queued chunk, `FETCH_WINDOW` requests in flight; returns (bytes
    /// fetched, chunks fetched again after failing their hash).
    ///
    /// The runtime thread receives and decrypts; a writer thread checks each chunk
    /// against its hash and writes it, from the frame's own buffer, which then goes back
    /// to the connection for a later frame. At most [`WRITE_QUEUE`] chunks wait for the
    /// writer; while they do, no more frames are read (TCP holds the rest), and
    /// heartbeats go on, so a slow disk slows the download and nothing else.
    async fn run(&mut self, conn: &mut Connection<TcpStream>, heartbeat: Duration) -> Result<(u64, u64)> {
        let total: u64 = self.queue.iter().map(|&(p, c)| self.range_len(p, c)).sum();
        if self.queue.is_empty() {
            return Ok((0, 0));
        }
        info!(
            bytes = total,
            chunks = self.queue.len(),
            "fetching the scene's files from the coordinator"
        );
        let started = std::time::Instant::now();
        let targets: Vec<(SceneFileEntry, Arc<File>)> = self
            .partials
            .iter()
            .map(|p| (p.entry.clone(), p.file.clone()))
            .collect();
        let (to_writer, from_main) = tokio::sync::mpsc::channel::<ToWrite>(WRITE_QUEUE);
        let (to_main, mut written) = tokio::sync::mpsc::unbounded_channel::<Written>();
        let slow = self.slow_write;
        let writer = std::thread::Builder::new()
            .name("kugel-fetch-writer".into())
            .spawn(move || write_chunks(&targets, slow, from_main, to_main))
            .context("starting the thread that writes the scene's files")?;
        let result = self.exchange(conn, heartbeat, to_writer, &mut written).await;
        // `exchange` dropped its sender: the writer finishes what it holds and stops.
        drop(written);
        let _ = writer.join();
        conn.release_buffers();
        let (fetched, refetched) = result?;
        let secs = started.elapsed().as_secs_f64();
        if fetched > 0 {
            info!(
                bytes = fetched,
                seconds = secs,
                "fetched the scene's files at {:.0} MB/s",
                fetched as f64 / 1e6 / secs.max(1e-9)
            );
        }
        Ok((fetched, refetched))
    }

    async fn exchange(
        &mut self,
        conn: &mut Connection<TcpStream>,
        heartbeat: Duration,
        to_writer: tokio::sync::mpsc::Sender<ToWrite>,
        written: &mut tokio::sync::mpsc::UnboundedReceiver<Written>,
    ) -> Result<(u64, u64)> {
        // Requested and not yet received.
        let mut in_flight: BTreeMap<(u32, u32), usize> = BTreeMap::new();
        // Received, with the writer (queued or being written).
        let mut writing = 0usize;
        // Received, waiting for room in the writer's queue.
        let mut pending: Option<ToWrite> = None;
        // Chunks handed to the writer.
        let mut handed = 0u64;
        let (mut fetched, mut refetched) = (0u64, 0u64);
        let mut beat = tokio::time::interval(heartbeat.max(Duration::from_millis(10)));
        beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            while in_flight.len() < FETCH_WINDOW {
                let Some((p, c)) = self.queue.pop_front() else { break };
                let file = self.partials[p].index as u32;
                conn.write_frame(&WorkerMsg::Fetch(FetchChunk { file, chunk: c }))?;
                in_flight.insert((file, c), p);
            }
            if in_flight.is_empty() && writing == 0 && pending.is_none() {
                break;
            }
            if conn.pending_write() > 0 {
                conn.flush().await?;
            }
            enum Event {
                Frame(Option<Frame>),
                Room(tokio::sync::mpsc::OwnedPermit<ToWrite>),
                Written(Written),
                Beat,
            }
            let event = tokio::select! {
                f = conn.read_raw_frame(), if pending.is_none() && !in_flight.is_empty() => Event::Frame(f?),
                r = to_writer.clone().reserve_owned(), if pending.is_some() => {
                    Event::Room(r.map_err(|_| anyhow::anyhow!("the thread writing the scene's files stopped"))?)
                }
                w = written.recv(), if writing > 0 => match w {
                    Some(w) => Event::Written(w),
                    None => bail!("the thread writing the scene's files stopped"),
                },
                _ = beat.tick() => Event::Beat,
            };
            match event {
                Event::Beat => conn.write_frame(&WorkerMsg::Heartbeat)?,
                Event::Room(permit) => {
                    let chunk = pending.take().expect("room is only awaited for a pending chunk");
                    // Fault injection: exactly `n` chunks reach the disk, however many
                    // frames were already in flight when the n-th was handed over.
                    if self.exit_after_chunks.is_some_and(|n| handed >= n) {
                        conn.recycle(chunk.frame.into_buffer());
                    } else {
                        permit.send(chunk);
                        handed += 1;
                        writing += 1;
                    }
                }
                Event::Written(w) => {
                    writing -= 1;
                    let Written {
                        p,
                        chunk,
                        frame,
                        outcome,
                    } = w;
                    conn.recycle(frame.into_buffer());
                    let part = &self.partials[p];
                    match outcome.with_context(|| format!("writing {}", part.part.display()))? {
                        true => {
                            fetched += self.range_len(p, chunk);
                            self.written += 1;
                            if self.exit_after_chunks.is_some_and(|n| self.written >= n) {
                                bail!(
                                    "fault injection ({}): exiting after {} chunks written",
                                    crate::FAULT_ENV,
                                    self.written
                                );
                            }
                        }
                        false => {
                            // Not written: it no longer counts against a fault's limit.
                            handed = handed.saturating_sub(1);
                            self.failed(p, chunk)?;
                            refetched += 1;
                        }
                    }
                }
                Event::Frame(None) => {
                    bail!("the coordinator closed the connection while we fetched the scene's files")
                }
                Event::Frame(Some(mut frame)) => {
                    let c = match ChunkInFrame::find(&frame) {
                        Some(c) => c?,
                        None => match frame.decode::<CoordMsg>()? {
                            CoordMsg::Refused { reason } => bail!("the coordinator refused us: {reason}"),
                            other => {
                                return Err(ProtocolError::Unexpected {
                                    got: coord_msg_name(&other).into(),
                                    expected: "Chunk",
                                }
                                .into())
                            }
                        },
                    };
                    let Some(p) = in_flight.remove(&(c.file, c.chunk)) else {
                        bail!(
                            "the coordinator sent chunk {} of file {}, which we did not ask for",
                            c.chunk,
                            c.file
                        );
                    };
                    let n = self.received;
                    self.received += 1;
                    if self.corrupt_chunk == Some(n) {
                        if let Some(b) = frame.payload_mut()[c.bytes.clone()].first_mut() {
                            *b ^= 1;
                            warn!(
                                "fault injection: corrupting chunk {} of file {} on arrival",
                                c.chunk, c.file
                            );
                        }
                    }
                    pending = Some(ToWrite {
                        p,
                        chunk: c.chunk,
                        frame,
                        bytes: c.bytes,
                    });
                }
            }
        }
        Ok((fetched, refetched))
    }

    fn range_len(&self, p: usize, c: u32) -> u64 {
        let r = self.partials[p].entry.digest.chunk_range(c as usize);
        r.end - r.start
    }

    /// A chunk failed its hash: queue it again, or give up once it has failed
    /// [`FETCH_RETRIES`] times.
    fn failed(&mut self, p: usize, chunk: u32) -> Result<()> {
        let part = &self.partials[p];
        let failures = self.failures.entry((part.index as u32, chunk)).or_insert(0);
        *failures += 1;
        if *failures >= FETCH_RETRIES {
            bail!(
                "chunk {chunk} of {} failed its BLAKE3 check {} times in a row; the network corrupts data, or the coordinator's file changes under it",
                part.entry.name,
                failures
            );
        }
        warn!(file = %part.entry.name, chunk, "a chunk failed its BLAKE3 check on arrival; fetching it again");
        self.queue.push_back((p, chunk));
        Ok(())
    }

    /// Rename every complete partial file to its final name. No `fsync` first: a cached
    /// file is hashed in full before it is used (`holds`), so one cut short by a crash is
    /// fetched again, never trusted.
    fn finish(self) -> Result<Vec<(usize, PathBuf)>> {
        let mut out = Vec::new();
        for p in self.partials {
            drop(p.file);
            std::fs::rename(&p.part, &p.done).with_context(|| format!("renaming {}", p.part.display()))?;
            out.push((p.index, p.done));
        }
        Ok(out)
    }
}

/// The writer thread: check each chunk against its hash and write it where it belongs
/// (in [`WRITE_PIECE`]s), until the sender is dropped.
fn write_chunks(
    targets: &[(SceneFileEntry, Arc<File>)],
    slow: Option<Duration>,
    mut from_main: tokio::sync::mpsc::Receiver<ToWrite>,
    to_main: tokio::sync::mpsc::UnboundedSender<Written>,
) {
    while let Some(job) = from_main.blocking_recv() {
        let (entry, file) = &targets[job.p];
        let c = job.chunk as usize;
        let bytes = &job.frame.payload()[job.bytes.clone()];
        let outcome = if entry.digest.chunk_matches(c, bytes) {
            if let Some(d) = slow {
                std::thread::sleep(d);
            }
            let at = entry.digest.chunk_range(c).start;
            bytes
                .chunks(WRITE_PIECE)
                .enumerate()
                .try_for_each(|(i, piece)| write_all_at(file, piece, at + (i * WRITE_PIECE) as u64))
                .map(|()| true)
        } else {
            Ok(false)
        };
        let failed = outcome.is_err();
        let sent = to_main.send(Written {
            p: job.p,
            chunk: job.chunk,
            frame: job.frame,
            outcome,
        });
        if sent.is_err() || failed {
            return;
        }
    }
}

#[cfg(unix)]
fn write_all_at(file: &File, buf: &[u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::write_all_at(file, buf, offset)
}

#[cfg(not(unix))]
fn write_all_at(file: &File, buf: &[u8], offset: u64) -> std::io::Result<()> {
    use std::io::{Seek, SeekFrom, Write};
    let mut f = file.try_clone()?;
    f.seek(SeekFrom::Start(offset))?;
    f.write_all(buf)
}
