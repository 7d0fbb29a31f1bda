//! A tile's canonical bytes (`TileImage::canonical_bytes`) decoded back into pixels.

use kugel_shared::image::{Pixel, Tile, TileImage};

/// Parse `TileImage::canonical_bytes` back into a tile; `None` if the length does not
/// fit the rectangle in its first 16 bytes.
pub fn tile_from_canonical(bytes: &[u8]) -> Option<TileImage> {
    if bytes.len() < 16 {
        return None;
    }
    let u = |i: usize| u32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().expect("4 bytes"));
    let f = |at: usize| f32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
    let tile = Tile {
        x0: u(0),
        y0: u(1),
        width: u(2),
        height: u(3),
    };
    let n = (tile.width as u64).checked_mul(tile.height as u64)?;
    if bytes.len() as u64 != 16 + 20 * n {
        return None;
    }
    let pixels = (0..n as usize)
        .map(|k| {
            let at = 16 + 20 * k;
            Pixel {
                rgba: [f(at), f(at + 4), f(at + 8), f(at + 12)],
                error: f(at + 16),
            }
        })
        .collect();
    Some(TileImage { tile, pixels })
}
