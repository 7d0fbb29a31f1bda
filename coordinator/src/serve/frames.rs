//! The frames of a job: which work units are done in each, the image of each frame in
//! progress, and the thread that writes each frame's EXR and PNG as soon as its last
//! unit is durable (`kugel serve --frames`). A still is one frame whose image stays in
//! memory until the end (the caller writes it).
//!
//! A frame already written can be reopened: a unit accepted on the render of a host
//! later excluded is revoked and rendered again. The frame then collects the new
//! tiles and, once complete again, the writer patches them into the EXR it wrote.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc as std_mpsc;

use kugel_shared::image::{Image, Tile, TileImage};
use tracing::info;

use super::Shared;

/// Where an animation's frame goes: the EXR and, unless `--no-png`, the PNG.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameOutput {
    pub exr: PathBuf,
    pub png: Option<PathBuf>,
}

/// One frame's state.
enum Frame {
    /// Collecting tiles; the image is created with the first.
    Open(Option<Image>),
    /// Complete and handed to the writer (or found written on resume).
    Flushed,
    /// Reopened after it was written: the replacement tiles collected so far.
    Patching(Vec<TileImage>),
}

/// What the writer is asked to do.
pub(super) enum FrameWrite {
    /// Write the frame's image.
    Whole { frame: u32, image: Image },
    /// Read the frame's EXR back, insert these tiles, write it again.
    Patch { frame: u32, tiles: Vec<TileImage> },
}

/// Per-frame progress and images.
pub(super) struct FrameBook {
    width: u32,
    height: u32,
    tiles_per_frame: u32,
    /// Empty for a still; else one output per frame.
    outputs: Vec<FrameOutput>,
    frames: Vec<Frame>,
    done: Vec<u32>,
    /// Each frame's image hash (hex) once its file is written.
    written: Vec<Option<String>>,
    /// Writes of each frame handed to the writer and not finished.
    pending: Vec<u32>,
    /// Whether each unit's pixels are in (counted in `done`).
    has: Vec<bool>,
}

impl FrameBook {
    pub(super) fn new(width: u32, height: u32, tiles_per_frame: u32, outputs: Vec<FrameOutput>) -> FrameBook {
        let n = outputs.len().max(1);
        let mut frames: Vec<Frame> = (0..n).map(|_| Frame::Open(None)).collect();
        if outputs.is_empty() {
            frames[0] = Frame::Open(Some(Image::new(width, height)));
        }
        FrameBook {
            width,
            height,
            tiles_per_frame: tiles_per_frame.max(1),
            outputs,
            frames,
            done: vec![0; n],
            written: vec![None; n],
            pending: vec![0; n],
            has: vec![false; n * tiles_per_frame.max(1) as usize],
        }
    }

    pub(super) fn animated(&self) -> bool {
        !self.outputs.is_empty()
    }

    pub(super) fn frame_count(&self) -> usize {
        self.frames.len()
    }

    pub(super) fn frame_of(&self, unit: u32) -> u32 {
        unit / self.tiles_per_frame
    }

    pub(super) fn output(&self, frame: u32) -> Option<&FrameOutput> {
        self.outputs.get(frame as usize)
    }

    /// Frames whose files are written.
    pub(super) fn frames_written(&self) -> usize {
        self.written.iter().filter(|w| w.is_some()).count()
    }

    /// Every frame's image hash, once all are written.
    pub(super) fn hashes(&self) -> Option<Vec<String>> {
        self.written.iter().cloned().collect()
    }

    /// A committed unit's pixels: a frame whose last unit this is is returned for the
    /// writer (animations only).
    pub(super) fn insert(&mut self, unit: u32, tile: &TileImage) -> Option<FrameWrite> {
        let f = self.frame_of(unit);
        let (w, h, animated, per) = (self.width, self.height, self.animated(), self.tiles_per_frame);
        let slot = self.frames.get_mut(f as usize)?;
        let fresh = !std::mem::replace(self.has.get_mut(unit as usize)?, true);
        match slot {
            Frame::Open(img) => {
                img.get_or_insert_with(|| Image::new(w, h)).insert(tile);
            }
            Frame::Patching(tiles) => tiles.push(tile.clone()),
            Frame::Flushed => return None,
        }
        if fresh {
            self.done[f as usize] += 1;
        }
        if !animated || self.done[f as usize] < per {
            return None;
        }
        let write = match std::mem::replace(slot, Frame::Flushed) {
            Frame::Open(img) => FrameWrite::Whole {
                frame: f,
                image: img.expect("a frame with tiles has an image"),
            },
            Frame::Patching(tiles) => FrameWrite::Patch { frame: f, tiles },
            Frame::Flushed => return None,
        };
        self.pending[f as usize] += 1;
        Some(write)
    }

