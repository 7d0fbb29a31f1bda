//! The manifest written beside a distributed render's image (`OUT.manifest.json`): what
//! made the image (scene hash, settings, renderer version, tiling) and every tile's hash,
//! with who rendered and who confirmed it, so that `kugel verify` can check the image
//! file against it and re-render a sample.

use std::path::{Path, PathBuf};

use kugel_protocol::hex;
use kugel_shared::image::Tile;
use kugel_shared::settings::RenderSettings;
use serde::{Deserialize, Serialize};

/// Identifies the manifest format (3 added `frames`; a format-2 manifest reads as a
/// still's).
pub const MANIFEST_FORMAT: &str = "kugel-manifest-3";
/// The format before animations, still read.
pub const MANIFEST_FORMAT_2: &str = "kugel-manifest-2";

/// One frame of an animation's manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestFrame {
    /// The frame number (as in `--frames` and the file name).
    pub frame: u64,
    /// The frame's EXR: relative to the manifest's folder when it is in it.
    pub image: PathBuf,
    /// `Scene::content_hash` of the frame's scene (hex).
    pub scene_hash: String,
    /// `Image::hash()` of the frame's image (hex).
    pub image_hash: String,
    /// [`tiles_root`] over the frame's tile hashes.
    pub tiles_root: String,
    /// The frame's tiles; `index` is the tile's index in the frame's grid (the work
    /// unit is `position * tiles + index`, `position` the frame's place in `frames`).
    pub tiles: Vec<ManifestTile>,
}

/// Who made and who checked one tile.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    /// The check the tile was due: "none" (one worker's render), "peer" (confirmed by a
    /// worker on another host) or "local" (compared with the coordinator's own render).
    pub check: String,
    /// The worker whose render was accepted first: `name@address`, or "coordinator".
    pub rendered_by: String,
    /// Renders that matched it: workers on other hosts, or "coordinator".
    pub confirmed_by: Vec<String>,
}

/// One tile's entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestTile {
    pub index: u32,
    pub x0: u32,
    pub y0: u32,
    pub width: u32,
    pub height: u32,
    /// BLAKE3 of the tile's canonical bytes (hex).
    pub hash: String,
    pub provenance: Provenance,
}

/// A worker whose render differed from the coordinator's own render of a tile: its
/// host was excluded for the rest of the job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaultReport {
    pub worker: String,
    pub address: String,
    pub tile: u32,
    pub its_hash: String,
    /// The hash of the coordinator's render, which was accepted.
    pub accepted_hash: String,
}

/// Something a peer did that the protocol does not allow (a result without a lease, a
/// failed handshake, a lapsed lease...), counted per kind, host and worker.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Incident {
    pub kind: String,
    pub address: String,
    pub worker: String,
    pub count: u64,
    /// The first occurrence's tile, if any, and what was wrong with it.
    pub first_tile: Option<u32>,
    pub detail: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub renderer_version: String,
    pub protocol_version: u32,
    pub job_id: String,
    pub scene_hash: String,
    /// The scene file as given to the coordinator (for `kugel verify`).
    pub scene_path: Option<PathBuf>,
    pub settings: RenderSettings,
    pub width: u32,
    pub height: u32,
    pub tile_size: u32,
    pub verify_fraction: f64,
    pub verify_seed: u64,
    pub tiles: Vec<ManifestTile>,
    /// BLAKE3 over `"kugel-tiles-v1\0"` and every tile hash (32 bytes each) in order.
    pub tiles_root: String,
    /// `Image::hash()`: BLAKE3 over the whole image's canonical bytes.
    pub image_hash: String,
    /// Fraction of tiles the coordinator rendered itself to check them.
    pub verify_local: f64,
    /// Hosts excluded during this run.
    pub excluded_hosts: Vec<String>,
    /// Workers reported faulty during this run.
    pub faults: Vec<FaultReport>,
    /// Protocol violations seen during this run.
    pub incidents: Vec<Incident>,
    /// An animation's frames (`kugel serve --frames`), in render order; empty for a
    /// still. For an animation `tiles` is empty, `tiles_root` is taken over every work
    /// unit's hash in order, `image_hash` is [`frames_root`] and `scene_hash` the
    /// animation's hash (`kugel_shared::animation::animation_hash`).
    #[serde(default)]
    pub frames: Vec<ManifestFrame>,
}

