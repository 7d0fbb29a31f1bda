//! The render journal: an append-only file of verified tiles, so that a coordinator that
//! dies (or a Slurm job that is requeued) resumes where it stopped.
//!
//! `DIR/journal.kgj` is a sequence of records, each framed as
//!
//! ```text
//! SYNC (8 bytes) ‖ u32 LE length ‖ postcard Record ‖ MAC (32 bytes)
//! MAC = BLAKE3-keyed(journal_key, u32 length ‖ payload)
//! ```
//!
//! where `journal_key` is derived from the shared token, so a writer without the token
//! (anyone else with access to a shared file system) cannot forge or alter a record.
//! The first record is the job's [`JobHeader`]. A tile counts as done only once its
//! record is written and the file is fsynced.
//!
//! Replay keeps every record whose MAC checks. After a bad record (a flipped byte, a
//! torn write, a forged record), it searches forward for the next `SYNC` and carries on
//! from there, so one damaged record costs that record only. If anything was damaged, a
//! copy of the file as found is kept (`journal.kgj.damaged-HASH`) before the journal is
//! used; the file is then never truncated except for a damaged tail after the last good
//! record (a torn final write), so good records are never destroyed. Replay is
//! idempotent: a tile recorded twice has the same pixels both times, and a `Revoke` (a
//! tile accepted on a host later excluded) reopens it.
//!
//! The journal does not copy the scene: its header names the scene file and its content
//! hash, and `kugel resume DIR` scans that file (and the particle files it names) again
//! and refuses to go on if the hash differs. A journal's size is the tiles' records:
//! about 20 bytes a pixel ([`journal_bytes`]).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use kugel_protocol::{hex, Bytes, JobId};

use crate::manifest::Provenance;
use kugel_shared::settings::RenderSettings;
use serde::{Deserialize, Serialize};

/// The journal file's name inside the journal directory.
pub const JOURNAL_FILE: &str = "journal.kgj";
/// Version of the record format (3: no stored scene, scene hash v2; 4: the header
/// lists an animation's frames, and a tile record's index is a work unit).
pub const JOURNAL_FORMAT: u32 = 4;
/// The marker that starts every record, for resynchronisation after a damaged one.
pub const SYNC: [u8; 8] = *b"\xffKGJrec\x02";
/// No record is larger than this (a tile of 2^26 pixels); a larger length is damage.
pub const MAX_RECORD: usize = 16 + 20 * (1 << 26) + 4096;

/// An upper bound of the bytes a journal of these tiles needs on disk: every tile once,
/// a fraction `verify_fraction` of them twice (a revoked and re-rendered tile), each
/// record with its framing (`SYNC`, length, postcard, MAC), plus the header.
pub fn journal_bytes(tiles: &[kugel_shared::image::Tile], verify_fraction: f64) -> u64 {
    let per_tile = |t: &kugel_shared::image::Tile| 8 + 4 + 1 + 5 + 32 + 5 + 16 + 20 * t.pixel_count() as u64 + 32;
    let once: u64 = tiles.iter().map(per_tile).sum();
    once + (once as f64 * verify_fraction.clamp(0.0, 1.0)).ceil() as u64 + 64 * 1024
}

/// Everything that identifies a job: a journal is only resumed by the same job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobHeader {
    pub format: u32,
    pub job_id: JobId,
    pub scene_hash: [u8; 32],
    pub settings: RenderSettings,
    pub width: u32,
    pub height: u32,
    pub tile_size: u32,
    pub verify_fraction: f64,
    /// Fraction of tiles the coordinator renders itself to check them.
    pub verify_local: f64,
    pub verify_seed: u64,
    pub renderer_version: String,
    /// Where the image goes (for `kugel resume DIR`).
    pub output: PathBuf,
    /// The scene file the job was started from, for the manifest and `kugel verify`.
    pub scene_path: Option<PathBuf>,
    /// An animation's frame numbers, in render order (`kugel serve --frames`); empty
    /// for a still. Record indices are then work units, `k * tiles + tile` for
    /// `frames[k]`, and `scene_hash` is the animation's hash over every frame's scene.
    pub frames: Vec<u64>,
}

