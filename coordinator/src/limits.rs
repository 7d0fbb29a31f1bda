//! Limits checked before a distributed job starts, so that a job that cannot finish
//! fails at once with the value to change, not hours later.
//!
//! - the image (20 bytes a pixel: RGBA and the error bound, f32) against the memory
//!   available, since the coordinator holds it and writes it out at the end;
//! - the tile size against the frame limit, since every tile's result is one frame;
//! - the journal's disk space against the records the job will write;
//! - (particle counts against the renderer's u32 sphere index are checked by
//!   `scene_source::scan` and `Scene::load`.)

use std::path::Path;

use anyhow::{bail, Result};

/// Bytes the coordinator needs per pixel: the image (20) and the EXR encoder's copy of
/// it at the end (16 for RGBA f32, the error channel is not written) plus the PNG's 4.
pub const COORDINATOR_BYTES_PER_PIXEL: u64 = 20 + 16 + 4;
/// Bytes of a tile's result frame besides its pixels: the rectangle, the job id, index,
/// hash and the message's framing.
pub const TILE_FRAME_OVERHEAD: u64 = 16 + 16 + 5 + 32 + 10 + 8;

/// The memory this system can still give us (`MemAvailable` of `/proc/meminfo`), if known.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Refuse an image whose pixels do not fit the memory available.
pub fn check_image_memory(width: u32, height: u32) -> Result<()> {
    check_image_memory_against(width, height, available_memory())
}

fn check_image_memory_against(width: u32, height: u32, available: Option<u64>) -> Result<()> {
    // Saturating: (2^32 − 1)² pixels times 40 bytes is past u64.
    let need = (width as u64 * height as u64).saturating_mul(COORDINATOR_BYTES_PER_PIXEL);
    if let Some(avail) = available {
        if need > avail {
            bail!(
                "[image] {width} x {height} needs {:.1} GiB in the process that assembles it ({COORDINATOR_BYTES_PER_PIXEL} bytes a pixel: the image and its EXR/PNG encoding), but only {:.1} GiB of memory is available; render a smaller image (or in parts with a smaller [image] and a shifted camera)",
                need as f64 / (1u64 << 30) as f64,
                avail as f64 / (1u64 << 30) as f64
            );
        }
    }
    Ok(())
}

/// Refuse a tile size whose results would not fit one frame of `max_frame` bytes.
pub fn check_tile_frame(tile_size: u32, max_frame: u32) -> Result<()> {
    let bytes = 20 * tile_size as u64 * tile_size as u64 + TILE_FRAME_OVERHEAD;
    if bytes > max_frame as u64 {
        let largest = (((max_frame as u64).saturating_sub(TILE_FRAME_OVERHEAD)) as f64 / 20.0).sqrt() as u64;
        bail!(
            "--tile-size {tile_size}: a tile's result would be {bytes} bytes, more than the frame limit of {max_frame} bytes; use --tile-size {largest} or less"
        );
    }
    Ok(())
}

/// The space free to us on the file system holding `dir` (or its nearest existing
/// ancestor, for a journal directory not yet created).
pub fn available_space(dir: &Path) -> Option<u64> {
    let mut d = std::path::absolute(dir).ok()?;
    while !d.exists() {
        d = d.parent()?.to_owned();
    }
    #[cfg(unix)]
    {
        let st = rustix::fs::statvfs(&d).ok()?;
        Some(st.f_bavail.saturating_mul(st.f_frsize))
    }
    #[cfg(not(unix))]
    {
        None
    }
}

/// Refuse a journal directory without room for the job's records (less what an existing
/// journal of the job already holds).
pub fn check_journal_space(dir: &Path, tiles: &[kugel_shared::image::Tile], verify_fraction: f64) -> Result<()> {
    let need = crate::journal::journal_bytes(tiles, verify_fraction);
    let have = std::fs::metadata(dir.join(crate::journal::JOURNAL_FILE))
        .map(|m| m.len())
        .unwrap_or(0);
    if let Some(free) = available_space(dir) {
        if need.saturating_sub(have) > free {
            bail!(
                "journal {}: the job's tiles need up to {:.1} MiB of journal, but the file system has {:.1} MiB free; free some space or choose another --journal directory",
                dir.display(),
                need as f64 / (1u64 << 20) as f64,
                free as f64 / (1u64 << 20) as f64
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_limit_names_its_value() {
        let e = check_image_memory_against(100_000, 100_000, Some(1 << 30))
            .unwrap_err()
            .to_string();
        assert!(e.contains("100000 x 100000") && e.contains("1.0 GiB"), "{e}");
        check_image_memory_against(1920, 1080, Some(1 << 30)).unwrap();
        // The product of the largest sizes does not wrap around to something small.
        assert!(check_image_memory_against(u32::MAX, u32::MAX, Some(u64::MAX - 1)).is_err());
        let e = check_tile_frame(8000, 1 << 30).unwrap_err().to_string();
        assert!(e.contains("--tile-size 8000") && e.contains("--tile-size 7327"), "{e}");
        check_tile_frame(7327, 1 << 30).unwrap();
        check_tile_frame(32, 1 << 16).unwrap();
        assert!(check_tile_frame(64, 1 << 16).is_err());
        let dir = tempfile::tempdir().unwrap();
        assert!(available_space(&dir.path().join("not/yet")).is_some());
        let huge = vec![
            kugel_shared::image::Tile {
                x0: 0,
                y0: 0,
                width: u32::MAX,
                height: u32::MAX,
            };
            4
        ];
        let e = check_journal_space(dir.path(), &huge, 0.0).unwrap_err().to_string();
        assert!(e.contains("journal") && e.contains("MiB free"), "{e}");
    }
}
