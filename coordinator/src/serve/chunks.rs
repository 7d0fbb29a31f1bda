//! Serving the scene's files in chunks (`Fetch` → `Chunk`, see `kugel_protocol::transfer`).
//!
//! The files are opened once when the job starts, and every chunk is checked against
//! its hash before it is sent: a file changed on disk since the scan is refused, with
//! its name, rather than served as the job's.

use std::fs::File;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use anyhow::{Context, Result};
use kugel_protocol::{Bytes, ChunkData, CoordMsg, FetchChunk};
use kugel_shared::content::read_chunk;
use kugel_shared::scene_source::{SceneFileEntry, SceneFiles};
use tokio::sync::mpsc;
use tracing::error;

use super::Shared;

/// One of the scene's files, open for reading chunks.
pub(super) struct ServedFile {
    entry: SceneFileEntry,
    file: File,
}

/// Open every file of the scene (they were just scanned, so they should all be there).
pub(super) fn open_files(files: &SceneFiles) -> Result<Vec<ServedFile>> {
    files
        .files
        .iter()
        .map(|entry| {
            let file = File::open(&entry.path).with_context(|| format!("cannot open {} to serve it", entry.name))?;
            Ok(ServedFile {
                entry: entry.clone(),
                file,
            })
        })
        .collect()
}

/// Chunk `chunk` of `f`, checked against the job's hash; the error names the file.
fn read_verified(f: &ServedFile, chunk: usize) -> Result<Vec<u8>, String> {
    let d = &f.entry.digest;
    let mut buf = Vec::new();
    read_chunk(&f.file, d.len, d.chunk_size, chunk, &mut buf)
        .map_err(|e| format!("cannot read {} (chunk {chunk}): {e}", f.entry.name))?;
    if !d.chunk_matches(chunk, &buf) {
        return Err(format!(
            "{} changed since the job started (chunk {chunk} no longer matches the scene's BLAKE3 {}); restore the file or start a new job",
            f.entry.name,
            d.hash().to_hex()
        ));
    }
    Ok(buf)
}

/// Answer a `Fetch` on a blocking thread: the chunk, or a refusal, goes to `tx` (the
/// session's outgoing queue). An index outside the job's files is the caller's error.
pub(super) fn serve_fetch(
    shared: &Arc<Shared>,
    f: FetchChunk,
    tx: &mpsc::UnboundedSender<CoordMsg>,
) -> Result<(), String> {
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
    let (shared, tx) = (shared.clone(), tx.clone());
    tokio::task::spawn_blocking(move || {
        let file = &shared.files[f.file as usize];
        let msg = match read_verified(file, f.chunk as usize) {
            Ok(bytes) => {
                shared.scene_bytes_sent.fetch_add(bytes.len() as u64, Ordering::Relaxed);
                CoordMsg::Chunk(ChunkData {
                    file: f.file,
                    chunk: f.chunk,
                    bytes: Bytes(bytes),
                })
            }
            Err(reason) => {
                error!("{reason}");
                CoordMsg::Refused { reason }
            }
        };
        let _ = tx.send(msg);
    });
    Ok(())
}
