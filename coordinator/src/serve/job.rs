//! A job: its spec, the journal replayed, the scheduler and image seeded with its tiles.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Result};
use kugel_protocol::{random_bytes, tile_from_canonical, JobId, MAX_FRAME};
use kugel_shared::animation::FrameScene;
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Tile;
use kugel_shared::scene_source::SceneScan;
use kugel_shared::scheduler::{Check, LeasePolicy, Scheduler};
use kugel_shared::settings::RenderSettings;
use tracing::warn;

use crate::journal::{JobHeader, Journal, JournalKey, JOURNAL_FORMAT};
use crate::limits;
use crate::manifest::Provenance;

use super::frames::{by_frame, written_matches, FrameBook, FrameOutput, FrameWrite};
use super::Timing;

/// What to render and how to distribute it.
#[derive(Clone, Debug)]
pub struct JobSpec {
    /// The scene as the coordinator knows it: scanned, not loaded (`scene_source::scan`).
    pub scene: SceneScan,
    pub scene_path: Option<PathBuf>,
    /// The image path recorded in the journal (for `kugel resume DIR`).
    pub output: PathBuf,
    pub settings: RenderSettings,
    pub bvh: BvhPreset,
    pub tile_size: u32,
    /// Fraction of tiles confirmed by a second worker on another host, `0 ..= 1`.
    pub verify_fraction: f64,
    /// Fraction of tiles the coordinator renders itself and compares, `0 ..= 1`.
    pub verify_local: f64,
    /// Seed of the verification samples; random if `None`.
    pub verify_seed: Option<u64>,
    /// Journal directory; without one, nothing survives a crash.
    pub journal: Option<PathBuf>,
    /// The key of the journal's records (`AuthKey::journal_key`).
    pub journal_key: JournalKey,
    pub timing: Timing,
    /// The largest frame the coordinator sends or accepts ([`MAX_FRAME`]; tests make it
    /// small): the scene's chunks and every tile's result must fit.
    pub max_frame: u32,
    /// An animation's frames (`kugel serve --frames`); empty for a still. The work
    /// units are then (frame, tile): unit `k * tiles + t` is tile `t` of `frames[k]`.
    pub frames: Vec<FrameScene>,
    /// Where each of `frames` goes (one per frame; written as each completes).
    pub frame_outputs: Vec<FrameOutput>,
}

impl JobSpec {
    /// A spec with the defaults `kugel serve` uses for what it does not set.
    pub fn new(scene: SceneScan, settings: RenderSettings, journal_key: JournalKey) -> JobSpec {
        JobSpec {
            scene,
            scene_path: None,
            output: PathBuf::new(),
            settings,
            bvh: BvhPreset::default(),
            tile_size: 32,
            verify_fraction: 0.0,
            verify_local: 0.0,
            verify_seed: None,
            journal: None,
            journal_key,
            timing: Timing::default(),
            max_frame: MAX_FRAME,
            frames: Vec::new(),
            frame_outputs: Vec::new(),
        }
    }
}

/// A job ready to serve: journal replayed, scheduler and image seeded with its tiles.
pub struct Job {
    pub(super) header: JobHeader,
    pub(super) bvh: BvhPreset,
    pub(super) timing: Timing,
    pub(super) tiles: Vec<Tile>,
    pub(super) scene: SceneScan,
    pub(super) max_frame: u32,
    pub(super) sched: Scheduler,
    pub(super) book: FrameBook,
    pub(super) frames: Vec<FrameScene>,
    /// Frames complete in the journal whose files must be (re)written.
    pub(super) initial_writes: Vec<FrameWrite>,
    pub(super) provenance: Vec<Provenance>,
    pub(super) journal: Option<Journal>,
    pub(super) progress: Option<std::sync::Arc<dyn crate::progress::ProgressSink>>,
    /// Work units restored from the journal.
    pub resumed: usize,
    /// Frames complete in the journal whose files on disk were checked and kept.
    pub frames_kept: usize,
    /// Bytes of damaged journal records skipped on replay.
    pub discarded_bytes: u64,
}

/// How tile `index` is checked under `seed`: a uniform draw `x` in `[0, 1)` from the
/// seed and index; `x < local` is the local sample, `local <= x < local + peer` the
/// peer sample (so the two are disjoint and each has its fraction).
pub fn check_of(seed: u64, peer: f64, local: f64, index: u32) -> Check {
    if peer <= 0.0 && local <= 0.0 {
        return Check::None;
    }
    let mut h = blake3::Hasher::new();
    h.update(b"kugel-verify-sample\0")
        .update(&seed.to_le_bytes())
        .update(&index.to_le_bytes());
    let x = u64::from_le_bytes(h.finalize().as_bytes()[..8].try_into().expect("8 bytes")) as f64
        / 18_446_744_073_709_551_616.0;
    if x < local {
        Check::Local
    } else if x < local + peer {
        Check::Peer
    } else {
        Check::None
    }
}

