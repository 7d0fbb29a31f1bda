//! `kugel verify`: check an image (or every frame of an animation) against its manifest
//! and re-render a seeded sample of tiles.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Image;
use kugel_shared::{render_tile, PreparedScene, Scene};

use crate::dist_frames;
use crate::manifest::{tiles_root, Manifest};

/// `kugel verify` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct VerifyArgs {
    /// The manifest written beside the image (OUT.manifest.json).
    pub manifest: PathBuf,
    /// The image (default: OUT.exr beside the manifest).
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// How many tiles to re-render (at least 1).
    #[arg(long, default_value_t = 8)]
    pub sample: usize,
    /// Seed of the sample (default: random; printed so the check can be repeated).
    #[arg(long)]
    pub seed: Option<u64>,
    /// The scene file, if it moved since the render (default: the path in the manifest).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Rendering threads; default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
}

/// `splitmix64`: a tiny, well-mixed generator for picking the sample.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `n` distinct tile indices out of `total`, chosen by `seed` (partial Fisher–Yates).
pub fn sample_tiles(seed: u64, total: usize, n: usize) -> Vec<u32> {
    let mut idx: Vec<u32> = (0..total as u32).collect();
    let mut state = seed;
    let n = n.min(total);
    for i in 0..n {
        let j = i + (splitmix64(&mut state) % (total - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx.truncate(n);
    idx.sort_unstable();
    idx
}

/// Re-render a seeded sample of tiles and compare with the manifest. Returns the report
/// text; an error if any tile differs or the manifest is inconsistent.
pub fn run_verify(args: &VerifyArgs) -> Result<String> {
    if args.sample == 0 {
        bail!("--sample 0 would re-render nothing and prove nothing; use --sample 1 or more");
    }
    let m = Manifest::read(&args.manifest)?;
    let scene_path = args
        .scene
        .clone()
        .or_else(|| m.scene_path.clone())
        .context("the manifest names no scene file; pass --scene PATH")?;
    if !m.frames.is_empty() {
        if args.image.is_some() {
            bail!("--image is for a still: an animation's manifest names each frame's EXR (beside the manifest)");
        }
        let seed = args
            .seed
            .unwrap_or_else(|| u64::from_le_bytes(kugel_protocol::random_bytes::<8>()));
        return dist_frames::verify(&m, &args.manifest, &scene_path, args.sample, seed, args.threads);
    }
    let scene = Scene::load(&scene_path).map_err(|e| anyhow!("{e}"))?;
    if scene.content_hash().to_hex().as_str() != m.scene_hash {
        bail!(
            "{} has scene hash {}, the manifest's is {}: the scene changed since the render (or pass the right one with --scene)",
            scene_path.display(),
            scene.content_hash().to_hex(),
            m.scene_hash
        );
    }
    if m.renderer_version != kugel_shared::RENDERER_VERSION {
        eprintln!(
            "note: rendered by renderer {}, verifying with {}",
            m.renderer_version,
            kugel_shared::RENDERER_VERSION
        );
    }
    let grid = m.tile_grid(m.tiles.len())?;
    let mut hashes = Vec::with_capacity(m.tiles.len());
    for (i, (t, e)) in grid.iter().zip(&m.tiles).enumerate() {
        let h = kugel_protocol::parse_hex::<32>(&e.hash)
            .with_context(|| format!("manifest tile {i}: bad hash {:?}", e.hash))?;
        if e.index as usize != i || (e.x0, e.y0, e.width, e.height) != (t.x0, t.y0, t.width, t.height) {
            bail!(
                "manifest tile {i} does not match the {}-pixel grid of a {}x{} image",
                m.tile_size,
                m.width,
                m.height
            );
        }
        hashes.push(h);
    }
    if hashes.len() != grid.len() {
        bail!("the manifest lists {} tiles, the grid has {}", hashes.len(), grid.len());
    }
    if tiles_root(&hashes).to_hex().as_str() != m.tiles_root {
        bail!("the manifest's tiles_root does not match its tile hashes: the manifest was edited or damaged");
    }
    // The image file itself: every tile's canonical bytes and the whole image's hash.
    let image_path = match &args.image {
        Some(p) => p.clone(),
        None => image_beside(&args.manifest)?,
    };
    if image_path.is_dir() {
        bail!(
            "image {} is a folder; pass --image with the EXR file the manifest describes",
            image_path.display()
        );
    }
    if !image_path.is_file() {
        bail!(
            "image {} is missing: the manifest describes an image that is not there (pass --image PATH if it moved)",
            image_path.display()
        );
    }
    let image = Image::read_exr(&image_path).map_err(|e| anyhow!(e))?;
    if (image.width, image.height) != (m.width, m.height) {
        bail!(
            "{} is {}x{}, the manifest's image is {}x{}",
            image_path.display(),
            image.width,
            image.height,
            m.width,
            m.height
        );
    }
    let changed: Vec<u32> = grid
        .iter()
        .enumerate()
        .filter(|(i, t)| image.tile(t).hash().as_bytes() != &hashes[*i])
        .map(|(i, _)| i as u32)
        .collect();
    if !changed.is_empty() {
        bail!(
            "{}: {} tile(s) differ from the manifest's hashes: {:?}{}; the image was changed after the render",
            image_path.display(),
            changed.len(),
            &changed[..changed.len().min(16)],
            if changed.len() > 16 { " ..." } else { "" }
        );
    }
    if image.hash().to_hex().as_str() != m.image_hash {
        bail!(
            "{}: image hash {} differs from the manifest's image_hash {}: the manifest was edited",
            image_path.display(),
            image.hash().to_hex(),
            m.image_hash
        );
    }
    eprintln!(
        "{}: all {} tiles and the image hash match the manifest",
        image_path.display(),
        grid.len()
    );
    let seed = args
        .seed
        .unwrap_or_else(|| u64::from_le_bytes(kugel_protocol::random_bytes::<8>()));
    eprintln!("verify seed: {seed} (repeat this check with --seed {seed})");
    let picks = sample_tiles(seed, grid.len(), args.sample);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()?;
    let prepared = pool.install(|| PreparedScene::new(scene, BvhPreset::default()));
    let results: Vec<(u32, blake3::Hash)> = pool.install(|| {
        use rayon::prelude::*;
        picks
            .par_iter()
            .map(|&i| (i, render_tile(&prepared, &m.settings, grid[i as usize]).hash()))
            .collect()
    });
    let mut report = String::new();
    let mut bad = Vec::new();
    for (i, h) in &results {
        let ok = h.as_bytes() == &hashes[*i as usize];
        report.push_str(&format!("tile {i}: {}\n", if ok { "ok" } else { "MISMATCH" }));
        if !ok {
            bad.push(*i);
        }
    }
    if !bad.is_empty() {
        bail!(
            "{report}{} of {} sampled tiles differ from the manifest: {:?} (seed {seed})",
            bad.len(),
            results.len(),
            bad
        );
    }
    report.push_str(&format!(
        "{} of {} tiles re-rendered, all match the manifest and the image file (seed {seed})\n",
        results.len(),
        grid.len()
    ));
    Ok(report)
}

/// The image a manifest describes: `OUT.manifest.json` → `OUT.exr`.
fn image_beside(manifest: &Path) -> Result<PathBuf> {
    let name = manifest
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_suffix(".manifest.json"))
        .with_context(|| {
            format!(
                "{} is not named OUT.manifest.json; pass the image with --image PATH",
                manifest.display()
            )
        })?;
    Ok(manifest.with_file_name(format!("{name}.exr")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_distinct_seeded_and_bounded() {
        let a = sample_tiles(42, 100, 10);
        assert_eq!(a, sample_tiles(42, 100, 10));
        assert_ne!(a, sample_tiles(43, 100, 10));
        let mut d = a.clone();
        d.dedup();
        assert_eq!(d.len(), 10);
        assert!(a.iter().all(|&i| i < 100));
        assert_eq!(sample_tiles(1, 3, 10), vec![0, 1, 2]);
    }
}
