//! The scenes a worker holds: a still's, or the frames of an animation it has tiles
//! of (`kugel serve --frames`). A frame is loaded and prepared when the first tile of
//! it is leased, once for all its tiles, and kept while the worker holds leases on it
//! (and while it is the frame of the latest lease, which the next lease most likely
//! continues); the others are dropped, so a worker holds a frame or two at a time.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use kugel_protocol::{hex, JobInfo, LeasedTile};
use kugel_shared::PreparedScene;

/// What to do with a leased tile.
pub enum Placed {
    /// Its frame is prepared: render it with this scene.
    Render(Arc<PreparedScene>, LeasedTile),
    /// Its frame is being prepared; it waits.
    Waiting,
    /// Its frame must be prepared: start [`load_frame`] for this frame.
    Load(u32),
}

/// The prepared frames, the tiles waiting for a frame, and the leases per frame.
#[derive(Default)]
pub struct FrameCache {
    ready: BTreeMap<u32, Arc<PreparedScene>>,
    waiting: BTreeMap<u32, Vec<LeasedTile>>,
    /// Tiles leased and not yet sent back, per frame.
    outstanding: BTreeMap<u32, u32>,
    /// The frame of each such tile (by work unit).
    unit_frame: BTreeMap<u32, u32>,
    /// The frame of the latest lease.
    last: Option<u32>,
    /// Frames prepared so far (a frame dropped and leased again counts twice).
    pub prepared: u64,
}

impl FrameCache {
    /// A still: its one scene, frame 0, kept throughout.
    pub fn still(scene: Arc<PreparedScene>) -> FrameCache {
        let mut c = FrameCache::default();
        c.ready.insert(0, scene);
        c.last = Some(0);
        c.prepared = 1;
        c
    }

    /// A tile was leased.
    pub fn place(&mut self, t: LeasedTile) -> Placed {
        *self.outstanding.entry(t.frame).or_default() += 1;
        self.unit_frame.insert(t.index, t.frame);
        self.last = Some(t.frame);
        if let Some(s) = self.ready.get(&t.frame) {
            return Placed::Render(s.clone(), t);
        }
        let fresh = !self.waiting.contains_key(&t.frame);
        self.waiting.entry(t.frame).or_default().push(t);
        if fresh {
            Placed::Load(t.frame)
        } else {
            Placed::Waiting
        }
    }

    /// Frame `frame` is prepared: the tiles that waited for it.
    pub fn prepared(&mut self, frame: u32, scene: Arc<PreparedScene>) -> Vec<(Arc<PreparedScene>, LeasedTile)> {
        self.prepared += 1;
        self.ready.insert(frame, scene.clone());
        let tiles = self.waiting.remove(&frame).unwrap_or_default();
        let out = tiles.into_iter().map(|t| (scene.clone(), t)).collect();
        self.evict();
        out
    }

    /// The result of unit `unit` was sent.
    pub fn sent(&mut self, unit: u32) {
        if let Some(f) = self.unit_frame.remove(&unit) {
            if let Some(n) = self.outstanding.get_mut(&f) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    self.outstanding.remove(&f);
                }
            }
        }
        self.evict();
    }

    /// Frames prepared now.
    pub fn held(&self) -> usize {
        self.ready.len()
    }

    /// Drop prepared frames without leases, but the latest lease's.
    fn evict(&mut self) {
        let (outstanding, last) = (&self.outstanding, self.last);
        self.ready
            .retain(|f, _| outstanding.contains_key(f) || Some(*f) == last);
    }
}

/// Load frame `k` of the job from the local copies of its files, check its content
/// hash against the job's, and prepare it (on the calling rayon pool thread).
pub fn load_frame(info: &JobInfo, local: &[PathBuf], k: u32) -> Result<PreparedScene> {
    let Some(frame) = info.frames.get(k as usize) else {
        bail!(
            "the coordinator leased a tile of frame position {k}, but the job has {} frames",
            info.frames.len()
        );
    };
    let scene = frame.load(&info.files, local).map_err(|e| anyhow!("{e}"))?;
    let got = scene.content_hash();
    if got.as_bytes() != &frame.content_hash {
        bail!(
            "frame {} loaded from the job's files hashes to {}, the job's to {}: this worker's build reads the files differently (use the coordinator's version, renderer {})",
            frame.frame,
            got.to_hex(),
            hex(&frame.content_hash),
            kugel_shared::RENDERER_VERSION
        );
    }
    let prepared = PreparedScene::new(scene, info.bvh);
    prepared.ready_for(&info.settings);
    Ok(prepared)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kugel_shared::image::Tile;

    fn t(index: u32, frame: u32) -> LeasedTile {
        LeasedTile {
            index,
            tile: Tile {
                x0: 0,
                y0: 0,
                width: 1,
                height: 1,
            },
            frame,
        }
    }

    fn scene() -> Arc<PreparedScene> {
        let s = kugel_shared::Scene::from_toml_str(
            "[image]\nwidth = 2\nheight = 2\n[camera]\neye = [0.0, 0.0, 5.0]\nlook_at = [0.0, 0.0, 0.0]\n",
            std::path::Path::new("t.toml"),
            std::path::Path::new("."),
        )
        .unwrap();
        Arc::new(PreparedScene::new(s, Default::default()))
    }

    #[test]
    fn a_frame_is_loaded_once_and_kept_while_leased() {
        let mut c = FrameCache::default();
        assert!(matches!(c.place(t(0, 0)), Placed::Load(0)));
        assert!(matches!(c.place(t(1, 0)), Placed::Waiting));
        assert_eq!(c.prepared(0, scene()).len(), 2);
        assert!(matches!(c.place(t(2, 0)), Placed::Render(..)));
        // A tile of frame 1: frame 0 stays while its tiles are out.
        assert!(matches!(c.place(t(4, 1)), Placed::Load(1)));
        c.prepared(1, scene());
        assert_eq!(c.held(), 2);
        for u in [0, 1, 2] {
            c.sent(u);
        }
        assert_eq!(c.held(), 1, "frame 0 has no leases left and is not the latest");
        c.sent(4);
        assert_eq!(c.held(), 1, "the latest lease's frame is kept");
        assert!(matches!(c.place(t(5, 1)), Placed::Render(..)));
        assert_eq!(c.prepared, 2);
    }
}
