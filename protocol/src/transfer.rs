//! The scene's transfer: files by hash, in verified chunks.
//!
//! [`crate::JobInfo::files`] lists the scene file and each particle file with its
//! BLAKE3 hash and the hashes of its chunks (`kugel_shared::content`). A worker that
//! lacks a file asks for its chunks one `Fetch` at a time, keeping up to
//! [`FETCH_WINDOW`] requests in flight so the link stays busy; the coordinator answers
//! them in order, one at a time (so a worker costs it one chunk of memory), each with a
//! `Chunk`, which the worker checks against the chunk's hash before it
//! writes it. A chunk that fails the check (corrupted on the way) is asked for again, up
//! to [`FETCH_RETRIES`] times. Chunks are written in place into a partial file, so an
//! interrupted download resumes: the chunks already there are checked, not fetched.
//!
//! Before sending a chunk, the coordinator checks that the file's size and modification
//! time are those it had when the job started: a file changed on the coordinator's disk
//! is refused with its name. Whatever the coordinator sends, the worker's hash check
//! decides.

use serde::{Deserialize, Serialize};

use crate::message::Bytes;

/// Requests a worker keeps in flight.
pub const FETCH_WINDOW: usize = 8;
/// Times a worker asks for a chunk that keeps failing its hash before it gives up.
pub const FETCH_RETRIES: u32 = 3;

/// `WorkerMsg::Fetch`: chunk `chunk` of file `file` (an index into `JobInfo::files`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FetchChunk {
    pub file: u32,
    pub chunk: u32,
}

/// `CoordMsg::Chunk`: the bytes of one chunk.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChunkData {
    pub file: u32,
    pub chunk: u32,
    pub bytes: Bytes,
}
