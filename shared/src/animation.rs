//! Animations: a scene file rendered at many frames.
//!
//! Frame `n` of a scene is the still scene with (a) every *animated* `[[particles]]` set
//! reading frame `n` of its file, (b) the camera path at `n` ([`crate::camera_path`]),
//! and (c) `color_range` / `opacity_range` fixed to the values the whole animation uses.
//! A set is animated when its table has no `frame = ...` and its file has more than one
//! frame; single-frame files and sets pinned with `frame = k` are the same in every
//! frame. A frame is therefore an ordinary [`Scene`], and its image is bit-identical to a
//! one-frame render of that scene (MODEL.md §8: pixels depend on the scene only).
//!
//! Everything that can fail for some frame fails in [`Animation::plan`], before anything
//! renders: a frame past an animated file's end, a camera path that degenerates at some
//! frame. Default ranges are the data's `[min, max]` over every frame rendered, which
//! needs one read of each animated file per frame before the first render; give
//! `color_range` to skip it.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::formats::{self, BatchSink, FileInfo, FrameSeek, ParticleSetSpec};
use crate::scene::{ContentHasher, LengthRange, SceneError, SceneHead};
use crate::scene_source::{FileList, SceneFiles};
use crate::Scene;

/// The most frames one render may ask for (a journal or manifest holds one entry each).
pub const MAX_FRAMES: u64 = 10_000_000;

/// Which frames to render: `--frames A..B` (inclusive), `A..B:STEP`, `N`, or `all`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameSelection {
    /// Frames `first, first + step, ...` up to and including `last`.
    Range { first: u64, last: u64, step: u64 },
    /// Every frame of the animated files (or of the camera path, for a still scene).
    All,
}

impl FromStr for FrameSelection {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("all") {
            return Ok(FrameSelection::All);
        }
        let bad =
            || format!("--frames: expected A..B, A..B:STEP, N or all (frames count from 0, B inclusive), got \"{s}\"");
        let (range, step) = match s.split_once(':') {
            Some((r, st)) => (r, st.trim().parse::<u64>().map_err(|_| bad())?),
            None => (s, 1),
        };
        if step == 0 {
            return Err(format!("--frames: the step must be at least 1, got \"{s}\""));
        }
        let (first, last) = match range.split_once("..") {
            Some((a, b)) => (
                a.trim().parse::<u64>().map_err(|_| bad())?,
                b.trim().trim_start_matches('=').parse::<u64>().map_err(|_| bad())?,
            ),
            None => {
                let n = range.trim().parse::<u64>().map_err(|_| bad())?;
                (n, n)
            }
        };
        if last < first {
            return Err(format!("--frames: {last} is before {first} in \"{s}\""));
        }
        Ok(FrameSelection::Range { first, last, step })
    }
}

impl fmt::Display for FrameSelection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FrameSelection::All => f.write_str("all"),
            FrameSelection::Range { first, last, step: 1 } => write!(f, "{first}..{last}"),
            FrameSelection::Range { first, last, step } => write!(f, "{first}..{last}:{step}"),
        }
    }
}

/// A scene file ready to be rendered at any frame.
#[derive(Clone, Debug)]
pub struct Animation {
    pub origin: PathBuf,
    pub base_dir: PathBuf,
    pub parts: SceneHead,
    /// The `[[particles]]` tables as written.
    pub sets: Vec<ParticleSetSpec>,
    /// The scene file's text, from which [`Animation::scene_file_at`] writes each frame.
    pub text: String,
    /// What each set's file offers, in the same order; filled by [`Animation::describe`]
    /// (a still render needs none of it).
    pub files: Vec<FileInfo>,
}

/// The frames to render and the ranges they share.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub frames: Vec<u64>,
    /// Per set: the `color_range` and `opacity_range` every frame uses (`None` where
    /// the set has no `color_by` / `opacity_by`).
    pub ranges: Vec<[Option<[f64; 2]>; 2]>,
    /// Per set: whether the range was the data's (true) or given in the table.
    pub ranges_from_data: Vec<[bool; 2]>,
}

