//! Tiles and images: the pixel grid a render produces, its canonical bytes and hash,
//! and output files (EXR, PNG) written whole or not at all.

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// A rectangle of pixels: columns `x0 .. x0 + width`, rows `y0 .. y0 + height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Tile {
    pub x0: u32,
    pub y0: u32,
    pub width: u32,
    pub height: u32,
}

/// `W×H at (x0, y0)`, for messages.
impl std::fmt::Display for Tile {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{}×{} at ({}, {})", self.width, self.height, self.x0, self.y0)
    }
}

impl Tile {
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// How many tiles [`Tile::grid`] makes, without making them: a count to check
    /// before a grid read from a file is built.
    pub fn grid_len(width: u32, height: u32, size: u32) -> u64 {
        let size = size.max(1) as u64;
        (width as u64).div_ceil(size) * (height as u64).div_ceil(size)
    }

    /// Split a `width × height` image into tiles of `size × size` (smaller at the right
    /// and bottom edges), row by row.
    pub fn grid(width: u32, height: u32, size: u32) -> Vec<Tile> {
        let size = size.max(1);
        let mut tiles = Vec::new();
        for y0 in (0..height).step_by(size as usize) {
            for x0 in (0..width).step_by(size as usize) {
                tiles.push(Tile {
                    x0,
                    y0,
                    width: size.min(width - x0),
                    height: size.min(height - y0),
                });
            }
        }
        tiles
    }
}

/// One rendered pixel, as stored: linear RGB radiance, alpha (MODEL.md §7) and the
/// quadrature's error bound (largest channel, radiance units).
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct Pixel {
    pub rgba: [f32; 4],
    pub error: f32,
}

impl Pixel {
    /// Store a pixel computed in f64: the radiance and alpha rounded to f32, and the
    /// error bound rounded *up* to f32 with the f32 rounding of the radiance added to it
    /// (docs/MODEL.md §9.6), so that the stored bound covers the stored value.
    ///
    /// The bound's lowest mantissa bit says how it was obtained: even for a proven
    /// bound, odd where part of it rests on an estimate (rounding up to the next f32 of
    /// the right parity moves it by at most two f32 steps, and never down). The wire
    /// format and the canonical bytes carry it unchanged. [`Pixel::bound_is_estimated`]
    /// reads it back.
    pub fn from_f64(rgb: [f64; 3], alpha: f64, error: f64, estimated: bool) -> Pixel {
        let rgba = [rgb[0] as f32, rgb[1] as f32, rgb[2] as f32, alpha as f32];
        let mut e = error;
        for c in 0..3 {
            e += (rgb[c] - rgba[c] as f64).abs();
        }
        // The additions above, rounded up.
        e *= 1.0 + 8.0 * f64::EPSILON;
        let mut f = e as f32;
        if (f as f64) < e {
            f = f.next_up();
        }
        if !f.is_finite() {
            f = f32::INFINITY;
        } else if (f.to_bits() & 1 == 1) != estimated {
            f = f.next_up();
        }
        Pixel { rgba, error: f }
    }

    /// Whether the stored error bound rests on an estimate (see [`Pixel::from_f64`]).
    pub fn bound_is_estimated(&self) -> bool {
        self.error.is_finite() && self.error.to_bits() & 1 == 1
    }
}

/// A rendered tile: pixels row by row.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileImage {
    pub tile: Tile,
    pub pixels: Vec<Pixel>,
}

impl TileImage {
    /// The canonical bytes: the tile rectangle, then for each pixel row by row its R, G,
    /// B, A and error as little-endian f32. Hashes are over exactly these bytes.
    pub fn canonical_bytes(&self) -> Vec<u8> {
        canonical_bytes(&self.tile, &self.pixels)
    }

    /// BLAKE3 of [`TileImage::canonical_bytes`].
    pub fn hash(&self) -> blake3::Hash {
        blake3::hash(&self.canonical_bytes())
    }
}

