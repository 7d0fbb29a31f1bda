//! Animations as one distributed job (`kugel serve SCENE --frames SPEC -o out_####.exr`,
//! and `kugel render --frames` with local workers): the job's work units are (frame,
//! tile), its journal, manifest and `kugel verify` cover every frame.
//!
//! The coordinator plans the frames ([`Animation::plan`]: a frame past a file's end is an
//! error before anything renders), hashes the scene's files once (they travel once,
//! content-addressed), and streams each frame's particles through the parsers to
//! validate them and compute the frame's content hash, which the workers check after
//! loading the frame. Nothing holds more than one batch of particles.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use kugel_protocol::{hex, parse_hex};
use kugel_shared::animation::{animation_hash, frame_path, Animation, FrameScene, FrameSelection, Plan};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Image;
use kugel_shared::scene_source::SceneScan;
use kugel_shared::{render_tile, PreparedScene};
use rayon::prelude::*;

use crate::manifest::{frames_root, tiles_root, Manifest};
use crate::serve::FrameOutput;

/// Particles per batch of a frame's scan (4 MiB of particles per thread).
const FRAME_SCAN_BATCH: usize = 64 << 10;

/// An animation ready to be served.
pub struct AnimationJob {
    /// The job's scene as the coordinator knows it: frame 0's image, camera and lights,
    /// the files, and the animation's hash as the content hash.
    pub scan: SceneScan,
    pub frames: Vec<FrameScene>,
    pub animation: Animation,
    pub plan: Plan,
}

/// How frames are chosen: a `--frames` selection, or a list (from a journal).
pub enum Frames<'a> {
    Selection(FrameSelection),
    List(&'a [u64]),
}

/// Plan the animation of `scene_path`, hash its files in chunks of `chunk_size`, and
/// scan every frame. Errors name the file, the frame and what to change.
pub fn prepare(scene_path: &Path, frames: Frames<'_>, chunk_size: u32) -> Result<AnimationJob> {
    let mut animation = Animation::load(scene_path).map_err(|e| anyhow!("{e}"))?;
    let plan = match frames {
        Frames::Selection(s) => animation.plan(Some(s)),
        Frames::List(l) => animation.plan_frames(l.to_vec(), &crate::journal::frames_summary(l)),
    }
    .map_err(|e| anyhow!("{e}"))?;
    let files = animation.scene_files(chunk_size).map_err(|e| anyhow!("{e}"))?;
    let frames: Vec<FrameScene> = plan
        .frames
        .par_iter()
        .map(|&f| animation.frame_scene(f, &plan, FRAME_SCAN_BATCH))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow!("{e}"))?;
    let head = &animation.parts;
    let scan = SceneScan {
        image: head.image.clone(),
        camera: head.camera.clone(),
        lights: head.lights.clone(),
        render: head.render.clone(),
        content_hash: animation_hash(&frames),
        particles: 0,
        visible: 0,
        opaque: 0,
        color_range: None,
        files,
        buffer_bytes: 0,
    };
    Ok(AnimationJob {
        scan,
        frames,
        animation,
        plan,
    })
}

/// Each frame's EXR (the `#` run of `pattern` replaced by the frame number) and PNG
/// (beside it, unless `no_png`). One frame needs no `#`.
pub fn outputs(pattern: &Path, frames: &[u64], no_png: bool) -> Result<Vec<FrameOutput>> {
    frames
        .iter()
        .map(|&f| {
            let exr = match frame_path(pattern, f) {
                Some(p) => p,
                None if frames.len() == 1 => pattern.to_owned(),
                None => bail!(
                    "-o {} has no # for the frame number, but {} frames are rendered: write e.g. out_####.exr",
                    pattern.display(),
                    frames.len()
                ),
            };
            let png = (!no_png).then(|| exr.with_extension("png"));
            Ok(FrameOutput { exr, png })
        })
        .collect()
}

