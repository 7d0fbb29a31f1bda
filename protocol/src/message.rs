//! The messages of the coordinator–worker protocol and the constants that identify it.
//!
//! To add a message, append a variant at the end of [`WorkerMsg`] or [`CoordMsg`]
//! (postcard numbers variants in order, so existing ones keep their encoding), add it to
//! [`worker_msg_name`] / [`coord_msg_name`], and bump [`PROTOCOL_VERSION`].

use std::fmt;

use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Tile;
use kugel_shared::settings::RenderSettings;
use serde::{Deserialize, Serialize};

/// The first bytes of every `Hello` and `Challenge`: "this is Kugel's protocol".
pub const MAGIC: [u8; 8] = *b"KUGEL\x00D\x01";
/// Bumped on any change to the messages below; peers of other versions are refused.
pub const PROTOCOL_VERSION: u32 = 1;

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
    /// Must stay variant 0 with `magic` and `version` first, in every protocol version, so
    /// that any version can recognise and refuse any other.
    Hello {
        magic: [u8; 8],
        version: u32,
        role: Role,
        /// A human-readable name for logs and `kugel status` (host name and process id).
        name: String,
        threads: u32,
        nonce: [u8; 32],
    },
    Auth {
        proof: [u8; 32],
    },
    /// The worker does not have the job's scene cached: send it.
    NeedScene,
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
}

/// A rendered tile: its canonical bytes (`TileImage::canonical_bytes`, which start with
/// the tile rectangle) and the worker's BLAKE3 hash of them. Sending the canonical bytes
/// themselves means the coordinator hashes exactly what arrived, and decodes nothing
/// field by field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileResult {
    pub job_id: JobId,
    /// The tile's index in `Tile::grid(width, height, tile_size)`.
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
    /// Size of the encoded scene ([`encode_scene`]) the coordinator would send.
    pub scene_bytes: u64,
    pub settings: RenderSettings,
    /// The tree the worker should build (changes speed, never pixels).
    pub bvh: BvhPreset,
    /// How often the worker must send a heartbeat while it holds leases.
    pub heartbeat_ms: u64,
}

/// One tile of a lease.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeasedTile {
    pub index: u32,
    pub tile: Tile,
}

/// Messages to a worker (or a status client).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum CoordMsg {
    /// Must stay variant 0, like `WorkerMsg::Hello`.
    Challenge {
        magic: [u8; 8],
        version: u32,
        nonce: [u8; 32],
        proof: [u8; 32],
    },
    Welcome(JobInfo),
    /// The validated scene, as [`encode_scene`] writes it.
    Scene {
        bytes: Bytes,
    },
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
}

/// Progress of a job, for `kugel status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    pub job_id: JobId,
    pub tiles_total: u32,
    /// Tiles verified and journalled.
    pub tiles_done: u32,
    pub tiles_leased: u32,
    /// Verified tiles per second since this coordinator started.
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
    /// Set when the worker's result lost a verification vote.
    pub excluded: bool,
}

/// The name of a message's variant, for "unexpected message" errors (never its contents).
pub fn worker_msg_name(m: &WorkerMsg) -> &'static str {
    match m {
        WorkerMsg::Hello { .. } => "Hello",
        WorkerMsg::Auth { .. } => "Auth",
        WorkerMsg::NeedScene => "NeedScene",
        WorkerMsg::Ready { .. } => "Ready",
        WorkerMsg::Request { .. } => "Request",
        WorkerMsg::Result(_) => "Result",
        WorkerMsg::Heartbeat => "Heartbeat",
        WorkerMsg::StatusQuery => "StatusQuery",
    }
}

/// See [`worker_msg_name`].
pub fn coord_msg_name(m: &CoordMsg) -> &'static str {
    match m {
        CoordMsg::Challenge { .. } => "Challenge",
        CoordMsg::Welcome(_) => "Welcome",
        CoordMsg::Scene { .. } => "Scene",
        CoordMsg::Lease { .. } => "Lease",
        CoordMsg::Wait { .. } => "Wait",
        CoordMsg::Rejected { .. } => "Rejected",
        CoordMsg::Done => "Done",
        CoordMsg::Refused { .. } => "Refused",
        CoordMsg::Status(_) => "Status",
    }
}
