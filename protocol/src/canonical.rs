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
    // Checked: a record claiming 2^31 x 2^31 pixels must not wrap to a small length.
    let want = n.checked_mul(20).and_then(|b| b.checked_add(16))?;
    if bytes.len() as u64 != want {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn absurd_sizes_do_not_wrap() {
        let mut b: Vec<u8> = [0u32, 0, 1 << 31, 1 << 31]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(tile_from_canonical(&b), None);
        // 2^62 pixels * 20 wraps to 16 + 0 in u64 without the checks.
        b = [0u32, 0, u32::MAX, u32::MAX]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(tile_from_canonical(&b), None);
    }
}