/// The canonical bytes of `pixels` covering `tile` (see [`TileImage::canonical_bytes`]).
fn canonical_bytes(tile: &Tile, pixels: &[Pixel]) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + pixels.len() * 20);
    for v in [tile.x0, tile.y0, tile.width, tile.height] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for p in pixels {
        for c in p.rgba.iter().chain([&p.error]) {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out
}

/// Check the pixels of canonical tile bytes (after the 16 bytes of the rectangle) for
/// values no render makes: a radiance or alpha that is not finite, an alpha outside
/// `[0, 1]` (`1 − T` of transmittances in `[0, 1]`, MODEL.md §7), an error bound that is
/// negative or NaN (an overflowed bound is `+∞`, which claims nothing). A result from a
/// worker holding such a pixel is malformed, whatever its hash. The error names the
/// first such pixel.
pub fn check_canonical_pixels(bytes: &[u8]) -> Result<(), String> {
    let pixels = bytes.get(16..).unwrap_or_default();
    for (n, p) in pixels.chunks_exact(20).enumerate() {
        let v = |i: usize| f32::from_le_bytes(p[4 * i..4 * i + 4].try_into().expect("4 bytes"));
        let (rgb, alpha, error) = ([v(0), v(1), v(2)], v(3), v(4));
        if !rgb.iter().all(|c| c.is_finite()) {
            return Err(format!("pixel {n} has radiance {rgb:?}, not finite"));
        }
        if !(0.0..=1.0).contains(&alpha) {
            return Err(format!("pixel {n} has alpha {alpha}, outside [0, 1]"));
        }
        if !(error >= 0.0) {
            return Err(format!(
                "pixel {n} has error bound {error}, which is never negative or NaN"
            ));
        }
    }
    Ok(())
}

/// A whole image, assembled from tiles.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<Pixel>,
}

/// Where an output file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
}

impl Image {
    pub fn new(width: u32, height: u32) -> Image {
        Image {
            width,
            height,
            pixels: vec![Pixel::default(); width as usize * height as usize],
        }
    }

    /// Copy a tile's pixels into place.
    pub fn insert(&mut self, t: &TileImage) {
        for row in 0..t.tile.height {
            let src = row as usize * t.tile.width as usize;
            let dst = (t.tile.y0 + row) as usize * self.width as usize + t.tile.x0 as usize;
            self.pixels[dst..dst + t.tile.width as usize].copy_from_slice(&t.pixels[src..src + t.tile.width as usize]);
        }
    }

    /// BLAKE3 over the whole image's canonical bytes (as one tile covering it).
    pub fn hash(&self) -> blake3::Hash {
        let whole = Tile {
            x0: 0,
            y0: 0,
            width: self.width,
            height: self.height,
        };
        blake3::hash(&canonical_bytes(&whole, &self.pixels))
    }

    /// How many pixels have a bound that rests on an estimate rather than a proof
    /// ([`Pixel::bound_is_estimated`], docs/MODEL.md §9.6).
    pub fn estimated_count(&self) -> usize {
        self.pixels.iter().filter(|p| p.bound_is_estimated()).count()
    }

    /// Largest per-pixel error bound.
    pub fn max_error(&self) -> f32 {
        self.pixels.iter().map(|p| p.error).fold(0.0, f32::max)
    }

    /// Write RGBA f32 linear OpenEXR with a fifth channel `error` (the per-pixel error
    /// bound), atomically: a temporary file beside `path`, then a rename, so an
    /// interrupted run never leaves a half-written image. The file's bytes are a
    /// function of the pixels alone, and it holds everything in the canonical bytes, so
    /// `kugel verify` can recompute every tile hash from the file ([`Image::read_exr`]).
    pub fn write_exr(&self, path: &Path) -> Result<(), OutputError> {
        use exr::prelude::*;
        let w = self.width as usize;
        write_atomically(path, |tmp| {
            let channels = SpecificChannels::build()
                .with_channel("R")
                .with_channel("G")
                .with_channel("B")
                .with_channel("A")
                .with_channel("error")
                .with_pixel_fn(|Vec2(x, y): Vec2<usize>| {
                    let p = &self.pixels[y * w + x];
                    (p.rgba[0], p.rgba[1], p.rgba[2], p.rgba[3], p.error)
                });
            // Compress and write block by block in order: parallel compression writes
            // blocks as they finish, so the file's bytes would vary from run to run
            // although its pixels do not. The same image gives the same file.
            exr::image::Image::from_channels((w, self.height as usize), channels)
                .write()
                .non_parallel()
                .to_file(tmp)
                .map_err(|e| e.to_string())
        })
    }

