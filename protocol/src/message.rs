//! The messages of the coordinator–worker protocol and the constants that identify it.
//!
//! To add a message, append a variant at the end of [`WorkerMsg`] or [`CoordMsg`]
//! (postcard numbers variants in order, so existing ones keep their encoding), add it to
//! [`worker_msg_name`] / [`coord_msg_name`], and bump [`PROTOCOL_VERSION`].

use std::fmt;

use kugel_shared::animation::FrameScene;
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Tile;
use kugel_shared::scene_source::SceneFiles;
use kugel_shared::settings::RenderSettings;
use serde::{Deserialize, Serialize};

use crate::transfer::{ChunkData, FetchChunk};

/// The first bytes of every `Hello` and `Challenge`: "this is Kugel's protocol".
/// The first bytes of every connection (the preamble): "this is Kugel's protocol".
pub const MAGIC: [u8; 8] = *b"KUGEL\x00D\x01";
/// Bumped on any change to the messages below; peers of other versions are refused.
pub const PROTOCOL_VERSION: u32 = 3;

/// A render job's identity: random per `kugel serve` run, kept across a resume.
pub type JobId = [u8; 16];

/// What a connecting peer wants to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    /// Lease and render tiles.
    Worker,
    /// Ask for a progress report (`kugel status`), then leave.
    Status,
}

/// Messages to the coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum WorkerMsg {
    /// The first message after the handshake: who the peer is.
    Hello {
        role: Role,
        /// A human-readable name for logs and `kugel status` (host name and process id);
        /// the coordinator escapes it before it shows it anywhere.
        name: String,
        threads: u32,
    },
    /// The worker has loaded the scene whose `Scene::content_hash` is `scene_hash`.
    Ready {
        scene_hash: [u8; 32],
    },
    /// Lease up to `max` more tiles.
    Request {
        max: u32,
    },
    Result(TileResult),
    /// "Still alive and working": renews this worker's leases.
    Heartbeat,
    /// A status client's question (role `Status` only).
    StatusQuery,
    /// Before `Ready`: send chunk `chunk` of file `file` of [`JobInfo::files`]
    /// (see [`crate::transfer`]).
    Fetch(FetchChunk),
}

/// A rendered tile: its canonical bytes (`TileImage::canonical_bytes`, which start with
/// the tile rectangle) and the worker's BLAKE3 hash of them. Sending the canonical bytes
/// themselves means the coordinator hashes exactly what arrived, and decodes nothing
/// field by field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileResult {
    pub job_id: JobId,
    /// The work unit, as in [`LeasedTile::index`].
    pub index: u32,
    /// BLAKE3 of `canonical`, as computed by the worker.
    pub hash: [u8; 32],
    pub canonical: Bytes,
}

/// A byte string that serializes as one (postcard: a length, then the raw bytes), not
/// as a sequence of numbers: large payloads then cost a copy, not a loop over bytes.
#[derive(Clone, Default, PartialEq, Eq)]
pub struct Bytes(pub Vec<u8>);

impl fmt::Debug for Bytes {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Bytes({} bytes)", self.0.len())
    }
}

impl Serialize for Bytes {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(&self.0)
    }
}

impl<'de> Deserialize<'de> for Bytes {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Bytes, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Bytes;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a byte string")
            }
            fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<Bytes, E> {
                Ok(Bytes(v.to_vec()))
            }
            fn visit_byte_buf<E: serde::de::Error>(self, v: Vec<u8>) -> Result<Bytes, E> {
                Ok(Bytes(v))
            }
        }
        d.deserialize_byte_buf(V)
    }
}