/// The root over an animation's frame image hashes, in order:
/// BLAKE3(`"kugel-frames-v1\0"` ‖ (frame u64 LE ‖ image hash)*).
pub fn frames_root(frames: &[(u64, [u8; 32])]) -> blake3::Hash {
    let mut h = blake3::Hasher::new();
    h.update(b"kugel-frames-v1\0");
    for (f, hash) in frames {
        h.update(&f.to_le_bytes());
        h.update(hash);
    }
    h.finalize()
}

/// The root hash over tile hashes, in order.
pub fn tiles_root(hashes: &[[u8; 32]]) -> blake3::Hash {
    let mut h = blake3::Hasher::new();
    h.update(b"kugel-tiles-v1\0");
    for t in hashes {
        h.update(t);
    }
    h.finalize()
}

/// Manifest entries for a grid, its hashes and provenance.
pub fn tile_entries(tiles: &[Tile], hashes: &[[u8; 32]], provenance: &[Provenance]) -> Vec<ManifestTile> {
    tiles
        .iter()
        .zip(hashes)
        .zip(provenance)
        .enumerate()
        .map(|(i, ((t, h), p))| ManifestTile {
            index: i as u32,
            x0: t.x0,
            y0: t.y0,
            width: t.width,
            height: t.height,
            hash: hex(h),
            provenance: p.clone(),
        })
        .collect()
}

/// How a manifest beside `output` names `file`: its file name when both are in one
/// folder, else the path as it is.
pub fn relative_to_manifest(output: &Path, file: &Path) -> PathBuf {
    match (output.parent(), file.parent(), file.file_name()) {
        (Some(a), Some(b), Some(name)) if a == b => PathBuf::from(name),
        _ => file.to_owned(),
    }
}

/// Where the manifest of image `output` goes: `render.exr` → `render.manifest.json`.
pub fn manifest_path(output: &Path) -> PathBuf {
    output.with_extension("manifest.json")
}

impl Manifest {
    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        let mut text = serde_json::to_string_pretty(self)?;
        text.push('\n');
        kugel_shared::image::write_bytes_atomically(path, text.as_bytes())?;
        Ok(())
    }

    pub fn read(path: &Path) -> anyhow::Result<Manifest> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read manifest {}: {e}", path.display()))?;
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: not a Kugel manifest: {e}", path.display()))?;
        if m.format != MANIFEST_FORMAT && m.format != MANIFEST_FORMAT_2 {
            anyhow::bail!(
                "{}: manifest format {:?}, this kugel reads {MANIFEST_FORMAT:?}",
                path.display(),
                m.format
            );
        }
        Ok(m)
    }

    /// The tile grid of the manifest's image, built only once its size agrees with the
    /// `listed` tiles (a still's, or one frame's): an edited width or height is refused
    /// by the count, before a grid of billions of tiles is allocated.
    pub fn tile_grid(&self, listed: usize) -> anyhow::Result<Vec<kugel_shared::image::Tile>> {
        use kugel_shared::image::Tile;
        if self.tile_size == 0 {
            anyhow::bail!("the manifest's tile_size is 0: the manifest was edited or damaged");
        }
        let n = Tile::grid_len(self.width, self.height, self.tile_size);
        if n != listed as u64 {
            anyhow::bail!(
                "the manifest lists {listed} tiles, but the {}-pixel grid of its {}x{} image has {n}: the manifest was edited or damaged",
                self.tile_size,
                self.width,
                self.height
            );
        }
        Ok(Tile::grid(self.width, self.height, self.tile_size))
    }
}
