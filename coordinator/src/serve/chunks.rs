//! Serving the scene's files in chunks (`Fetch` → `Chunk`, see `kugel_protocol::transfer`).
//!
//! The files are opened once when the job starts, and their size and modification time
//! noted; a file whose size or modification time differs when a chunk is asked for
//! (changed on disk since the job started) is refused with its name, rather than served
//! as the job's. The coordinator does not hash what it sends the first time: every worker
//! checks every chunk against the job's hashes (which also catches a change that keeps
//! the size and the time, or one made within the file system's timestamp tick), and a
//! second BLAKE3 pass on the coordinator would halve its send rate. A chunk a worker asks
//! for again (it failed that check) is hashed before it is sent: if the file no longer
//! matches the job, the worker is refused with the file's name instead of being sent the
//! same wrong bytes until it gives up.

use std::fs::File;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use anyhow::{Context, Result};
use kugel_protocol::{chunk_frame_head, Connection, CoordMsg, FetchChunk};
use kugel_shared::content::read_chunk;
use kugel_shared::scene_source::{SceneFileEntry, SceneFiles};
use tokio::net::TcpStream;
use tracing::error;

use super::Shared;

/// Read buffers kept per file for the next chunks (a reused buffer is not zeroed nor
/// faulted in again; one per worker fetching at once is enough).
const SPARE_BUFFERS: usize = 4;

/// One of the scene's files, open for reading chunks.
pub(super) struct ServedFile {
    entry: SceneFileEntry,
    file: File,
    modified: Option<SystemTime>,
    spares: Mutex<Vec<Vec<u8>>>,
}

impl ServedFile {
    fn buffer(&self) -> Vec<u8> {
        self.spares
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop()
            .unwrap_or_default()
    }

    fn give_back(&self, buf: Vec<u8>) {
        let mut spares = self.spares.lock().unwrap_or_else(|p| p.into_inner());
        if spares.len() < SPARE_BUFFERS && buf.capacity() <= self.entry.digest.chunk_size as usize {
            spares.push(buf);
        }
    }
}

/// Open every file of the scene (they were just scanned, so they should all be there).
pub(super) fn open_files(files: &SceneFiles) -> Result<Vec<ServedFile>> {
    files
        .files
        .iter()
        .map(|entry| {
            let file = File::open(&entry.path).with_context(|| format!("cannot open {} to serve it", entry.name))?;
            let meta = file.metadata().with_context(|| format!("cannot read {}", entry.name))?;
            if meta.len() != entry.digest.len {
                anyhow::bail!(
                    "{} is {} bytes long, it was {} when the scene was scanned; start the job again once it is written",
                    entry.name,
                    meta.len(),
                    entry.digest.len
                );
            }
            Ok(ServedFile {
                entry: entry.clone(),
                file,
                modified: meta.modified().ok(),
                spares: Mutex::new(Vec::new()),
            })
        })
        .collect()
}

/// Read chunk `chunk` of `f` into `buf`, if the file is as it was when the job started;
/// the error names the file. With `verify` the chunk is also checked against the job's
/// hash of it.
fn read_checked(f: &ServedFile, chunk: usize, verify: bool, buf: &mut Vec<u8>) -> Result<(), String> {
    let d = &f.entry.digest;
    let changed = || {
        format!(
            "{} changed since the job started (its size or modification time differs from when its BLAKE3 {} was taken); restore the file or start a new job",
            f.entry.name,
            d.hash().to_hex()
        )
    };
    let meta = f
        .file
        .metadata()
        .map_err(|e| format!("cannot read {}: {e}", f.entry.name))?;
    if meta.len() != d.len || meta.modified().ok() != f.modified {
        return Err(changed());
    }
    read_chunk(&f.file, d.len, d.chunk_size, chunk, buf)
        .map_err(|e| format!("cannot read {} (chunk {chunk}): {e}", f.entry.name))?;
    if verify && !d.chunk_matches(chunk, buf) {
        return Err(format!(
            "{} changed since the job started (its chunk {chunk} no longer matches the BLAKE3 taken when the job started, {}); restore the file or start a new job",
            f.entry.name,
            d.hash().to_hex()
        ));
    }
    Ok(())
}

/// Answer a `Fetch` into `conn`'s write buffer: the chunk (read on a blocking thread
/// into a reused buffer, encrypted from there), `Ok(Some(bytes))`; or, if the file
/// changed, a refusal naming it, `Ok(None)` (flush and close). The session awaits this
/// before it reads the worker's next message, so a worker costs the coordinator at most
/// one chunk in memory however many requests it sends (TCP holds the rest). An index
/// outside the job's files, `Err`, is the caller's to refuse. `again`: the worker asked for
/// this chunk before (its copy failed the hash), so it is hashed before it is sent.
pub(super) async fn send_chunk(
    shared: &Arc<Shared>,
    conn: &mut Connection<TcpStream>,
    f: FetchChunk,
    again: bool,
) -> Result<Option<u64>, String> {
    let file = shared
        .files
        .get(f.file as usize)
        .ok_or_else(|| format!("Fetch of file {}: the job has {} files", f.file, shared.files.len()))?;
    if f.chunk as usize >= file.entry.digest.chunk_count() {
        return Err(format!(
            "Fetch of chunk {} of {}: it has {} chunks",
            f.chunk,
            file.entry.name,
            file.entry.digest.chunk_count()
        ));
    }
    let mut buf = file.buffer();
    let read = {
        let shared = shared.clone();
        tokio::task::spawn_blocking(move || {
            let r = read_checked(&shared.files[f.file as usize], f.chunk as usize, again, &mut buf);
            (r, buf)
        })
        .await
        .map_err(|e| format!("reading a chunk: {e}"))?
    };
    match read {
        (Ok(()), buf) => {
            let n = buf.len() as u64;
            let written = conn
                .write_frame_parts(&chunk_frame_head(f.file, f.chunk, buf.len()), &buf)
                .map_err(|e| format!("sending chunk {} of {}: {e}", f.chunk, file.entry.name));
            file.give_back(buf);
            written?;
            shared.scene_bytes_sent.fetch_add(n, Ordering::Relaxed);
            Ok(Some(n))
        }
        (Err(reason), buf) => {
            file.give_back(buf);
            error!("{reason}");
            conn.write_frame(&CoordMsg::Refused { reason })
                .map_err(|e| format!("refusing a Fetch: {e}"))?;
            Ok(None)
        }
    }
}