/// `kugel verify` of an animation's manifest: every frame's EXR against its tile hashes
/// and image hash, then `sample` work units chosen by `seed` across the frames
/// re-rendered from the scene file. The report text, or an error naming frame and tile.
pub fn verify(
    m: &Manifest,
    manifest_path: &Path,
    scene_path: &Path,
    sample: usize,
    seed: u64,
    threads: Option<usize>,
) -> Result<String> {
    let grid = m.tile_grid(m.frames.first().map_or(0, |f| f.tiles.len()))?;
    let per = grid.len();
    let dir = manifest_path.parent().unwrap_or(Path::new("."));
    let mut all_hashes: Vec<[u8; 32]> = Vec::with_capacity(per * m.frames.len());
    let mut roots = Vec::with_capacity(m.frames.len());
    for f in &m.frames {
        let mut hashes = Vec::with_capacity(per);
        if f.tiles.len() != per {
            bail!(
                "manifest frame {}: {} tiles, the {}-pixel grid of a {}x{} image has {per}",
                f.frame,
                f.tiles.len(),
                m.tile_size,
                m.width,
                m.height
            );
        }
        for (i, (t, e)) in grid.iter().zip(&f.tiles).enumerate() {
            let h = parse_hex::<32>(&e.hash)
                .with_context(|| format!("manifest frame {} tile {i}: bad hash {:?}", f.frame, e.hash))?;
            if e.index as usize != i || (e.x0, e.y0, e.width, e.height) != (t.x0, t.y0, t.width, t.height) {
                bail!("manifest frame {} tile {i} does not match the image's grid", f.frame);
            }
            hashes.push(h);
        }
        if tiles_root(&hashes).to_hex().as_str() != f.tiles_root {
            bail!(
                "manifest frame {}: tiles_root does not match its tile hashes: the manifest was edited or damaged",
                f.frame
            );
        }
        let path = dir.join(&f.image);
        if !path.is_file() {
            bail!(
                "frame {}: image {} is missing: the manifest describes a frame that is not there",
                f.frame,
                path.display()
            );
        }
        let image = Image::read_exr(&path).map_err(|e| anyhow!(e))?;
        if (image.width, image.height) != (m.width, m.height) {
            bail!(
                "frame {}: {} is {}x{}, the manifest's frames are {}x{}",
                f.frame,
                path.display(),
                image.width,
                image.height,
                m.width,
                m.height
            );
        }
        let changed: Vec<usize> = (0..per)
            .filter(|&i| image.tile(&grid[i]).hash().as_bytes() != &hashes[i])
            .collect();
        if !changed.is_empty() {
            bail!(
                "frame {}: {}: {} tile(s) differ from the manifest's hashes: {:?}{}; the image was changed after the render",
                f.frame,
                path.display(),
                changed.len(),
                &changed[..changed.len().min(16)],
                if changed.len() > 16 { " ..." } else { "" }
            );
        }
        let image_hash = image.hash();
        if image_hash.to_hex().as_str() != f.image_hash {
            bail!(
                "frame {}: {}: image hash {} differs from the manifest's {}: the manifest was edited",
                f.frame,
                path.display(),
                image_hash.to_hex(),
                f.image_hash
            );
        }
        roots.push((f.frame, *image_hash.as_bytes()));
        all_hashes.extend(hashes);
    }
    if frames_root(&roots).to_hex().as_str() != m.image_hash
        || tiles_root(&all_hashes).to_hex().as_str() != m.tiles_root
    {
        bail!("the manifest's image_hash or tiles_root does not match its frames: the manifest was edited or damaged");
    }
    eprintln!(
        "all {} frames ({} tiles) and their image hashes match the manifest",
        m.frames.len(),
        all_hashes.len()
    );
    eprintln!("verify seed: {seed} (repeat this check with --seed {seed})");
    // The sample, across frames; each sampled frame is loaded once.
    let picks = crate::verify::sample_tiles(seed, all_hashes.len(), sample);
    let numbers: Vec<u64> = m.frames.iter().map(|f| f.frame).collect();
    let prepared = prepare_plan(scene_path, &numbers)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()?;
    let mut report = String::new();
    let mut bad = Vec::new();
    let mut frames_checked = 0;
    for units in picks.chunk_by(|a, b| a / per as u32 == b / per as u32) {
        let k = (units[0] / per as u32) as usize;
        let f = &m.frames[k];
        let scene = prepared.0.scene_at(f.frame, &prepared.1).map_err(|e| anyhow!("{e}"))?;
        if scene.content_hash().to_hex().as_str() != f.scene_hash {
            bail!(
                "frame {}: the scene made from {} hashes to {}, the manifest's frame to {}: the scene or a particle file changed since the render (or pass the right one with --scene)",
                f.frame,
                scene_path.display(),
                scene.content_hash().to_hex(),
                f.scene_hash
            );
        }
        let ready = pool.install(|| PreparedScene::new(scene, BvhPreset::default()));
        let results: Vec<(u32, blake3::Hash)> = pool.install(|| {
            units
                .par_iter()
                .map(|&u| (u, render_tile(&ready, &m.settings, grid[u as usize % per]).hash()))
                .collect()
        });
        frames_checked += 1;
        for (u, h) in results {
            let ok = h.as_bytes() == &all_hashes[u as usize];
            let t = u as usize % per;
            report.push_str(&format!(
                "frame {} tile {t}: {}\n",
                f.frame,
                if ok { "ok" } else { "MISMATCH" }
            ));
            if !ok {
                bad.push(format!("frame {} tile {t}", f.frame));
            }
        }
    }
    if !bad.is_empty() {
        bail!(
            "{report}{} of {} sampled tiles differ from the manifest: {} (seed {seed})",
            bad.len(),
            picks.len(),
            bad.join(", ")
        );
    }
    report.push_str(&format!(
        "{} of {} tiles in {frames_checked} of {} frames re-rendered, all match the manifest and the frames' files (seed {seed})\n",
        picks.len(),
        all_hashes.len(),
        m.frames.len()
    ));
    Ok(report)
}

/// The animation of `scene_path` planned for these frames (verify re-renders from it).
fn prepare_plan(scene_path: &Path, frames: &[u64]) -> Result<(Animation, Plan)> {
    let mut animation = Animation::load(scene_path).map_err(|e| anyhow!("{e}"))?;
    let plan = animation
        .plan_frames(frames.to_vec(), &crate::journal::frames_summary(frames))
        .map_err(|e| anyhow!("{e}"))?;
    Ok((animation, plan))
}

/// Refuse an animation whose files no longer make the journal's frames.
pub fn check_resumable(job: &AnimationJob, want: &[u8; 32], scene_path: &Path, dir: &Path) -> Result<()> {
    if job.scan.content_hash.as_bytes() != want {
        let changed: Vec<u64> = job.frames.iter().map(|f| f.frame).collect();
        bail!(
            "{} (or a particle file it names) changed since the journal in {} was started: the animation of {} hashes to {}, the journal's to {}; restore the files, or start a new job with a new --journal directory",
            scene_path.display(),
            dir.display(),
            crate::journal::frames_summary(&changed),
            job.scan.content_hash.to_hex(),
            hex(want)
        );
    }
    Ok(())
}

/// The default journal of an animation: `out_####.journal` beside the pattern.
pub fn default_journal(pattern: &Path) -> PathBuf {
    pattern.with_extension("journal")
}
