//! Entry points for programs that embed the renderer (the Python package, the `kugel`
//! command): a whole-image render that a caller can cancel between tiles, and the record
//! `kugel probe` prints for one pixel.
//!
//! Both call the functions `kugel render --in-process` and `kugel probe` call
//! ([`render_tile`], [`render_pixel`]), so the pixels, the image hash and the probe's
//! numbers are the same whoever calls them (MODEL.md §8).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::image::{Image, Tile};
use crate::render::{render_pixel, render_tile, PreparedScene, Rules, Scratch};
use crate::settings::RenderSettings;

/// Render the whole image in tiles of `tile_size` on the current rayon pool, calling
/// `on_tile` after each tile. Once `cancel` is set, no further tile starts and the result
/// is `None`; tiles already running finish first (a tile is the unit of work, so a
/// cancel takes effect within one tile's time).
pub fn render_image_cancellable(
    prepared: &PreparedScene,
    settings: &RenderSettings,
    tile_size: u32,
    cancel: &AtomicBool,
    on_tile: &(dyn Fn() + Sync),
) -> Option<Image> {
    use rayon::prelude::*;
    let tiles = Tile::grid(prepared.width, prepared.height, tile_size.max(1));
    let results: Vec<_> = tiles
        .par_iter()
        .map(|&t| {
            if cancel.load(Ordering::Relaxed) {
                return None;
            }
            let r = render_tile(prepared, settings, t);
            on_tile();
            Some(r)
        })
        .collect();
    let mut image = Image::new(prepared.width, prepared.height);
    for t in results {
        image.insert(&t?);
    }
    Some(image)
}

/// One pixel as `kugel probe` prints it: f64 `rgb`, `alpha`, the error bound in radiance
/// units and divided by `L_scale`, the work done, the effects and settings, and the
/// seconds it took. `(x, y)` is column and row from the top left; outside the image is an
/// error naming the image's size.
pub fn probe_record(
    prepared: &PreparedScene,
    settings: &RenderSettings,
    x: u32,
    y: u32,
) -> Result<serde_json::Value, String> {
    if x >= prepared.width || y >= prepared.height {
        return Err(format!(
            "pixel ({x}, {y}) is outside the {}x{} image: X must be < width and Y < height",
            prepared.width, prepared.height
        ));
    }
    let rules = Rules::new(settings);
    let mut scratch = Scratch::default();
    let t0 = Instant::now();
    let p = render_pixel(prepared, settings, &rules, x, y, &mut scratch);
    let seconds = t0.elapsed().as_secs_f64();
    Ok(serde_json::json!({
        "pixel": [x, y],
        "rgb": p.rgb,
        "alpha": 1.0 - p.transmittance,
        "error_bound": p.error,
        "normalized_error_bound": p.error / prepared.l_scale.max(f64::MIN_POSITIVE),
        // "proven" or "estimated": whether the bound rests on a Gauss–Kronrod (or Gauss)
        // estimate anywhere (docs/MODEL.md §9.6).
        "bound": if p.estimated { "estimated" } else { "proven" },
        "l_scale": prepared.l_scale,
        "quadrature_intervals": p.intervals,
        "secondary_rays": p.evaluations,
        "effects": prepared.effects(settings),
        "settings": settings,
        "seconds": seconds,
    }))
}

/// An error and its causes for a command line, each once: many errors already end with
/// their cause's text (`journal X: No such file or directory`), which printing the chain
/// (`{:#}`) would repeat.
pub fn error_text(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let t = c.to_string();
        if !text.contains(&t) {
            text.push_str(": ");
            text.push_str(&t);
        }
        cause = c.source();
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::BvhPreset;
    use crate::render::render_image;
    use crate::Scene;
    use std::path::Path;

    fn prepared() -> PreparedScene {
        let text = "[image]\nwidth = 21\nheight = 13\n[camera]\neye = [0.0, 0.0, 6.0]\nlook_at = [0.0, 0.0, 0.0]\n\
                    [[light]]\nkind = \"point\"\nposition = [1.0, 2.0, 3.0]\n\
                    [[particle]]\ncenter = [0.0, 0.0, 0.0]\nradius = 1.0\ncolor = [0.9, 0.4, 0.1]\nopacity = 0.6\n\
                    [[particle]]\ncenter = [0.5, 0.3, 0.8]\nradius = 0.5\ncolor = [0.2, 0.5, 0.9]\nopacity = 1.0\n";
        let scene = Scene::from_toml_str(text, Path::new("test.toml"), Path::new(".")).unwrap();
        PreparedScene::new(scene, BvhPreset::default())
    }

    #[test]
    fn error_text_names_each_cause_once() {
        #[derive(Debug)]
        struct Outer(std::io::Error, bool);
        impl std::fmt::Display for Outer {
            fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                match self.1 {
                    true => write!(f, "journal j: {}", self.0),
                    false => write!(f, "journal j"),
                }
            }
        }
        impl std::error::Error for Outer {
            fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
                Some(&self.0)
            }
        }
        let io = || std::io::Error::other("no such file");
        assert_eq!(error_text(&Outer(io(), true)), "journal j: no such file");
        assert_eq!(error_text(&Outer(io(), false)), "journal j: no such file");
    }

    #[test]
    fn uncancelled_render_is_render_image_and_calls_back_per_tile() {
        let p = prepared();
        let s = RenderSettings::default();
        let count = std::sync::atomic::AtomicUsize::new(0);
        let image = render_image_cancellable(&p, &s, 8, &AtomicBool::new(false), &|| {
            count.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(image.hash(), render_image(&p, &s, 32).hash());
        assert_eq!(count.into_inner(), 3 * 2);
    }

    #[test]
    fn cancelled_render_returns_none() {
        let p = prepared();
        assert!(render_image_cancellable(&p, &RenderSettings::default(), 8, &AtomicBool::new(true), &|| {}).is_none());
    }

    #[test]
    fn probe_record_is_the_rendered_pixel_and_refuses_pixels_outside() {
        let p = prepared();
        let s = RenderSettings::default();
        let image = render_image(&p, &s, 32);
        let r = probe_record(&p, &s, 10, 6).unwrap();
        let px = image.pixels[6 * 21 + 10];
        assert_eq!(r["rgb"][0].as_f64().unwrap() as f32, px.rgba[0]);
        assert_eq!(r["alpha"].as_f64().unwrap() as f32, px.rgba[3]);
        assert_eq!(r["pixel"], serde_json::json!([10, 6]));
        let e = probe_record(&p, &s, 21, 0).unwrap_err();
        assert!(e.contains("outside the 21x13 image"), "{e}");
    }
}
