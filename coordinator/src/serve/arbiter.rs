//! The coordinator's own renders: the tiles of the local sample (`--verify-local`),
//! tiles two hosts disagree on, and peer-sample tiles that no other host can confirm.
//! They run on a dedicated thread with a small rayon pool, so they never delay the
//! network; the scene is loaded from its files and prepared on the first request only
//! (so a job without such renders never holds the particles on the coordinator).

use std::sync::{mpsc as std_mpsc, Mutex};

use kugel_shared::bvh::BvhPreset;
use kugel_shared::{render_tile, PreparedScene};
use tracing::{error, info};

use super::verdict::settle;
use super::Shared;

/// The handle the connection tasks use to ask for a render.
pub(super) struct Arbiter {
    tx: Mutex<Option<std_mpsc::Sender<u32>>>,
}

impl Arbiter {
    pub(super) fn new() -> (Arbiter, std_mpsc::Receiver<u32>) {
        let (tx, rx) = std_mpsc::channel();
        (
            Arbiter {
                tx: Mutex::new(Some(tx)),
            },
            rx,
        )
    }

    /// Render tile `index` and settle it ([`settle`]).
    pub(super) fn request(&self, index: u32) {
        if let Some(tx) = self.tx.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
            let _ = tx.send(index);
        }
    }

    /// No more requests: the thread ends after the current batch.
    pub(super) fn stop(&self) {
        self.tx.lock().unwrap_or_else(|p| p.into_inner()).take();
    }
}

pub(super) fn arbiter_loop(shared: &Shared, bvh: BvhPreset, rx: std_mpsc::Receiver<u32>) {
    // The scene (a still's, or the animation frame of the last batch) and its frame.
    let mut prepared: Option<(u32, PreparedScene)> = None;
    let mut pool: Option<rayon::ThreadPool> = None;
    let per = shared.tiles.len().max(1) as u32;
    while let Ok(first) = rx.recv() {
        let mut batch = vec![first];
        while batch.len() < 256 {
            match rx.try_recv() {
                Ok(i) => batch.push(i),
                Err(_) => break,
            }
        }
        let pool = match &pool {
            Some(p) => p,
            None => match rayon::ThreadPoolBuilder::new()
                .num_threads(shared.limits.verify_threads.max(1))
                .thread_name(|i| format!("kugel-verify-{i}"))
                .build()
            {
                Ok(p) => pool.insert(p),
                Err(e) => {
                    fatal(shared, format!("cannot start the verification threads: {e}"));
                    return;
                }
            },
        };
        // Frame by frame, in order, so that each frame is prepared once per batch.
        batch.sort_unstable();
        batch.dedup();
        for units in batch.chunk_by(|a, b| a / per == b / per) {
            let frame = units[0] / per;
            if prepared.as_ref().is_none_or(|(f, _)| *f != frame) {
                drop(prepared.take()); // one scene at a time
                let Some(scene) = load_scene(shared, frame) else { return };
                info!("preparing the scene for the coordinator's own verification renders");
                prepared = Some((frame, pool.install(|| PreparedScene::new(scene, bvh))));
            }
            let scene = &prepared.as_ref().expect("prepared above").1;
            let settings = shared.info.settings;
            let rendered: Vec<(u32, Vec<u8>)> = pool.install(|| {
                use rayon::prelude::*;
                units
                    .par_iter()
                    .map(|&i| {
                        (
                            i,
                            render_tile(scene, &settings, shared.tiles[(i % per) as usize]).canonical_bytes(),
                        )
                    })
                    .collect()
            });
            for (i, canonical) in rendered {
                settle(shared, i, canonical);
            }
        }
    }
}

/// The coordinator holds a scene only for its own renders: loaded from the job's files,
/// where it scanned them, and checked against the job's hash (the frame's, in an
/// animation). `None` (and the job failed) if it cannot be.
fn load_scene(shared: &Shared, frame: u32) -> Option<kugel_shared::Scene> {
    let files = &shared.info.files;
    let paths: Vec<_> = files.files.iter().map(|f| f.path.clone()).collect();
    let (loaded, want) = match shared.info.frames.get(frame as usize) {
        Some(f) => (f.load(files, &paths), f.content_hash),
        None => (files.load(&paths), shared.info.scene_hash),
    };
    match loaded {
        Ok(s) if s.content_hash().as_bytes() == &want => Some(s),
        Ok(_) => {
            fatal(
                shared,
                "the scene's files changed since the job started: they no longer hash to the job's scene; restore them or start a new job".into(),
            );
            None
        }
        Err(e) => {
            fatal(shared, format!("cannot load the job's scene for verification: {e}"));
            None
        }
    }
}

fn fatal(shared: &Shared, msg: String) {
    error!("{msg}");
    shared.lock().fatal = Some(msg);
    shared.changed.notify_one();
}
