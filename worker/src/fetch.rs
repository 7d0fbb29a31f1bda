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
use std::time::Duration;

use anyhow::{bail, Context, Result};
use kugel_protocol::transfer::{FETCH_RETRIES, FETCH_WINDOW};
use kugel_protocol::{coord_msg_name, hex, ChunkData, Connection, CoordMsg, FetchChunk, ProtocolError, WorkerMsg};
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
        let mut download = Download::new(files, &missing, &dir, opts.corrupt_chunk)?;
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
    file: File,
    part: PathBuf,
    done: PathBuf,
}

/// The downloads of one job: the chunks still wanted, in order.
struct Download {
    partials: Vec<Partial>,
    /// (partial index, chunk) still to request.
    queue: VecDeque<(usize, u32)>,
    /// Failures per (file, chunk).
    failures: BTreeMap<(u32, u32), u32>,
    corrupt_chunk: Option<u64>,
    received: u64,
}

impl Download {
    fn new(files: &SceneFiles, missing: &[usize], dir: &Path, corrupt_chunk: Option<u64>) -> Result<Download> {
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
            file.set_len(entry.digest.len)?;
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
                file,
                part,
                done,
            });
        }
        Ok(Download {
            partials,
            queue,
            failures: BTreeMap::new(),
            corrupt_chunk,
            received: 0,
        })
    }

    /// Fetch every queued chunk, `FETCH_WINDOW` in flight; returns (bytes fetched, chunks
    /// fetched again after failing their hash).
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
        let mut in_flight: BTreeMap<(u32, u32), usize> = BTreeMap::new();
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
            if in_flight.is_empty() {
                break;
            }
            conn.flush().await?;
            let msg = tokio::select! {
                m = conn.read_frame::<CoordMsg>() => m?,
                _ = beat.tick() => {
                    conn.write_frame(&WorkerMsg::Heartbeat)?;
                    continue;
                }
            };
            let chunk = match msg {
                Some(CoordMsg::Chunk(c)) => c,
                Some(CoordMsg::Refused { reason }) => bail!("the coordinator refused us: {reason}"),
                Some(other) => {
                    return Err(ProtocolError::Unexpected {
                        got: coord_msg_name(&other).into(),
                        expected: "Chunk",
                    }
                    .into())
                }
                None => bail!("the coordinator closed the connection while we fetched the scene's files"),
            };
            let Some(p) = in_flight.remove(&(chunk.file, chunk.chunk)) else {
                bail!(
                    "the coordinator sent chunk {} of file {}, which we did not ask for",
                    chunk.chunk,
                    chunk.file
                );
            };
            let len = self.range_len(p, chunk.chunk);
            if self.accept(p, chunk)? {
                fetched += len;
            } else {
                refetched += 1;
            }
        }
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

    fn range_len(&self, p: usize, c: u32) -> u64 {
        let r = self.partials[p].entry.digest.chunk_range(c as usize);
        r.end - r.start
    }

    /// Check and write one chunk; `false` (and the chunk queued again) if it fails its
    /// hash, an error once it has failed [`FETCH_RETRIES`] times.
    fn accept(&mut self, p: usize, mut chunk: ChunkData) -> Result<bool> {
        let n = self.received;
        self.received += 1;
        if self.corrupt_chunk == Some(n) {
            if let Some(b) = chunk.bytes.0.first_mut() {
                *b ^= 1;
                warn!(
                    "fault injection: corrupting chunk {} of file {} on arrival",
                    chunk.chunk, chunk.file
                );
            }
        }
        let part = &self.partials[p];
        let c = chunk.chunk as usize;
        if !part.entry.digest.chunk_matches(c, &chunk.bytes.0) {
            let failures = self.failures.entry((chunk.file, chunk.chunk)).or_insert(0);
            *failures += 1;
            if *failures >= FETCH_RETRIES {
                bail!(
                    "chunk {c} of {} failed its BLAKE3 check {} times in a row; the network corrupts data, or the coordinator's file changes under it",
                    part.entry.name,
                    failures
                );
            }
            warn!(file = %part.entry.name, chunk = c, "a chunk failed its BLAKE3 check on arrival; fetching it again");
            self.queue.push_back((p, chunk.chunk));
            return Ok(false);
        }
        let at = part.entry.digest.chunk_range(c).start;
        write_all_at(&part.file, &chunk.bytes.0, at).with_context(|| format!("writing {}", part.part.display()))?;
        Ok(true)
    }

    /// Rename every complete partial file to its final name.
    fn finish(self) -> Result<Vec<(usize, PathBuf)>> {
        let mut out = Vec::new();
        for p in self.partials {
            p.file
                .sync_all()
                .with_context(|| format!("writing {}", p.part.display()))?;
            drop(p.file);
            std::fs::rename(&p.part, &p.done).with_context(|| format!("renaming {}", p.part.display()))?;
            out.push((p.index, p.done));
        }
        Ok(out)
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