    /// Read an image written by [`Image::write_exr`]: f32 channels R, G, B, A and
    /// `error`, exactly as written.
    pub fn read_exr(path: &Path) -> std::result::Result<Image, String> {
        use exr::prelude::*;
        let name = path.display();
        let img = read()
            .no_deep_data()
            .largest_resolution_level()
            .all_channels()
            .first_valid_layer()
            .all_attributes()
            .from_file(path)
            .map_err(|e| format!("{name}: cannot read the image: {e}"))?;
        let size = img.layer_data.size;
        let (width, height) = (
            u32::try_from(size.0).map_err(|_| format!("{name}: image too wide"))?,
            u32::try_from(size.1).map_err(|_| format!("{name}: image too tall"))?,
        );
        let n = size.0.checked_mul(size.1).ok_or(format!("{name}: image too large"))?;
        let channel = |want: &str| -> std::result::Result<&Vec<f32>, String> {
            let c = img
                .layer_data
                .channel_data
                .list
                .iter()
                .find(|c| c.name.to_string() == want)
                .ok_or(format!("{name}: no channel {want:?} (not written by kugel)"))?;
            match &c.sample_data {
                FlatSamples::F32(v) if v.len() == n => Ok(v),
                _ => Err(format!("{name}: channel {want:?} is not {n} f32 samples")),
            }
        };
        let (r, g, b, a, e) = (
            channel("R")?,
            channel("G")?,
            channel("B")?,
            channel("A")?,
            channel("error")?,
        );
        let pixels = (0..n)
            .map(|i| Pixel {
                rgba: [r[i], g[i], b[i], a[i]],
                error: e[i],
            })
            .collect();
        Ok(self::Image { width, height, pixels })
    }

    /// The pixels of `tile` as a tile image.
    pub fn tile(&self, tile: &Tile) -> TileImage {
        let mut pixels = Vec::with_capacity(tile.pixel_count());
        for row in 0..tile.height {
            let at = (tile.y0 + row) as usize * self.width as usize + tile.x0 as usize;
            pixels.extend_from_slice(&self.pixels[at..at + tile.width as usize]);
        }
        TileImage { tile: *tile, pixels }
    }

    /// Write an 8-bit sRGB PNG preview, atomically: radiance clamped to `[0, 1]`, then
    /// the sRGB transfer function. Opaque RGB: the radiance already contains the
    /// background `I_B`, so compositing it again with alpha would count it twice.
    pub fn write_png(&self, path: &Path) -> Result<(), OutputError> {
        let bytes: Vec<u8> = self
            .pixels
            .iter()
            .flat_map(|p| [srgb8(p.rgba[0]), srgb8(p.rgba[1]), srgb8(p.rgba[2])])
            .collect();
        write_atomically(path, |tmp| {
            let file = std::fs::File::create(tmp).map_err(|e| e.to_string())?;
            let mut enc = png::Encoder::new(std::io::BufWriter::new(file), self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
            let mut w = enc.write_header().map_err(|e| e.to_string())?;
            w.write_image_data(&bytes).map_err(|e| e.to_string())?;
            w.finish().map_err(|e| e.to_string())
        })
    }
}

/// The sRGB transfer function (IEC 61966-2-1) of a linear value, to 8 bits.
pub fn srgb8(linear: f32) -> u8 {
    let v = (linear as f64).clamp(0.0, 1.0);
    let s = if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * libm::pow(v, 1.0 / 2.4) - 0.055
    };
    (s * 255.0).round() as u8
}

/// The folder a file written to `path` goes in (`.` for a bare file name): where
/// [`write_atomically`] makes its temporary file.
pub fn output_folder(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// What stands at an output path that [`write_atomically`] must not replace.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InTheWay {
    Folder,
    /// A device node, FIFO or socket.
    Special,
}

/// Whether something other than an ordinary file (or a link to one) is at `path`: the
/// rename would replace a device node, FIFO or socket with a file, and fails on a folder
/// only after the whole image is encoded.
pub fn in_the_way(path: &Path) -> Option<InTheWay> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_dir() => Some(InTheWay::Folder),
        Ok(m) if !m.is_file() => Some(InTheWay::Special),
        _ => None,
    }
}

/// Run `write` against a temporary path in `path`'s folder, fsync it, then rename it to
/// `path`. On any error the temporary file is removed and `path` is left untouched.
pub fn write_atomically(path: &Path, write: impl FnOnce(&Path) -> Result<(), String>) -> Result<(), OutputError> {
    let err = |message: String| OutputError::Write {
        path: path.display().to_string(),
        message,
    };
    match in_the_way(path) {
        Some(InTheWay::Folder) => return Err(err("it is a folder; give a file path".to_owned())),
        Some(InTheWay::Special) => {
            return Err(err(
                "it exists and is not an ordinary file (a device, FIFO or socket); choose another path".to_owned(),
            ))
        }
        None => {}
    }
    let dir = output_folder(path);
    let tmp = tempfile::Builder::new()
        .prefix(".kugel-")
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| err(format!("cannot create a temporary file in {}: {e}", dir.display())))?;
    write(tmp.path()).map_err(&err)?;
    // Temporary files are created private (0600); an image is an ordinary file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o644)).map_err(|e| err(e.to_string()))?;
    }
    std::fs::File::open(tmp.path())
        .and_then(|f| f.sync_all())
        .map_err(|e| err(e.to_string()))?;
    tmp.persist(path).map_err(|e| err(e.error.to_string()))?;
    Ok(())
}