/// What a worker needs to know about the job before it loads the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobInfo {
    pub job_id: JobId,
    /// `Scene::content_hash` of the job's scene.
    pub scene_hash: [u8; 32],
    /// The scene as files: the scene file and each particle file, by BLAKE3 hash with
    /// their chunks' hashes. The worker loads them from its cache, from the paths listed
    /// (a shared file system) or fetches them chunk by chunk ([`crate::transfer`]).
    pub files: SceneFiles,
    pub settings: RenderSettings,
    /// The tree the worker should build (changes speed, never pixels).
    pub bvh: BvhPreset,
    /// How often the worker must send a heartbeat while it holds leases.
    pub heartbeat_ms: u64,
    /// An animation's frames (`kugel serve --frames`), in render order; empty for a
    /// still. Each frame's scene is made of [`JobInfo::files`]; the worker loads a
    /// frame when it is first leased one of its tiles, and keeps it while it holds
    /// leases on it. `scene_hash` is then the animation's hash
    /// (`kugel_shared::animation::animation_hash`).
    pub frames: Vec<FrameScene>,
}

/// One tile of a lease: a work unit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeasedTile {
    /// The work unit: `frame * tiles_per_frame + tile` with `tile` the tile's index in
    /// `Tile::grid(width, height, tile_size)` (for a still, `frame` is 0).
    pub index: u32,
    pub tile: Tile,
    /// The frame's position in [`JobInfo::frames`] (0 for a still).
    pub frame: u32,
}

/// Messages to a worker (or a status client).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum CoordMsg {
    Welcome(JobInfo),
    Lease {
        job_id: JobId,
        tiles: Vec<LeasedTile>,
    },
    /// Nothing to lease right now (everything is leased or being verified): ask again later.
    Wait {
        retry_ms: u32,
    },
    /// A result was not accepted; the connection stays open.
    Rejected {
        index: u32,
        reason: String,
    },
    /// The job is complete: disconnect.
    Done,
    /// The coordinator will not work with this peer, and why; it closes the connection.
    Refused {
        reason: String,
    },
    Status(StatusReport),
    /// A chunk a worker asked for with `Fetch`.
    Chunk(ChunkData),
}

/// Progress of a job, for `kugel status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    pub job_id: JobId,
    pub tiles_total: u32,
    /// Tiles verified and journalled.
    pub tiles_done: u32,
    pub tiles_leased: u32,
    /// Tiles committed per second in this run, since its first committed tile.
    pub tiles_per_second: f64,
    /// Seconds until all tiles are done at the current rate (`None` before the first tile).
    pub eta_seconds: Option<f64>,
    pub workers: Vec<WorkerStatus>,
}

/// One connected or formerly connected worker, for `kugel status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorkerStatus {
    pub id: u64,
    pub name: String,
    pub address: String,
    pub threads: u32,
    pub connected: bool,
    pub tiles_submitted: u64,
    /// Bytes of the scene's files this worker fetched from the coordinator (0 for one
    /// that found them in its cache or on a shared file system).
    pub scene_bytes_fetched: u64,
    /// Set when the worker's result lost a verification vote.
    pub excluded: bool,
}

/// The name of a message's variant, for "unexpected message" errors (never its contents).
pub fn worker_msg_name(m: &WorkerMsg) -> &'static str {
    match m {
        WorkerMsg::Hello { .. } => "Hello",
        WorkerMsg::Ready { .. } => "Ready",
        WorkerMsg::Request { .. } => "Request",
        WorkerMsg::Result(_) => "Result",
        WorkerMsg::Heartbeat => "Heartbeat",
        WorkerMsg::StatusQuery => "StatusQuery",
        WorkerMsg::Fetch(_) => "Fetch",
    }
}

/// See [`worker_msg_name`].
pub fn coord_msg_name(m: &CoordMsg) -> &'static str {
    match m {
        CoordMsg::Welcome(_) => "Welcome",
        CoordMsg::Lease { .. } => "Lease",
        CoordMsg::Wait { .. } => "Wait",
        CoordMsg::Rejected { .. } => "Rejected",
        CoordMsg::Done => "Done",
        CoordMsg::Refused { .. } => "Refused",
        CoordMsg::Status(_) => "Status",
        CoordMsg::Chunk(_) => "Chunk",
    }
}
