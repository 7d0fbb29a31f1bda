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

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::frame::{Frame, ProtocolError};
use crate::message::Bytes;

/// Requests a worker keeps in flight.
pub const FETCH_WINDOW: usize = 12;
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

/// postcard's tag of `CoordMsg::Chunk` (its variant index, one varint byte): variants
/// are only ever appended (`crate::message`), and a test checks this against postcard.
const CHUNK_TAG: u8 = 7;

/// A `CoordMsg::Chunk` found in place in a received frame: which chunk, and where its
/// bytes lie in [`Frame::payload`]. The receiver checks and writes them from the
/// frame's buffer, so a chunk is not copied out of it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChunkInFrame {
    pub file: u32,
    pub chunk: u32,
    pub bytes: Range<usize>,
}

/// The bytes that precede a chunk's own in the encoding of
/// `CoordMsg::Chunk(ChunkData { file, chunk, bytes })` with `bytes.len() == len`: a sender
/// passes them and the chunk to `Connection::write_frame_parts`.
pub fn chunk_frame_head(file: u32, chunk: u32, len: usize) -> Vec<u8> {
    // postcard: the variant index, the two fields and the byte string's length, each a
    // varint (a test checks this against the encoding of the message).
    postcard::to_stdvec(&(CHUNK_TAG as u32, file, chunk, len as u64)).expect("integers always encode")
}

#[derive(Deserialize)]
struct ChunkView<'a> {
    file: u32,
    chunk: u32,
    bytes: &'a [u8],
}

impl ChunkInFrame {
    /// The chunk in `frame`, or `None` if the frame holds another message (decode it as
    /// a `CoordMsg`). A malformed chunk message is an error.
    pub fn find(frame: &Frame) -> Option<Result<ChunkInFrame, ProtocolError>> {
        let payload = frame.payload();
        if payload.first() != Some(&CHUNK_TAG) {
            return None;
        }
        Some(match postcard::take_from_bytes::<ChunkView>(&payload[1..]) {
            Err(e) => Err(ProtocolError::Decode(format!("a Chunk message: {e}"))),
            Ok((_, rest)) if !rest.is_empty() => Err(ProtocolError::Trailing(rest.len())),
            Ok((v, _)) => {
                let start = v.bytes.as_ptr() as usize - payload.as_ptr() as usize;
                Ok(ChunkInFrame {
                    file: v.file,
                    chunk: v.chunk,
                    bytes: start..start + v.bytes.len(),
                })
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::CoordMsg;

    #[test]
    fn a_chunk_is_found_in_place_and_other_messages_are_not_taken_for_one() {
        let bytes: Vec<u8> = (0..300_000u32).map(|i| (i * 7) as u8).collect();
        let msg = CoordMsg::Chunk(ChunkData {
            file: 3,
            chunk: 1000,
            bytes: Bytes(bytes.clone()),
        });
        let enc = postcard::to_stdvec(&msg).unwrap();
        assert_eq!(enc[0], CHUNK_TAG, "CoordMsg::Chunk's postcard tag changed");
        let frame = Frame::for_tests(&enc);
        let c = ChunkInFrame::find(&frame).unwrap().unwrap();
        assert_eq!((c.file, c.chunk), (3, 1000));
        assert_eq!(&frame.payload()[c.bytes.clone()], &bytes[..]);
        assert_eq!(frame.decode::<CoordMsg>().unwrap(), msg);
        for other in [CoordMsg::Done, CoordMsg::Wait { retry_ms: 7 }] {
            let f = Frame::for_tests(&postcard::to_stdvec(&other).unwrap());
            assert!(ChunkInFrame::find(&f).is_none());
        }
        // Cut short, or with bytes after its end: errors, not panics.
        assert!(ChunkInFrame::find(&Frame::for_tests(&enc[..enc.len() - 1]))
            .unwrap()
            .is_err());
        let mut long = enc.clone();
        long.push(0);
        assert!(matches!(
            ChunkInFrame::find(&Frame::for_tests(&long)),
            Some(Err(ProtocolError::Trailing(1)))
        ));
        assert!(ChunkInFrame::find(&Frame::for_tests(&[CHUNK_TAG])).unwrap().is_err());
        let mut parts = chunk_frame_head(3, 1000, bytes.len());
        parts.extend_from_slice(&bytes);
        assert_eq!(parts, enc, "head ‖ bytes is the message's encoding");
        for (file, chunk, len) in [(0, 0, 0), (u32::MAX, u32::MAX, 1 << 22), (200, 70_000, 127)] {
            let msg = CoordMsg::Chunk(ChunkData {
                file,
                chunk,
                bytes: Bytes(vec![9; len]),
            });
            let mut parts = chunk_frame_head(file, chunk, len);
            parts.extend(std::iter::repeat_n(9, len));
            assert_eq!(parts, postcard::to_stdvec(&msg).unwrap());
        }
    }
}