/// A frame list as a person reads it: `0..99 (100 frames)`, `0, 5, 10`, or `still`.
pub fn frames_summary(frames: &[u64]) -> String {
    match frames {
        [] => "still (no --frames)".into(),
        [f] => format!("frame {f}"),
        [a, b] if a + 1 != *b => format!("frames {a}, {b}"),
        [first, .., last] => {
            let step = frames[1] - frames[0];
            let even = frames.windows(2).all(|w| w[1] == w[0] + step);
            if even && step == 1 {
                format!("{first}..{last} ({} frames)", frames.len())
            } else if even {
                format!("{first}..{last}:{step} ({} frames)", frames.len())
            } else {
                format!("{} frames from {first} to {last}", frames.len())
            }
        }
    }
}

impl JobHeader {
    /// The first field in which `self` (the journal's) and `want` (this run's) differ in
    /// a way that changes pixels or the tiling, as (field, journal's value, this run's).
    pub fn mismatch(&self, want: &JobHeader) -> Option<(&'static str, String, String)> {
        let d = |f: &'static str, a: String, b: String| (a != b).then_some((f, a, b));
        d("format", self.format.to_string(), want.format.to_string())
            .or_else(|| d("frames", frames_summary(&self.frames), frames_summary(&want.frames)))
            .or_else(|| d("scene hash", hex(&self.scene_hash), hex(&want.scene_hash)))
            .or_else(|| {
                d(
                    "render settings",
                    format!("{:?}", self.settings),
                    format!("{:?}", want.settings),
                )
            })
            .or_else(|| {
                d(
                    "image size",
                    format!("{}x{}", self.width, self.height),
                    format!("{}x{}", want.width, want.height),
                )
            })
            .or_else(|| d("tile size", self.tile_size.to_string(), want.tile_size.to_string()))
            .or_else(|| {
                d(
                    "renderer version",
                    self.renderer_version.clone(),
                    want.renderer_version.clone(),
                )
            })
    }
}

/// One journal record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Record {
    Header(JobHeader),
    /// A verified tile: its index in the grid, its hash, its canonical bytes and who
    /// made and checked it.
    Tile {
        index: u32,
        hash: [u8; 32],
        canonical: Bytes,
        provenance: Provenance,
    },
    /// The tile's earlier record is void (decided by a worker later excluded as faulty).
    Revoke {
        index: u32,
    },
}

/// What is wrong with a journal, and what to do about it.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("journal {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("journal {path} belongs to another job: its {field} is {theirs}, this render's is {ours}. Resume with the same scene and settings, or use a new --journal directory (or delete this one) to start afresh")]
    Mismatch {
        path: PathBuf,
        field: &'static str,
        theirs: String,
        ours: String,
    },
    #[error("journal {path} has no valid header record (not a Kugel journal, from an incompatible version, or written with another token); use the job's token or a new --journal directory")]
    NoHeader { path: PathBuf },
    #[error("{path}: {message}")]
    Decode { path: PathBuf, message: String },
}

/// A journal's record key (from the shared token: `AuthKey::journal_key`).
pub type JournalKey = [u8; 32];

/// A journal open for appending.
pub struct Journal {
    file: File,
    path: PathBuf,
    key: JournalKey,
    buf: Vec<u8>,
}

