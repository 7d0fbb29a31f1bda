//! Serving the scene's files in chunks (`Fetch` → `Chunk`, see `kugel_protocol::transfer`).
//!
//! The files are opened once when the job starts, and their size and modification time
//! noted; a file whose size or modification time differs when a chunk is asked for
//! (changed on disk since the job started) is refused with its name, rather than served
//! as the job's. The coordinator does not hash what it sends: every worker checks every
//! chunk against the job's hashes (which also catches a change that keeps the size and
//! the time), and a second BLAKE3 pass on the coordinator would halve its send rate.

use std::fs::File;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::SystemTime;

use anyhow::{Context, Result};
use kugel_protocol::{Bytes, ChunkData, CoordMsg, FetchChunk};
use kugel_shared::content::read_chunk;
use kugel_shared::scene_source::{SceneFileEntry, SceneFiles};
use tracing::error;

use super::Shared;

/// One of the scene's files, open for reading chunks.
pub(super) struct ServedFile {
    entry: SceneFileEntry,
    file: File,
    modified: Option<SystemTime>,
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
            })
        })
        .collect()
}

/// Chunk `chunk` of `f`, if the file is as it was when the job started; the error names
/// the file.
fn read_checked(f: &ServedFile, chunk: usize) -> Result<Vec<u8>, String> {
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
    let mut buf = Vec::new();
    read_chunk(&f.file, d.len, d.chunk_size, chunk, &mut buf)
        .map_err(|e| format!("cannot read {} (chunk {chunk}): {e}", f.entry.name))?;
    Ok(buf)
}

/// Answer a `Fetch`: the chunk (read on a blocking thread), or a refusal naming the
/// file if it changed. The session awaits this before it reads the worker's next
/// message, so a worker costs the coordinator at most one chunk in memory however many
/// requests it sends (TCP holds the rest). An index outside the job's files is the
/// caller's error.
pub(super) async fn fetch_chunk(shared: &Arc<Shared>, f: FetchChunk) -> Result<CoordMsg, String> {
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
    let shared = shared.clone();
    let read = tokio::task::spawn_blocking(move || {
        let file = &shared.files[f.file as usize];
        let r = read_checked(file, f.chunk as usize);
        if let Ok(bytes) = &r {
            shared.scene_bytes_sent.fetch_add(bytes.len() as u64, Ordering::Relaxed);
        }
        r
    })
    .await
    .map_err(|e| format!("reading a chunk: {e}"))?;
    Ok(match read {
        Ok(bytes) => CoordMsg::Chunk(ChunkData {
            file: f.file,
            chunk: f.chunk,
            bytes: Bytes(bytes),
        }),
        Err(reason) => {
            error!("{reason}");
            CoordMsg::Refused { reason }
        }
    })
}
