//! The render journal: an append-only file of verified tiles, so that a coordinator that
//! dies (or a Slurm job that is requeued) resumes where it stopped.
//!
//! `DIR/journal.kgj` is a sequence of records, each `u32` length (little-endian), a
//! postcard [`Record`], and BLAKE3 of that payload. The first record is the job's
//! [`JobHeader`]. A tile counts as done only once its record is written and the file is
//! fsynced. Replay reads records until the first that is incomplete or fails its hash (a
//! torn write at the moment of a crash), discards the rest and truncates the file there,
//! so appending carries on from a clean end. Replay is idempotent: a tile recorded twice
//! has the same pixels both times, and a `Revoke` (a tile decided by a worker later found
//! faulty) reopens it.
//!
//! `DIR/scene.postcard` holds the job's scene (`protocol::encode_scene`), so that `kugel resume DIR` needs nothing
//! but the directory.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use kugel_protocol::{hex, Bytes, JobId};
use kugel_shared::settings::RenderSettings;
use kugel_shared::Scene;
use serde::{Deserialize, Serialize};

/// The journal file's name inside the journal directory.
pub const JOURNAL_FILE: &str = "journal.kgj";
/// The job's scene (postcard) inside the journal directory.
pub const SCENE_FILE: &str = "scene.postcard";
/// Version of the record format.
pub const JOURNAL_FORMAT: u32 = 1;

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
    pub verify_seed: u64,
    pub renderer_version: String,
    /// Where the image goes (for `kugel resume DIR`).
    pub output: PathBuf,
    /// The scene file the job was started from, for the manifest and `kugel verify`.
    pub scene_path: Option<PathBuf>,
}

impl JobHeader {
    /// The first field in which `self` (the journal's) and `want` (this run's) differ in
    /// a way that changes pixels or the tiling, as (field, journal's value, this run's).
    pub fn mismatch(&self, want: &JobHeader) -> Option<(&'static str, String, String)> {
        let d = |f: &'static str, a: String, b: String| (a != b).then_some((f, a, b));
        d("format", self.format.to_string(), want.format.to_string())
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
    /// A verified tile: its index in the grid, its hash and its canonical bytes.
    Tile {
        index: u32,
        hash: [u8; 32],
        canonical: Bytes,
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
    #[error("journal {path} has no valid header record (not a Kugel journal, or from an incompatible version); use a new --journal directory")]
    NoHeader { path: PathBuf },
    #[error("{path}: the stored scene does not match the journal's scene hash; the journal directory is damaged")]
    SceneMismatch { path: PathBuf },
    #[error("{path}: {message}")]
    Decode { path: PathBuf, message: String },
}

/// A journal open for appending.
pub struct Journal {
    file: File,
    path: PathBuf,
    buf: Vec<u8>,
}

/// What replay found.
pub struct Replay {
    pub header: JobHeader,
    /// The latest valid record of each tile not revoked since: hash, canonical bytes.
    pub tiles: BTreeMap<u32, ([u8; 32], Bytes)>,
    /// Bytes discarded at the end (a torn last record).
    pub discarded_bytes: u64,
    /// True if the journal was created by this call.
    pub created: bool,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Append one record's frame to `out`.
fn encode_record(record: &Record, out: &mut Vec<u8>) {
    let at = out.len();
    out.extend_from_slice(&[0; 4]);
    let mut v = postcard::to_extend(record, std::mem::take(out)).expect("postcard encodes journal records into a Vec");
    let len = (v.len() - at - 4) as u32;
    v[at..at + 4].copy_from_slice(&len.to_le_bytes());
    let hash = blake3::hash(&v[at + 4..]);
    v.extend_from_slice(hash.as_bytes());
    *out = v;
}

/// Parse records from `bytes`; returns them and the length of the valid prefix.
fn parse_records(bytes: &[u8]) -> (Vec<Record>, usize) {
    let mut records = Vec::new();
    let mut at = 0;
    while bytes.len() - at >= 4 {
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes")) as usize;
        let end = at + 4 + len + 32;
        if end > bytes.len() {
            break;
        }
        let payload = &bytes[at + 4..at + 4 + len];
        if blake3::hash(payload).as_bytes() != &bytes[at + 4 + len..end] {
            break;
        }
        match postcard::from_bytes::<Record>(payload) {
            Ok(r) => records.push(r),
            Err(_) => break,
        }
        at = end;
    }
    (records, at)
}

impl Journal {
    /// Open the journal in `dir` for the job `want`, creating it (and storing `scene`)
    /// if there is none, or replaying it if there is. A journal of another job is refused.
    /// On resume, the journal's job id is kept; `want.job_id` is ignored.
    pub fn open(dir: &Path, want: &JobHeader, scene: &Scene) -> Result<(Journal, Replay), JournalError> {
        let path = dir.join(JOURNAL_FILE);
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        if !path.exists() {
            let scene_path = dir.join(SCENE_FILE);
            let bytes = kugel_protocol::encode_scene(scene);
            kugel_shared::image::write_bytes_atomically(&scene_path, &bytes).map_err(|e| JournalError::Decode {
                path: scene_path.clone(),
                message: e.to_string(),
            })?;
            let file = OpenOptions::new()
                .create_new(true)
                .append(true)
                .open(&path)
                .map_err(io_err(&path))?;
            let mut j = Journal {
                file,
                path: path.clone(),
                buf: Vec::new(),
            };
            j.append(&[Record::Header(want.clone())]).map_err(io_err(&path))?;
            // Make the new file's directory entry durable too.
            File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))?;
            let replay = Replay {
                header: want.clone(),
                tiles: BTreeMap::new(),
                discarded_bytes: 0,
                created: true,
            };
            return Ok((j, replay));
        }
        let replay = Journal::replay(&path)?;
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
            file.set_len(len - replay.discarded_bytes).map_err(io_err(&path))?;
            file.sync_all().map_err(io_err(&path))?;
        }
        file.seek(SeekFrom::End(0)).map_err(io_err(&path))?;
        Ok((
            Journal {
                file,
                path,
                buf: Vec::new(),
            },
            replay,
        ))
    }