impl Animation {
    /// Parse and validate the scene file (particle files are not read yet).
    pub fn load(path: &Path) -> Result<Animation, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.to_owned(),
            source,
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        Animation::from_toml_str(&text, path, base)
    }

    /// [`Animation::load`] for scene text: `origin` names it, `base_dir` is where
    /// relative particle-file paths start.
    pub fn from_toml_str(text: &str, origin: &Path, base_dir: &Path) -> Result<Animation, SceneError> {
        let parts = SceneHead::parse(text, origin)?;
        let sets = parts.sets.clone();
        Ok(Animation {
            origin: origin.to_owned(),
            base_dir: base_dir.to_owned(),
            parts,
            sets,
            text: text.to_owned(),
            files: Vec::new(),
        })
    }

    /// Describe every set's file: format, frame count, columns (walks multi-frame files).
    pub fn describe(&mut self) -> Result<(), SceneError> {
        if self.files.len() == self.sets.len() {
            return Ok(());
        }
        self.files = self
            .sets
            .iter()
            .map(|s| formats::describe(s, &self.base_dir))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|source| SceneError::Format {
                path: self.origin.clone(),
                source,
            })?;
        Ok(())
    }

    /// Whether set `i` reads a different frame of its file in each animation frame
    /// (false until [`Animation::describe`] has run: a still scene animates nothing).
    pub fn is_animated(&self, i: usize) -> bool {
        self.sets[i].frame.is_none() && self.files.get(i).is_some_and(|f| f.frames > 1)
    }

    /// The frames `all` stands for: those of the animated files (the most any has),
    /// else the camera path's (to its last key, or one orbit), else frame 0 alone.
    pub fn all_frames(&self) -> u64 {
        let files = (0..self.sets.len())
            .filter(|&i| self.is_animated(i))
            .map(|i| self.files[i].frames as u64)
            .max();
        if let Some(n) = files {
            return n;
        }
        match &self.parts.camera_path {
            Some(p) => p.last_key_frame().map(|f| f + 1).or(p.turn_frames()).unwrap_or(1),
            None => 1,
        }
    }

    fn error(&self, message: String) -> SceneError {
        SceneError::Invalid {
            path: self.origin.clone(),
            message,
        }
    }

    /// The frames of `selection`, checked against every animated file and the camera
    /// path, and the colour and opacity ranges they share (the data's over these frames
    /// where the scene gives none). Nothing is rendered; errors name file and frame.
    /// `None` is the still scene: frame 0, every set as written.
    pub fn plan(&mut self, selection: Option<FrameSelection>) -> Result<Plan, SceneError> {
        let frames: Vec<u64> = match selection {
            None => vec![0],
            Some(sel) => {
                self.describe()?;
                // Counted before any list is made: `0..2^64-1` is refused, not allocated.
                let count = match sel {
                    FrameSelection::All => self.all_frames(),
                    FrameSelection::Range { first, last, step } => {
                        (last.saturating_sub(first) / step.max(1)).saturating_add(1)
                    }
                };
                if count > MAX_FRAMES {
                    return Err(self.error(format!(
                        "--frames {sel}: {count} frames is too many (at most {MAX_FRAMES}); choose a shorter range or a larger step"
                    )));
                }
                match sel {
                    FrameSelection::All => (0..count).collect(),
                    FrameSelection::Range { first, last, step } => (first..=last).step_by(step as usize).collect(),
                }
            }
        };
        let selection = selection.map_or("(still)".to_owned(), |s| s.to_string());
        self.plan_frames(frames, &selection)
    }

    /// [`Animation::plan`] for a list of frames (ascending; a journal's or a manifest's),
    /// `selection` naming it in errors. An empty list is refused.
    pub fn plan_frames(&mut self, frames: Vec<u64>, selection: &str) -> Result<Plan, SceneError> {
        if frames.is_empty() {
            return Err(self.error(format!("--frames {selection}: no frames")));
        }
        if selection != "(still)" {
            self.describe()?;
        }
        if frames.len() as u64 > MAX_FRAMES {
            return Err(self.error(format!(
                "--frames {selection}: {} frames is too many (at most {MAX_FRAMES})",
                frames.len()
            )));
        }
        let last = *frames.iter().max().expect("checked: at least one frame");
        for (i, f) in self.files.iter().enumerate() {
            if self.is_animated(i) && last >= f.frames as u64 {
                return Err(self.error(format!(
                    "--frames {selection} asks for frame {last}, but particle file {} has {} frames (0..{}); choose frames within it",
                    f.path.display(),
                    f.frames,
                    f.frames - 1
                )));
            }
        }
        for &f in &frames {
            self.parts.camera_at(f, &self.origin)?;
        }
        let mut ranges = Vec::with_capacity(self.sets.len());
        let mut from_data = Vec::with_capacity(self.sets.len());
        for (i, set) in self.sets.iter().enumerate() {
            let given = [set.color_range, set.opacity_range];
            let asked = set.attribute_columns().map(|c| c.is_some());
            let mut r = [0, 1].map(|s| if asked[s] { given[s] } else { None });
            let missing = [0, 1].map(|s| asked[s] && given[s].is_none());
            if missing.iter().any(|&m| m) {
                // The data's range over the frames rendered (one read if not animated).
                let reads: Vec<Option<usize>> = if self.is_animated(i) {
                    frames.iter().map(|&f| Some(f as usize)).collect()
                } else {
                    vec![set.frame]
                };
                let mut acc: [Option<[f64; 2]>; 2] = [None, None];
                for frame in reads {
                    let mut s = set.clone();
                    s.frame = frame;
                    s.seek = self
                        .files
                        .get(i)
                        .and_then(|info| info.seeks.get(frame.unwrap_or(0)))
                        .copied();
                    let got = formats::attribute_ranges(&s, &self.base_dir).map_err(|source| SceneError::Format {
                        path: self.origin.clone(),
                        source,
                    })?;
                    for slot in 0..2 {
                        acc[slot] = match (acc[slot], got[slot]) {
                            (Some([a, b]), Some([c, d])) => Some([a.min(c), b.max(d)]),
                            (a, b) => a.or(b),
                        };
                    }
                }
                for slot in 0..2 {
                    if missing[slot] {
                        r[slot] = Some(acc[slot].unwrap_or([0.0, 0.0]));
                    }
                }
            }
            ranges.push(r);
            from_data.push(missing);
        }
        Ok(Plan {
            frames,
            ranges,
            ranges_from_data: from_data,
        })
    }

    /// The particle sets of frame `frame` with the plan's ranges.
    pub fn sets_at(&self, frame: u64, plan: &Plan) -> Vec<ParticleSetSpec> {
        self.sets
            .iter()
            .enumerate()
            .map(|(i, set)| {
                let mut s = formats::with_ranges(set, plan.ranges[i]);
                if self.is_animated(i) {
                    s.frame = Some(frame as usize);
                }
                // Start reading at the frame, not at the top of the file.
                let f = s.frame.unwrap_or(0);
                s.seek = self.files.get(i).and_then(|info| info.seeks.get(f)).copied();
                s
            })
            .collect()
    }

    /// Frame `frame` as the text of a still scene file, for a process that reads the files
    /// itself (a local worker): the scene file as written, with the frame's camera, each
    /// `[[particles]]` set's frame and colour/opacity ranges filled in, and its file as an
    /// absolute path. Parsed, it is [`Animation::scene_at`]'s scene to the bit: every value
    /// is written in Rust's shortest round-trip form, and nothing else changes.
    pub fn scene_file_at(&self, frame: u64, plan: &Plan) -> Result<String, SceneError> {
        let invalid = |message: String| SceneError::Invalid {
            path: self.origin.clone(),
            message,
        };
        let mut doc: toml::Table = toml::from_str(&self.text).map_err(|e| SceneError::Parse {
            path: self.origin.clone(),
            message: e.to_string(),
        })?;
        let camera = self.parts.camera_at(frame, &self.origin)?;
        let camera =
            toml::Value::try_from(&camera).map_err(|e| invalid(format!("the camera at frame {frame}: {e}")))?;
        doc.insert("camera".into(), camera);
        let sets = self.sets_at(frame, plan);
        if let Some(toml::Value::Array(tables)) = doc.get_mut("particles") {
            for (table, set) in tables.iter_mut().zip(&sets) {
                let Some(table) = table.as_table_mut() else { continue };
                let file = std::path::absolute(self.base_dir.join(&set.file))
                    .map_err(|e| invalid(format!("particle file {}: {e}", set.file.display())))?;
                let file = file
                    .to_str()
                    .ok_or_else(|| invalid(format!("particle file {} is not valid UTF-8", file.display())))?;
                table.insert("file".into(), toml::Value::String(file.to_owned()));
                if let Some(f) = set.frame {
                    table.insert("frame".into(), toml::Value::Integer(f as i64));
                }
                for (key, range) in [("color_range", set.color_range), ("opacity_range", set.opacity_range)] {
                    if let Some([lo, hi]) = range {
                        table.insert(key.into(), toml::Value::Array(vec![lo.into(), hi.into()]));
                    }
                }
            }
        }
        toml::to_string(&doc).map_err(|e| invalid(format!("writing frame {frame}'s scene: {e}")))
    }

    /// Frame `frame` as a still scene: read its particles, place its camera.
    pub fn scene_at(&self, frame: u64, plan: &Plan) -> Result<Scene, SceneError> {
        let mut parts = self.parts.clone();
        parts.camera = parts.camera_at(frame, &self.origin)?;
        parts.with_particles(&self.sets_at(frame, plan), &self.origin, &self.base_dir)
    }
}