/// What replay found.
pub struct Replay {
    pub header: JobHeader,
    /// The latest valid record of each tile not revoked since: hash, canonical bytes,
    /// provenance.
    pub tiles: BTreeMap<u32, ([u8; 32], Bytes, Provenance)>,
    /// Bytes skipped because they were not valid records (anywhere in the file).
    pub discarded_bytes: u64,
    /// Damaged stretches, as (offset, length).
    pub damaged: Vec<(u64, u64)>,
    /// Bytes after the last valid record that are not a record (a torn final write).
    pub bad_tail: u64,
    /// Where a copy of the damaged file was kept.
    pub damaged_copy: Option<PathBuf>,
    /// True if the journal was created by this call.
    pub created: bool,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_owned(),
        source,
    }
}

fn mac(key: &JournalKey, len: &[u8], payload: &[u8]) -> blake3::Hash {
    let mut h = blake3::Hasher::new_keyed(key);
    h.update(len).update(payload);
    h.finalize()
}

/// Append one record's frame to `out` (public for tests that forge journals).
pub fn encode_record(key: &JournalKey, record: &Record, out: &mut Vec<u8>) {
    let at = out.len();
    out.extend_from_slice(&SYNC);
    out.extend_from_slice(&[0; 4]);
    let mut v = postcard::to_extend(record, std::mem::take(out)).expect("postcard encodes journal records into a Vec");
    let len = (v.len() - at - 12) as u32;
    v[at + 8..at + 12].copy_from_slice(&len.to_le_bytes());
    let m = mac(key, &v[at + 8..at + 12], &v[at + 12..]);
    v.extend_from_slice(m.as_bytes());
    *out = v;
}

/// The record at `at`, and where the next one starts; `None` if there is no valid
/// record there. Every size is checked before it is used.
fn record_at(key: &JournalKey, bytes: &[u8], at: usize) -> Option<(Record, usize)> {
    let head = bytes.get(at..at.checked_add(12)?)?;
    if head[..8] != SYNC {
        return None;
    }
    let len = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes")) as usize;
    if len > MAX_RECORD {
        return None;
    }
    let body = at + 12;
    let end = body.checked_add(len)?.checked_add(32)?;
    let payload = bytes.get(body..body + len)?;
    let tag = bytes.get(body + len..end)?;
    // blake3::Hash compares in constant time.
    if mac(key, &head[8..12], payload) != blake3::Hash::from(<[u8; 32]>::try_from(tag).ok()?) {
        return None;
    }
    let record = postcard::from_bytes::<Record>(payload).ok()?;
    Some((record, end))
}

/// Every valid record in `bytes`, resynchronising after damage; and the damaged
/// stretches as (offset, length).
fn parse_records(key: &JournalKey, bytes: &[u8]) -> (Vec<Record>, Vec<(u64, u64)>) {
    let mut records = Vec::new();
    let mut damaged = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        if let Some((r, next)) = record_at(key, bytes, at) {
            records.push(r);
            at = next;
            continue;
        }
        // Search for the next marker that starts a valid record.
        let start = at;
        let mut probe = at + 1;
        let resumed = loop {
            match bytes.get(probe..).and_then(|rest| find(rest, &SYNC)) {
                None => break None,
                Some(off) => {
                    let cand = probe + off;
                    if record_at(key, bytes, cand).is_some() {
                        break Some(cand);
                    }
                    probe = cand + 1;
                }
            }
        };
        let end = resumed.unwrap_or(bytes.len());
        damaged.push((start as u64, (end - start) as u64));
        at = end;
    }
    (records, damaged)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

