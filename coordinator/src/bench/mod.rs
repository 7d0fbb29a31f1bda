//! `kugel bench accuracy` and `kugel bench perf`: what accuracy costs in time.
//!
//! The accuracy report renders one scene at a ladder of settings (the seed's Riemann
//! sum, fixed Gauss–Legendre, adaptive Gauss–Kronrod, front-k) and compares each with a
//! converged reference render of the same scene (MODEL.md §6). The performance report
//! renders procedural clouds of 1k to 1M particles and reports pixels/s and rays/s.
//!
//! A whole image is rendered as `kugel render`'s tiles are, by bundles of rays
//! ([`render_block`] on 32×32 tiles, in parallel); a strided sample of pixels through
//! [`render_pixel`], the renderer's per-pixel entry point (the same bits). Each pixel's
//! [`Sample`] is kept in f64: the errors are computed from f64 values, not from the f32
//! image a normal render stores. Wall time covers building the quadrature rules and
//! rendering, not loading the scene or building the tree (reported separately).

pub mod accuracy;
pub mod args;
pub mod perf;
pub mod plot;
pub mod primary;
pub mod scenes;
pub mod ssim;
pub mod table;

use std::time::Instant;

use kugel_shared::image::{Image, Pixel, Tile};
use kugel_shared::render::{render_block, render_pixel, PreparedScene, Rules, Sample, Scratch};
use kugel_shared::settings::RenderSettings;
use rayon::prelude::*;

pub use self::accuracy::{plots_from_csv, run_accuracy, AccuracyOptions};
pub use self::perf::{candidate_stats, run_perf, CandidateStats, PerfOptions};
pub use self::primary::{run_primary, PrimaryOptions};

/// A render kept in f64: one [`Sample`] per pixel, row by row, and its wall time.
pub struct Render {
    pub width: u32,
    pub height: u32,
    pub samples: Vec<Sample>,
    pub seconds: f64,
}

/// Render every pixel as `kugel render` does, timed: [`render_blocks`].
pub fn render_samples(scene: &PreparedScene, settings: &RenderSettings) -> Render {
    let start = Instant::now();
    let rules = Rules::new(settings);
    let samples = render_blocks(scene, settings, &rules);
    Render {
        width: scene.width,
        height: scene.height,
        samples,
        seconds: start.elapsed().as_secs_f64(),
    }
}

/// Every pixel, row by row, rendered by [`render_block`] on 32×32 tiles in parallel on
/// the current rayon pool, as `kugel render`'s tiles are (`render_tile`).
pub fn render_blocks(scene: &PreparedScene, settings: &RenderSettings, rules: &Rules) -> Vec<Sample> {
    let tiles = Tile::grid(scene.width, scene.height, 32);
    let parts: Vec<Vec<Sample>> = tiles
        .par_iter()
        .map_init(Scratch::default, |sc, t| {
            let mut out = Vec::new();
            render_block(scene, settings, rules, (t.x0, t.y0, t.width, t.height), sc, &mut out);
            out
        })
        .collect();
    let mut all = vec![Sample::default(); (scene.width * scene.height) as usize];
    for (t, part) in tiles.iter().zip(parts) {
        for (k, v) in part.into_iter().enumerate() {
            let (x, y) = (t.x0 + k as u32 % t.width, t.y0 + k as u32 / t.width);
            all[(y * scene.width + x) as usize] = v;
        }
    }
    all
}

/// Render only every `stride`-th pixel in each axis (the pixel at offset `stride / 2`
/// of each `stride × stride` block), timed: a uniform sample of a large image's pixels
/// whose cost, times `stride²`, estimates the full render's. Stride 1 is the whole
/// image, rendered as [`render_samples`] renders it.
pub fn render_strided(scene: &PreparedScene, settings: &RenderSettings, stride: u32) -> Render {
    let stride = stride.max(1);
    if stride == 1 {
        return render_samples(scene, settings);
    }
    let xs: Vec<u32> = (stride / 2..scene.width).step_by(stride as usize).collect();
    let ys: Vec<u32> = (stride / 2..scene.height).step_by(stride as usize).collect();
    let start = Instant::now();
    let rules = Rules::new(settings);
    let rows: Vec<Vec<Sample>> = ys
        .par_iter()
        .map_init(Scratch::default, |sc, &j| {
            xs.iter()
                .map(|&i| render_pixel(scene, settings, &rules, i, j, sc))
                .collect()
        })
        .collect();
    let seconds = start.elapsed().as_secs_f64();
    Render {
        width: xs.len() as u32,
        height: ys.len() as u32,
        samples: rows.into_iter().flatten().collect(),
        seconds,
    }
}

impl Render {
    /// The render as the f32 image a normal render would store.
    pub fn to_image(&self) -> Image {
        Image {
            width: self.width,
            height: self.height,
            pixels: self
                .samples
                .iter()
                .map(|s| Pixel {
                    rgba: [
                        s.rgb[0] as f32,
                        s.rgb[1] as f32,
                        s.rgb[2] as f32,
                        (1.0 - s.transmittance) as f32,
                    ],
                    error: s.error as f32,
                })
                .collect(),
        }
    }

    fn evaluations(&self) -> u64 {
        self.samples.iter().map(|s| s.evaluations as u64).sum()
    }

    fn intervals(&self) -> u64 {
        self.samples.iter().map(|s| s.intervals as u64).sum()
    }
}

/// The display encoding SSIM is computed on: linear radiance clamped to `[0, 1]`, then
/// the sRGB transfer function (IEC 61966-2-1), kept as a real number (not quantised).
pub fn tone_map(linear: f64) -> f64 {
    let v = linear.clamp(0.0, 1.0);
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tone_map_is_the_srgb_curve() {
        assert_eq!(tone_map(-1.0), 0.0);
        assert!((tone_map(2.0) - 1.0).abs() < 1e-15);
        assert!((tone_map(0.5) * 255.0 - 187.5).abs() < 0.5);
        assert!((tone_map(0.002) - 0.02584).abs() < 1e-12);
    }
}