/// One frame of an animation as a distributed render ships it: the frame's still scene
/// file ([`Animation::scene_file_at`]), where each set's frame starts in its file (so a
/// worker does not walk the frames before it), and the frame's `Scene::content_hash`.
/// The particle files themselves travel once for all frames ([`SceneFiles`]).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameScene {
    /// The frame number (as in `--frames`, and in the output file names).
    pub frame: u64,
    pub scene_text: String,
    /// Per `[[particles]]` set: `(index, byte, line)` of its [`FrameSeek`], if known.
    pub seeks: Vec<Option<(u64, u64, u64)>>,
    /// `Scene::content_hash` of the frame's scene.
    pub content_hash: [u8; 32],
}

impl FrameScene {
    /// The frame's scene, read from local copies of the job's files (`local[k]` holds
    /// `files.files[k]`, verified by the caller). `origin` names the scene in errors.
    pub fn load(&self, files: &SceneFiles, local: &[PathBuf]) -> Result<Scene, SceneError> {
        let origin = PathBuf::from(format!(
            "{} (frame {})",
            files.files.first().map_or("scene", |f| f.name.as_str()),
            self.frame
        ));
        let mut head = SceneHead::parse(&self.scene_text, &origin)?;
        if head.sets.len() != files.sets.len()
            || self.seeks.len() != files.sets.len()
            || local.len() != files.files.len()
        {
            return Err(SceneError::Invalid {
                path: origin,
                message: format!(
                    "the frame's scene names {} [[particles]] sets and {} seeks, the job's file list {} sets of {} files ({} local)",
                    head.sets.len(),
                    self.seeks.len(),
                    files.sets.len(),
                    files.files.len(),
                    local.len()
                ),
            });
        }
        for (set, seek) in head.sets.iter_mut().zip(&self.seeks) {
            set.seek = seek.map(|(index, byte, line)| FrameSeek {
                index: index as usize,
                byte: byte as usize,
                line,
            });
        }
        let paths: Vec<PathBuf> = files.sets.iter().map(|&k| local[k as usize].clone()).collect();
        Scene::from_head(head, &origin, &paths)
    }
}