    /// Read a journal without opening it for writing.
    pub fn replay(path: &Path) -> Result<Replay, JournalError> {
        let mut bytes = Vec::new();
        File::open(path)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .map_err(io_err(path))?;
        let (records, valid) = parse_records(&bytes);
        let mut it = records.into_iter();
        let Some(Record::Header(header)) = it.next() else {
            return Err(JournalError::NoHeader { path: path.to_owned() });
        };
        let mut tiles = BTreeMap::new();
        for r in it {
            match r {
                Record::Tile { index, hash, canonical } => {
                    tiles.insert(index, (hash, canonical));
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
            discarded_bytes: (bytes.len() - valid) as u64,
            created: false,
        })
    }

    /// The header of the journal in `dir` and its stored scene (checked against the
    /// header's scene hash), for `kugel resume DIR`.
    pub fn load_job(dir: &Path) -> Result<(JobHeader, Scene), JournalError> {
        let replay = Journal::replay(&dir.join(JOURNAL_FILE))?;
        let scene_path = dir.join(SCENE_FILE);
        let bytes = std::fs::read(&scene_path).map_err(io_err(&scene_path))?;
        let scene = kugel_protocol::decode_scene(&bytes).map_err(|e| JournalError::Decode {
            path: scene_path.clone(),
            message: format!("cannot decode the stored scene: {e}"),
        })?;
        if scene.content_hash().as_bytes() != &replay.header.scene_hash {
            return Err(JournalError::SceneMismatch { path: scene_path });
        }
        Ok((replay.header, scene))
    }

    /// Append records and fsync: when this returns `Ok`, they survive a crash.
    pub fn append(&mut self, records: &[Record]) -> std::io::Result<()> {
        self.buf.clear();
        for r in records {
            encode_record(r, &mut self.buf);
        }
        self.file.write_all(&self.buf)?;
        self.file.sync_data()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kugel_shared::image::{Pixel, Tile, TileImage};

    fn scene() -> Scene {
        let text = r#"
            [image]
            width = 8
            height = 4
            [camera]
            eye = [0.0, 0.0, 5.0]
            look_at = [0.0, 0.0, 0.0]
            up = [0.0, 1.0, 0.0]
            fov_y_deg = 40.0
        "#;
        Scene::from_toml_str(text, Path::new("t.toml"), Path::new(".")).unwrap()
    }

    fn header(s: &Scene) -> JobHeader {
        JobHeader {
            format: JOURNAL_FORMAT,
            job_id: [1; 16],
            scene_hash: *s.content_hash().as_bytes(),
            settings: RenderSettings::default(),
            width: 8,
            height: 4,
            tile_size: 4,
            verify_fraction: 0.0,
            verify_seed: 0,
            renderer_version: "test".into(),
            output: "out.exr".into(),
            scene_path: None,
        }
    }

    fn tile_record(index: u32, v: f32) -> Record {
        let t = TileImage {
            tile: Tile {
                x0: 4 * index,
                y0: 0,
                width: 4,
                height: 4,
            },
            pixels: vec![
                Pixel {
                    rgba: [v; 4],
                    error: 0.0
                };
                16
            ],
        };
        Record::Tile {
            index,
            hash: *t.hash().as_bytes(),
            canonical: Bytes(t.canonical_bytes()),
        }
    }

    #[test]
    fn records_survive_reopen_and_a_torn_tail_is_discarded() {
        let dir = tempfile::tempdir().unwrap();
        let s = scene();
        let h = header(&s);
        let (mut j, r) = Journal::open(dir.path(), &h, &s).unwrap();
        assert!(r.created);
        j.append(&[tile_record(0, 0.5)]).unwrap();
        j.append(&[tile_record(1, 0.25)]).unwrap();
        drop(j);
        // Tear the last record in half.
        let path = dir.path().join(JOURNAL_FILE);
        let len = std::fs::metadata(&path).unwrap().len();
        let f = OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(len - 40).unwrap();
        drop(f);
        let (mut j, r) = Journal::open(dir.path(), &h, &s).unwrap();
        assert!(!r.created);
        assert_eq!(r.tiles.keys().copied().collect::<Vec<_>>(), vec![0]);
        assert!(r.discarded_bytes > 0);
        // Appending after the truncation yields a clean journal again; replay twice agrees.
        j.append(&[tile_record(1, 0.25), Record::Revoke { index: 0 }]).unwrap();
        drop(j);
        for _ in 0..2 {
            let r = Journal::replay(&path).unwrap();
            assert_eq!(r.discarded_bytes, 0);
            assert_eq!(r.tiles.keys().copied().collect::<Vec<_>>(), vec![1]);
        }
        let (hdr, sc) = Journal::load_job(dir.path()).unwrap();
        assert_eq!(hdr, h);
        assert_eq!(sc.content_hash(), s.content_hash());
    }

    #[test]
    fn a_flipped_bit_ends_replay_at_that_record() {
        let dir = tempfile::tempdir().unwrap();
        let s = scene();
        let (mut j, _) = Journal::open(dir.path(), &header(&s), &s).unwrap();
        j.append(&[tile_record(0, 0.5), tile_record(1, 0.5)]).unwrap();
        drop(j);
        let path = dir.path().join(JOURNAL_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 50] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        let r = Journal::replay(&path).unwrap();
        assert_eq!(r.tiles.len(), 1);
    }

    #[test]
    fn another_jobs_journal_is_refused_with_the_differing_field() {
        let dir = tempfile::tempdir().unwrap();
        let s = scene();
        let h = header(&s);
        Journal::open(dir.path(), &h, &s).unwrap();
        let mut other = h.clone();
        other.tile_size = 8;
        let err = Journal::open(dir.path(), &other, &s).err().unwrap().to_string();
        assert!(err.contains("tile size is 4, this render's is 8"), "{err}");
        let mut other = h.clone();
        other.scene_hash = [9; 32];
        let err = Journal::open(dir.path(), &other, &s).err().unwrap().to_string();
        assert!(err.contains("scene hash"), "{err}");
        // A different job id alone is a resume, not a mismatch.
        let mut same = h.clone();
        same.job_id = [2; 16];
        let (_, r) = Journal::open(dir.path(), &same, &s).unwrap();
        assert_eq!(r.header.job_id, [1; 16]);
    }
}