/// Whether tile `index` is checked at all (either sample).
pub fn in_sample(seed: u64, fraction: f64, index: u32) -> bool {
    check_of(seed, fraction, 0.0, index) != Check::None
}

/// The name of a check, as the manifest writes it.
pub fn check_name(c: Check) -> &'static str {
    match c {
        Check::None => "none",
        Check::Peer => "peer",
        Check::Local => "local",
    }
}

impl Job {
    /// Prepare a job; with a journal directory, resume what it holds (a journal of
    /// another scene or other settings is refused).
    pub fn open(spec: JobSpec) -> Result<Job> {
        for (name, v) in [
            ("--verify-fraction", spec.verify_fraction),
            ("--verify-local", spec.verify_local),
        ] {
            if !(0.0..=1.0).contains(&v) {
                bail!("{name} must be in [0, 1], got {v}");
            }
        }
        if spec.verify_fraction + spec.verify_local > 1.0 + 1e-12 {
            bail!(
                "--verify-fraction ({}) and --verify-local ({}) are disjoint samples: their sum must be at most 1",
                spec.verify_fraction,
                spec.verify_local
            );
        }
        if spec.tile_size == 0 {
            bail!("--tile-size must be at least 1");
        }
        let (w, h) = (spec.scene.image.width, spec.scene.image.height);
        // Limits, before any work: each error names the value and what to change.
        limits::check_image_memory(w, h)?;
        limits::check_tile_frame(spec.tile_size, spec.max_frame)?;
        let tiles = Tile::grid(w, h, spec.tile_size);
        if spec.frames.len() != spec.frame_outputs.len() {
            bail!(
                "{} frames with {} output paths: one output per frame",
                spec.frames.len(),
                spec.frame_outputs.len()
            );
        }
        let n_frames = spec.frames.len().max(1);
        let units = tiles.len().checked_mul(n_frames).filter(|&u| u <= u32::MAX as usize);
        let Some(units) = units else {
            bail!(
                "{} tiles in each of {n_frames} frame(s) is too many work units (at most 2^32); use a larger --tile-size or fewer frames",
                tiles.len()
            );
        };
        if let Some(dir) = &spec.journal {
            limits::check_journal_space(dir, &tiles.repeat(n_frames), spec.verify_fraction)?;
        }
        for f in &spec.scene.files.files {
            let chunk = f.digest.chunk_size as u64 + limits::TILE_FRAME_OVERHEAD;
            if chunk > spec.max_frame as u64 {
                bail!(
                    "{} was hashed in chunks of {} bytes, more than the frame limit of {} bytes",
                    f.name,
                    f.digest.chunk_size,
                    spec.max_frame
                );
            }
        }
        let want = JobHeader {
            format: JOURNAL_FORMAT,
            job_id: random_bytes::<16>(),
            scene_hash: *spec.scene.content_hash.as_bytes(),
            settings: spec.settings,
            width: w,
            height: h,
            tile_size: spec.tile_size,
            verify_fraction: spec.verify_fraction,
            verify_local: spec.verify_local,
            verify_seed: spec
                .verify_seed
                .unwrap_or_else(|| u64::from_le_bytes(random_bytes::<8>())),
            renderer_version: kugel_shared::RENDERER_VERSION.to_owned(),
            output: spec.output.clone(),
            scene_path: spec.scene_path.clone(),
            frames: spec.frames.iter().map(|f| f.frame).collect(),
        };
        let (header, journal, restored, discarded_bytes) = match &spec.journal {
            None => (want, None, BTreeMap::new(), 0),
            Some(dir) => {
                let (j, replay) = Journal::open(dir, &spec.journal_key, &want)?;
                if !replay.created
                    && (replay.header.verify_fraction != want.verify_fraction
                        || replay.header.verify_local != want.verify_local
                        || spec.verify_seed.is_some_and(|s| s != replay.header.verify_seed))
                {
                    warn!(
                        "resuming with the journal's verification samples (peer {}, local {}, seed {}), not this run's",
                        replay.header.verify_fraction, replay.header.verify_local, replay.header.verify_seed
                    );
                }
                if replay.discarded_bytes > 0 {
                    warn!(
                        "journal {}: skipped {} damaged byte(s) in {} stretch(es) at offsets {:?}; every valid record was kept{}",
                        j.path().display(),
                        replay.discarded_bytes,
                        replay.damaged.len(),
                        replay.damaged.iter().take(8).map(|d| d.0).collect::<Vec<_>>(),
                        replay
                            .damaged_copy
                            .as_ref()
                            .map(|p| format!("; the file as found is kept in {}", p.display()))
                            .unwrap_or_default()
                    );
                }
                (replay.header, Some(j), replay.tiles, replay.discarded_bytes)
            }
        };
        let policy = LeasePolicy {
            timeout: spec.timing.lease_timeout.as_millis() as u64,
            max_age: spec.timing.max_lease.as_millis() as u64,
        };
        let (seed, peer, local) = (header.verify_seed, header.verify_fraction, header.verify_local);
        let per = tiles.len() as u32;
        let mut sched =
            Scheduler::new(units, |i| check_of(seed, peer, local, i), policy).with_groups(tiles.len().max(1));
        let mut provenance: Vec<Provenance> = (0..units as u32)
            .map(|i| Provenance {
                check: check_name(check_of(seed, peer, local, i)).into(),
                ..Provenance::default()
            })
            .collect();
        let mut book = FrameBook::new(w, h, per, spec.frame_outputs.clone());
        let mut initial_writes = Vec::new();
        let (mut resumed, mut frames_kept) = (0, 0);
        for (frame, units) in by_frame(restored, per) {
            let mut good = Vec::with_capacity(units.len());
            for (index, (hash, canonical, prov)) in units {
                let tile = tile_from_canonical(&canonical.0).filter(|t| {
                    (index as usize) < sched.tile_count()
                        && tiles.get((index % per.max(1)) as usize) == Some(&t.tile)
                        && blake3::hash(&canonical.0).as_bytes() == &hash
                });
                let Some(tile) = tile else {
                    warn!(
                        "journal record of tile {index} does not fit this job's grid or its hash; rendering it again"
                    );
                    continue;
                };
                sched.restore(index, hash);
                provenance[index as usize] = prov;
                resumed += 1;
                good.push((index, hash, tile));
            }
            // A frame complete in the journal whose file holds exactly its tiles is kept
            // as it is; otherwise its file is written from the journal.
            if book.animated() && good.len() == per as usize {
                let hashes: Vec<[u8; 32]> = good.iter().map(|g| g.1).collect();
                let out = book.output(frame).expect("an output per frame").exr.clone();
                if let Some(hash) = written_matches(&out, &tiles, &hashes, w, h) {
                    book.restore_written(frame, hash);
                    frames_kept += 1;
                    continue;
                }
            }
            for (index, _, tile) in &good {
                if let Some(write) = book.insert(*index, tile) {
                    initial_writes.push(write);
                }
            }
        }
        Ok(Job {
            header,
            bvh: spec.bvh,
            timing: spec.timing,
            tiles,
            scene: spec.scene,
            max_frame: spec.max_frame,
            progress: None,
            sched,
            book,
            frames: spec.frames,
            initial_writes,
            provenance,
            journal,
            resumed,
            frames_kept,
            discarded_bytes,
        })
    }