/// Write bytes to `path` atomically (see [`write_atomically`]).
pub fn write_bytes_atomically(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    write_atomically(path, |tmp| {
        let mut f = std::fs::File::create(tmp).map_err(|e| e.to_string())?;
        f.write_all(bytes).map_err(|e| e.to_string())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_len_counts_the_grid() {
        for (w, h, s) in [
            (70, 33, 32),
            (1, 1, 32),
            (64, 64, 32),
            (65, 1, 64),
            (0, 5, 8),
            (9, 9, 0),
        ] {
            assert_eq!(Tile::grid_len(w, h, s), Tile::grid(w, h, s).len() as u64, "{w}x{h}/{s}");
        }
        assert_eq!(Tile::grid_len(u32::MAX, u32::MAX, 1), (u32::MAX as u64).pow(2));
    }

    #[test]
    fn impossible_pixels_are_named() {
        let tile = Tile {
            x0: 0,
            y0: 0,
            width: 2,
            height: 1,
        };
        let good = Pixel::from_f64([0.5, 0.25, 1.0], 1.0, 1e-5, true);
        let bytes = |p: Pixel| canonical_bytes(&tile, &[good, p]);
        assert_eq!(check_canonical_pixels(&bytes(good)), Ok(()));
        // An overflowed bound claims nothing: allowed.
        let unbounded = Pixel {
            error: f32::INFINITY,
            ..good
        };
        assert_eq!(check_canonical_pixels(&bytes(unbounded)), Ok(()));
        for (bad, what) in [
            ([f32::NAN, 0.0, 0.0, 1.0, 0.0], "radiance"),
            ([0.0, f32::INFINITY, 0.0, 1.0, 0.0], "radiance"),
            ([0.0, 0.0, 0.0, 7.0, 0.0], "alpha 7"),
            ([0.0, 0.0, 0.0, f32::NAN, 0.0], "alpha NaN"),
            ([0.0, 0.0, 0.0, 0.5, -1.0], "error bound -1"),
            ([0.0, 0.0, 0.0, 0.5, f32::NAN], "error bound NaN"),
        ] {
            let p = Pixel {
                rgba: [bad[0], bad[1], bad[2], bad[3]],
                error: bad[4],
            };
            let e = check_canonical_pixels(&bytes(p)).unwrap_err();
            assert!(e.starts_with("pixel 1 ") && e.contains(what), "{e}");
        }
    }

    #[test]
    fn grid_covers_the_image_once() {
        let tiles = Tile::grid(70, 33, 32);
        assert_eq!(tiles.len(), 3 * 2);
        let total: usize = tiles.iter().map(|t| t.pixel_count()).sum();
        assert_eq!(total, 70 * 33);
        assert_eq!(
            tiles[2],
            Tile {
                x0: 64,
                y0: 0,
                width: 6,
                height: 32
            }
        );
    }

    #[test]
    fn srgb_endpoints() {
        assert_eq!(srgb8(0.0), 0);
        assert_eq!(srgb8(1.0), 255);
        assert_eq!(srgb8(0.5), 188);
    }

    #[test]
    fn exr_files_are_byte_identical_for_identical_images() {
        let dir = tempfile::tempdir().unwrap();
        let mut im = Image::new(97, 61);
        for (k, p) in im.pixels.iter_mut().enumerate() {
            let v = (k as f32 * 0.37).sin().abs();
            p.rgba = [v, 1.0 - v, v * v, 0.5];
        }
        let (a, b) = (dir.path().join("a.exr"), dir.path().join("b.exr"));
        im.write_exr(&a).unwrap();
        for _ in 0..3 {
            im.write_exr(&b).unwrap();
            assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        }
    }

    #[cfg(unix)]
    #[test]
    fn written_files_are_readable_by_others() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.bin");
        write_bytes_atomically(&path, b"abc").unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o644);
    }

    #[test]
    fn failed_write_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.exr");
        let r = write_atomically(&path, |_| Err("boom".into()));
        assert!(r.is_err());
        assert!(!path.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn only_ordinary_files_are_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let e = write_bytes_atomically(dir.path(), b"x").unwrap_err().to_string();
        assert!(e.contains("is a folder"), "{e}");
        #[cfg(unix)]
        {
            let e = write_bytes_atomically(Path::new("/dev/null"), b"x")
                .unwrap_err()
                .to_string();
            assert!(e.contains("not an ordinary file"), "{e}");
            assert!(
                !std::fs::metadata("/dev/null").unwrap().is_file(),
                "the device is still there"
            );
        }
        let file = dir.path().join("a.txt");
        write_bytes_atomically(&file, b"one").unwrap();
        write_bytes_atomically(&file, b"two").unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), b"two");
    }
}
