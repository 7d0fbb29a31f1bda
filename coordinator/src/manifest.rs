//! The manifest written beside a distributed render's image (`OUT.manifest.json`): what
//! made the image (scene hash, settings, renderer version, tiling) and every tile's hash,
//! so that `kugel verify` can re-render a sample and compare.

use std::path::{Path, PathBuf};

use kugel_protocol::hex;
use kugel_shared::image::Tile;
use kugel_shared::settings::RenderSettings;
use serde::{Deserialize, Serialize};

/// Identifies the manifest format.
pub const MANIFEST_FORMAT: &str = "kugel-manifest-1";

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
}

/// A worker whose result lost a verification vote.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaultReport {
    pub worker: String,
    pub address: String,
    pub tile: u32,
    pub its_hash: String,
    pub majority_hash: String,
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
    /// Workers reported faulty during this render.
    pub faults: Vec<FaultReport>,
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

/// Manifest entries for a grid and its hashes.
pub fn tile_entries(tiles: &[Tile], hashes: &[[u8; 32]]) -> Vec<ManifestTile> {
    tiles
        .iter()
        .zip(hashes)
        .enumerate()
        .map(|(i, (t, h))| ManifestTile {
            index: i as u32,
            x0: t.x0,
            y0: t.y0,
            width: t.width,
            height: t.height,
            hash: hex(h),
        })
        .collect()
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
        if m.format != MANIFEST_FORMAT {
            anyhow::bail!(
                "{}: manifest format {:?}, this kugel reads {MANIFEST_FORMAT:?}",
                path.display(),
                m.format
            );
        }
        Ok(m)
    }
}