    /// Report progress to `sink` while the job runs (every 200 ms, and once at the end).
    pub fn with_progress(mut self, sink: std::sync::Arc<dyn crate::progress::ProgressSink>) -> Job {
        self.progress = Some(sink);
        self
    }

    pub fn job_id(&self) -> JobId {
        self.header.job_id
    }

    /// Work units: tiles times frames.
    pub fn tile_count(&self) -> usize {
        self.sched.tile_count()
    }

    /// Whether the job is an animation (`--frames`).
    pub fn is_animation(&self) -> bool {
        self.book.animated()
    }

    /// Frames of the job (1 for a still).
    pub fn frame_count(&self) -> usize {
        self.book.frame_count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_disjoint_and_near_their_fractions() {
        let n = 20_000;
        let (mut p, mut l) = (0, 0);
        for i in 0..n {
            match check_of(5, 0.25, 0.1, i) {
                Check::Peer => p += 1,
                Check::Local => l += 1,
                Check::None => {}
            }
        }
        assert!((p as f64 / n as f64 - 0.25).abs() < 0.02, "{p}");
        assert!((l as f64 / n as f64 - 0.1).abs() < 0.02, "{l}");
        assert!((0..100).all(|i| check_of(5, 1.0, 0.0, i) == Check::Peer));
        assert!((0..100).all(|i| check_of(5, 0.0, 1.0, i) == Check::Local));
        assert!((0..100).all(|i| check_of(5, 0.0, 0.0, i) == Check::None));
    }
}
