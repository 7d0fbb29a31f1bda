//! A job: its spec, the journal replayed, the scheduler and image seeded with its tiles.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Result};
use kugel_protocol::{random_bytes, tile_from_canonical, JobId};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::{Image, Tile};
use kugel_shared::scheduler::{LeasePolicy, Scheduler};
use kugel_shared::settings::RenderSettings;
use kugel_shared::Scene;
use tracing::warn;

use crate::journal::{JobHeader, Journal, JOURNAL_FORMAT};

use super::Timing;

/// What to render and how to distribute it.
#[derive(Clone, Debug)]
pub struct JobSpec {
    pub scene: Scene,
    pub scene_path: Option<PathBuf>,
    /// The image path recorded in the journal (for `kugel resume DIR`).
    pub output: PathBuf,
    pub settings: RenderSettings,
    pub bvh: BvhPreset,
    pub tile_size: u32,
    /// Fraction of tiles rendered twice on different workers, `0 ..= 1`.
    pub verify_fraction: f64,
    /// Seed of the verification sample; random if `None`.
    pub verify_seed: Option<u64>,
    /// Journal directory; without one, nothing survives a crash.
    pub journal: Option<PathBuf>,
    pub timing: Timing,
}

/// A job ready to serve: journal replayed, scheduler and image seeded with its tiles.
pub struct Job {
    pub(super) header: JobHeader,
    pub(super) bvh: BvhPreset,
    pub(super) timing: Timing,
    pub(super) tiles: Vec<Tile>,
    pub(super) scene_bytes: Arc<Vec<u8>>,
    pub(super) sched: Scheduler,
    pub(super) image: Image,
    pub(super) journal: Option<Journal>,
    /// Tiles restored from the journal.
    pub resumed: usize,
    /// Bytes of a torn journal tail discarded on replay.
    pub discarded_bytes: u64,
}

/// Whether tile `index` is in the verification sample of `seed` and `fraction`.
pub fn in_sample(seed: u64, fraction: f64, index: u32) -> bool {
    if fraction <= 0.0 {
        return false;
    }
    let mut h = blake3::Hasher::new();
    h.update(b"kugel-verify-sample\0")
        .update(&seed.to_le_bytes())
        .update(&index.to_le_bytes());
    let x = u64::from_le_bytes(h.finalize().as_bytes()[..8].try_into().expect("8 bytes"));
    (x as f64) < fraction * 18_446_744_073_709_551_616.0
}

impl Job {
    /// Prepare a job; with a journal directory, resume what it holds (a journal of
    /// another scene or other settings is refused).
    pub fn open(spec: JobSpec) -> Result<Job> {
        if !(0.0..=1.0).contains(&spec.verify_fraction) {
            bail!("--verify-fraction must be in [0, 1], got {}", spec.verify_fraction);
        }
        if spec.tile_size == 0 {
            bail!("--tile-size must be at least 1");
        }
        let (w, h) = (spec.scene.image.width, spec.scene.image.height);
        let tiles = Tile::grid(w, h, spec.tile_size);
        if tiles.len() > u32::MAX as usize {
            bail!("{} tiles is too many; use a larger --tile-size", tiles.len());
        }
        let want = JobHeader {
            format: JOURNAL_FORMAT,
            job_id: random_bytes::<16>(),
            scene_hash: *spec.scene.content_hash().as_bytes(),
            settings: spec.settings,
            width: w,
            height: h,
            tile_size: spec.tile_size,
            verify_fraction: spec.verify_fraction,
            verify_seed: spec
                .verify_seed
                .unwrap_or_else(|| u64::from_le_bytes(random_bytes::<8>())),
            renderer_version: kugel_shared::RENDERER_VERSION.to_owned(),
            output: spec.output.clone(),
            scene_path: spec.scene_path.clone(),
        };
        let mut image = Image::new(w, h);
        let (header, journal, restored, discarded_bytes) = match &spec.journal {
            None => (want, None, BTreeMap::new(), 0),
            Some(dir) => {
                let (j, replay) = Journal::open(dir, &want, &spec.scene)?;
                if !replay.created
                    && (replay.header.verify_fraction != want.verify_fraction
                        || spec.verify_seed.is_some_and(|s| s != replay.header.verify_seed))
                {
                    warn!(
                        "resuming with the journal's verification sample (fraction {}, seed {}), not this run's",
                        replay.header.verify_fraction, replay.header.verify_seed
                    );
                }
                (replay.header, Some(j), replay.tiles, replay.discarded_bytes)
            }
        };
        let policy = LeasePolicy {
            timeout: spec.timing.lease_timeout.as_millis() as u64,
            max_age: spec.timing.max_lease.as_millis() as u64,
        };
        let (seed, fraction) = (header.verify_seed, header.verify_fraction);
        let mut sched = Scheduler::new(tiles.len(), |i| in_sample(seed, fraction, i), policy);
        let mut resumed = 0;
        for (index, (hash, canonical)) in restored {
            let tile = tile_from_canonical(&canonical.0).filter(|t| {
                tiles.get(index as usize) == Some(&t.tile) && blake3::hash(&canonical.0).as_bytes() == &hash
            });
            let Some(tile) = tile else {
                warn!("journal record of tile {index} does not fit this job's grid or its hash; rendering it again");
                continue;
            };
            sched.restore(index, hash);
            image.insert(&tile);
            resumed += 1;
        }
        if discarded_bytes > 0 {
            warn!("discarded a torn journal record ({discarded_bytes} bytes) at the end of the journal");
        }
        let scene_bytes = Arc::new(kugel_protocol::encode_scene(&spec.scene));
        Ok(Job {
            header,
            bvh: spec.bvh,
            timing: spec.timing,
            tiles,
            scene_bytes,
            sched,
            image,
            journal,
            resumed,
            discarded_bytes,
        })
    }

    pub fn job_id(&self) -> JobId {
        self.header.job_id
    }

    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }
}