    /// A committed unit was revoked (it will be rendered again).
    pub(super) fn revoke(&mut self, unit: u32) {
        let f = self.frame_of(unit) as usize;
        let Some(slot) = self.frames.get_mut(f) else { return };
        // A unit revoked before its commit never counted.
        if !self
            .has
            .get_mut(unit as usize)
            .is_some_and(|h| std::mem::replace(h, false))
        {
            return;
        }
        self.done[f] = self.done[f].saturating_sub(1);
        if matches!(slot, Frame::Flushed) {
            *slot = Frame::Patching(Vec::new());
            self.written[f] = None;
        }
    }

    /// A frame restored whole from the journal whose file on disk already holds exactly
    /// these pixels: nothing to write.
    pub(super) fn restore_written(&mut self, frame: u32, hash: String) {
        let f = frame as usize;
        self.frames[f] = Frame::Flushed;
        self.done[f] = self.tiles_per_frame;
        let per = self.tiles_per_frame as usize;
        self.has[f * per..(f + 1) * per].fill(true);
        self.written[f] = Some(hash);
    }

    /// The writer finished a write of `frame`: its file holds these pixels. The frame
    /// counts as written once no other write of it is pending and it was not reopened.
    pub(super) fn set_written(&mut self, frame: u32, hash: String) {
        let f = frame as usize;
        let Some(p) = self.pending.get_mut(f) else { return };
        *p = p.saturating_sub(1);
        if *p == 0 && matches!(self.frames[f], Frame::Flushed) {
            self.written[f] = Some(hash);
        }
    }

    /// The still's image (moved out at the end).
    pub(super) fn take_still(&mut self) -> Image {
        match std::mem::replace(&mut self.frames[0], Frame::Flushed) {
            Frame::Open(Some(img)) => img,
            _ => Image::new(self.width, self.height),
        }
    }
}

/// Whether the EXR at `path` holds exactly the tiles `hashes` of `grid`; its image
/// hash (hex) if so. A missing, unreadable or different file is `None`.
pub(super) fn written_matches(
    path: &std::path::Path,
    grid: &[Tile],
    hashes: &[[u8; 32]],
    w: u32,
    h: u32,
) -> Option<String> {
    let image = Image::read_exr(path).ok()?;
    if (image.width, image.height) != (w, h) {
        return None;
    }
    grid.iter()
        .zip(hashes)
        .all(|(t, want)| image.tile(t).hash().as_bytes() == want)
        .then(|| image.hash().to_hex().to_string())
}

/// The writer thread: each frame's EXR and PNG, in the order they complete.
pub(super) fn writer_loop(rx: std_mpsc::Receiver<FrameWrite>, shared: &Shared) {
    while let Ok(cmd) = rx.recv() {
        let (frame, result) = match cmd {
            FrameWrite::Whole { frame, image } => (frame, write_frame(shared, frame, &image)),
            FrameWrite::Patch { frame, tiles } => {
                let out = shared.lock().book.output(frame).cloned();
                let r = match out {
                    None => Err(format!("frame {frame} has no output path")),
                    Some(o) => Image::read_exr(&o.exr)
                        .map_err(|e| format!("reading {} back to replace revoked tiles: {e}", o.exr.display()))
                        .and_then(|mut image| {
                            for t in &tiles {
                                image.insert(t);
                            }
                            write_frame(shared, frame, &image)
                        }),
                };
                (frame, r)
            }
        };
        let mut st = shared.lock();
        match result {
            Ok(hash) => {
                st.book.set_written(frame, hash);
            }
            Err(e) => {
                st.fatal = Some(e);
            }
        }
        drop(st);
        shared.changed.notify_one();
    }
}

/// Write one frame's files; its image hash (hex).
fn write_frame(shared: &Shared, frame: u32, image: &Image) -> Result<String, String> {
    let (out, number) = {
        let st = shared.lock();
        (
            st.book.output(frame).cloned(),
            shared.info.frames.get(frame as usize).map(|f| f.frame),
        )
    };
    let out = out.ok_or_else(|| format!("frame {frame} has no output path"))?;
    image
        .write_exr(&out.exr)
        .map_err(|e| format!("writing frame {} to {}: {e}", number.unwrap_or(0), out.exr.display()))?;
    if let Some(png) = &out.png {
        image
            .write_png(png)
            .map_err(|e| format!("writing frame {} to {}: {e}", number.unwrap_or(0), png.display()))?;
    }
    let hash = image.hash().to_hex().to_string();
    info!(
        "frame {} written to {} (image {hash})",
        number.unwrap_or(0),
        out.exr.display()
    );
    Ok(hash)
}

/// Group a journal's restored units by frame, in order.
pub(super) fn by_frame<V>(restored: BTreeMap<u32, V>, per: u32) -> BTreeMap<u32, Vec<(u32, V)>> {
    let mut out: BTreeMap<u32, Vec<(u32, V)>> = BTreeMap::new();
    for (u, v) in restored {
        out.entry(u / per.max(1)).or_default().push((u, v));
    }
    out
}