impl Journal {
    /// Open the journal in `dir` for the job `want`, creating it if there is none, or
    /// replaying it if there is. A journal of another job is refused. On resume, the
    /// journal's job id is kept; `want.job_id` is ignored.
    pub fn open(dir: &Path, key: &JournalKey, want: &JobHeader) -> Result<(Journal, Replay), JournalError> {
        let path = dir.join(JOURNAL_FILE);
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        if !path.exists() {
            let file = OpenOptions::new()
                .create_new(true)
                .append(true)
                .open(&path)
                .map_err(io_err(&path))?;
            let mut j = Journal {
                file,
                path: path.clone(),
                key: *key,
                buf: Vec::new(),
            };
            j.append(&[Record::Header(want.clone())]).map_err(io_err(&path))?;
            // Make the new file's directory entry durable too.
            File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))?;
            let replay = Replay {
                header: want.clone(),
                tiles: BTreeMap::new(),
                discarded_bytes: 0,
                damaged: Vec::new(),
                bad_tail: 0,
                damaged_copy: None,
                created: true,
            };
            return Ok((j, replay));
        }
        let mut replay = Journal::replay(&path, key)?;
        if let Some((field, theirs, ours)) = replay.header.mismatch(want) {
            return Err(JournalError::Mismatch {
                path,
                field,
                theirs,
                ours,
            });
        }
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(&path)
            .map_err(io_err(&path))?;
        let len = file.metadata().map_err(io_err(&path))?.len();
        if replay.discarded_bytes > 0 {
            // Keep the file as found before changing anything.
            let mut bytes = Vec::new();
            file.read_to_end(&mut bytes).map_err(io_err(&path))?;
            let copy = dir.join(format!(
                "{JOURNAL_FILE}.damaged-{}",
                &blake3::hash(&bytes).to_hex()[..16]
            ));
            if !copy.exists() {
                kugel_shared::image::write_bytes_atomically(&copy, &bytes).map_err(|e| JournalError::Decode {
                    path: copy.clone(),
                    message: format!("cannot keep a copy of the damaged journal: {e}"),
                })?;
            }
            replay.damaged_copy = Some(copy);
        }
        if replay.bad_tail > 0 {
            // Only bytes after the last good record: no valid record is lost.
            let keep = len.checked_sub(replay.bad_tail).expect("the tail lies inside the file");
            file.set_len(keep).map_err(io_err(&path))?;
            file.sync_all().map_err(io_err(&path))?;
        }
        file.seek(SeekFrom::End(0)).map_err(io_err(&path))?;
        Ok((
            Journal {
                file,
                path,
                key: *key,
                buf: Vec::new(),
            },
            replay,
        ))
    }

    /// Read a journal without opening it for writing.
    pub fn replay(path: &Path, key: &JournalKey) -> Result<Replay, JournalError> {
        let mut bytes = Vec::new();
        File::open(path)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .map_err(io_err(path))?;
        let (records, damaged) = parse_records(key, &bytes);
        let bad_tail = damaged
            .last()
            .filter(|(at, len)| at + len == bytes.len() as u64)
            .map_or(0, |d| d.1);
        let mut it = records.into_iter();
        let Some(Record::Header(header)) = it.next() else {
            return Err(JournalError::NoHeader { path: path.to_owned() });
        };
        let mut tiles = BTreeMap::new();
        for r in it {
            match r {
                Record::Tile {
                    index,
                    hash,
                    canonical,
                    provenance,
                } => {
                    tiles.insert(index, (hash, canonical, provenance));
                }
                Record::Revoke { index } => {
                    tiles.remove(&index);
                }
                Record::Header(_) => {}
            }
        }
        Ok(Replay {
            header,
            tiles,
            discarded_bytes: damaged.iter().map(|d| d.1).sum(),
            damaged,
            bad_tail,
            damaged_copy: None,
            created: false,
        })
    }

    /// The header of the journal in `dir`, for `kugel resume DIR`.
    pub fn load_job(dir: &Path, key: &JournalKey) -> Result<JobHeader, JournalError> {
        Ok(Journal::replay(&dir.join(JOURNAL_FILE), key)?.header)
    }

    /// Append records and fsync: when this returns `Ok`, they survive a crash.
    pub fn append(&mut self, records: &[Record]) -> std::io::Result<()> {
        self.buf.clear();
        for r in records {
            encode_record(&self.key, r, &mut self.buf);
        }
        self.file.write_all(&self.buf)?;
        self.file.sync_data()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests;