/// BLAKE3 over the frames of an animation: `"kugel-animation-v1\0" ‖ n ‖ (frame ‖
/// content hash)*`, u64 little-endian. Two animations with the same hash render the
/// same frames to the same images (each frame's content hash covers its pixels).
pub fn animation_hash(frames: &[FrameScene]) -> blake3::Hash {
    let mut h = blake3::Hasher::new();
    h.update(b"kugel-animation-v1\0");
    h.update(&(frames.len() as u64).to_le_bytes());
    for f in frames {
        h.update(&f.frame.to_le_bytes());
        h.update(&f.content_hash);
    }
    h.finalize()
}

impl Animation {
    /// The scene file and every distinct particle file, hashed in chunks of
    /// `chunk_size` (as `scene_source::scan` lists them), without parsing particles.
    pub fn scene_files(&self, chunk_size: u32) -> Result<SceneFiles, SceneError> {
        let io = |p: &Path| {
            let p = p.to_owned();
            move |source| SceneError::Io { path: p, source }
        };
        let abs = std::path::absolute(&self.origin).map_err(io(&self.origin))?;
        let abs_base = abs.parent().unwrap_or(Path::new("/")).to_owned();
        let mut files = FileList::new(&self.origin, abs, self.text.as_bytes(), chunk_size);
        let mut sets = Vec::with_capacity(self.sets.len());
        for set in &self.sets {
            let (file, abs_file) = (self.base_dir.join(&set.file), abs_base.join(&set.file));
            let k = files.add(&file, abs_file).map_err(|source| SceneError::Format {
                path: self.origin.clone(),
                source: formats::FormatError::Io {
                    path: file.clone(),
                    source,
                },
            })?;
            sets.push(k);
        }
        Ok(SceneFiles {
            files: files.into_entries(),
            sets,
        })
    }

    /// Frame `frame` as a distributed render ships it: its scene file, seeks, and its
    /// content hash, computed by streaming its particles through the parsers (validated
    /// as a load validates them; never held: one batch of `batch` particles at a time).
    pub fn frame_scene(&self, frame: u64, plan: &Plan, batch: usize) -> Result<FrameScene, SceneError> {
        let scene_text = self.scene_file_at(frame, plan)?;
        let camera = self.parts.camera_at(frame, &self.origin)?;
        let sets = self.sets_at(frame, plan);
        let origin = PathBuf::from(format!("{} (frame {frame})", self.origin.display()));
        let mut hasher = ContentHasher::new(&self.parts.image, &camera, &self.parts.lights);
        let mut lengths = LengthRange::new(&camera, &self.parts.lights);
        hasher.update(&self.parts.inline);
        lengths.add(&self.parts.inline);
        for set in &sets {
            let mut sink = BatchSink::new(batch, |b: &[crate::scene::Particle]| {
                hasher.update(b);
                lengths.add(b);
            });
            formats::load_path_into(set, &self.base_dir.join(&set.file), &mut sink).map_err(|source| {
                SceneError::Format {
                    path: origin.clone(),
                    source,
                }
            })?;
        }
        let invalid = |message| SceneError::Invalid {
            path: origin.clone(),
            message,
        };
        crate::scene_source::check_particle_count(hasher.count()).map_err(invalid)?;
        lengths.check(&camera).map_err(invalid)?;
        Ok(FrameScene {
            frame,
            scene_text,
            seeks: sets
                .iter()
                .map(|s| s.seek.map(|k| (k.index as u64, k.byte as u64, k.line)))
                .collect(),
            content_hash: *hasher.finalize().as_bytes(),
        })
    }
}

/// An output path for frame `frame`: the last run of `#` in the file name replaced by the
/// zero-padded frame number (at least as many digits as `#`s). `None` without a `#`.
pub fn frame_path(pattern: &Path, frame: u64) -> Option<PathBuf> {
    let name = pattern.file_name()?.to_str()?;
    let end = name.rfind('#')? + 1;
    let start = name[..end].trim_end_matches('#').len();
    let width = end - start;
    let file = format!("{}{:0width$}{}", &name[..start], frame, &name[end..]);
    Some(pattern.with_file_name(file))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selections_parse() {
        let r = |first, last, step| FrameSelection::Range { first, last, step };
        assert_eq!("0..99".parse(), Ok(r(0, 99, 1)));
        assert_eq!("0..99:5".parse(), Ok(r(0, 99, 5)));
        assert_eq!("7".parse(), Ok(r(7, 7, 1)));
        assert_eq!("3..=4".parse(), Ok(r(3, 4, 1)));
        assert_eq!("ALL".parse(), Ok(FrameSelection::All));
        for bad in ["", "a..b", "5..2", "0..9:0", "-1..3", "1..2:x"] {
            assert!(bad.parse::<FrameSelection>().is_err(), "{bad}");
        }
        assert_eq!(r(0, 99, 5).to_string(), "0..99:5");
    }

    #[test]
    fn frame_paths_pad_the_hashes() {
        let p = |s: &str, f| frame_path(Path::new(s), f).map(|p| p.display().to_string());
        assert_eq!(p("out/run_####.exr", 7).as_deref(), Some("out/run_0007.exr"));
        assert_eq!(p("f#.exr", 123).as_deref(), Some("f123.exr"));
        assert_eq!(p("a##b##.exr", 3).as_deref(), Some("a##b03.exr"));
        assert_eq!(p("dir#/out.exr", 3), None);
    }
}
