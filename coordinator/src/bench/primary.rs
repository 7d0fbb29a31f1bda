//! `kugel bench primary`: what the primary rays cost on a scene file, with and without
//! early exit (render/primary.rs), side by side in one run, and what the tree costs to
//! build (docs/PERFORMANCE.md, "Issue 14: primary rays").

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use kugel_shared::bvh::{Bvh, BvhPreset};
use kugel_shared::render::{render_pixel, PreparedScene, Rules, Sample, Scratch};
use kugel_shared::scene::Scene;
use kugel_shared::settings::{FrontK, RenderSettings};
use rayon::prelude::*;

/// What `bench primary` renders.
#[derive(Clone, Debug)]
pub struct PrimaryOptions {
    pub scene: PathBuf,
    /// `front_k = 0`: the closed form.
    pub front_k: Option<u64>,
    pub samples_per_axis: Option<u32>,
    /// Renders of each mode, alternating, to see the noise.
    pub repeats: usize,
    /// Also render with early exit off.
    pub exhaustive: bool,
    /// Tree presets to time builds of (none: skip).
    pub build_presets: Vec<BvhPreset>,
}

fn render(p: &PreparedScene, s: &RenderSettings, rules: &Rules) -> (Vec<Sample>, f64) {
    let start = Instant::now();
    let rows: Vec<Vec<Sample>> = (0..p.height)
        .into_par_iter()
        .map_init(Scratch::default, |sc, j| {
            (0..p.width).map(|i| render_pixel(p, s, rules, i, j, sc)).collect()
        })
        .collect();
    (rows.into_iter().flatten().collect(), start.elapsed().as_secs_f64())
}

/// `kugel bench primary`: one line per render and per build to `log`.
pub fn run_primary(o: &PrimaryOptions, log: &mut dyn std::io::Write) -> Result<()> {
    let mut scene = Scene::load(&o.scene).with_context(|| format!("loading {}", o.scene.display()))?;
    if let Some(s) = o.samples_per_axis {
        scene.image.samples_per_axis = s;
    }
    let mut settings = RenderSettings::default();
    if let Some(k) = o.front_k {
        settings.front_k = FrontK::First(k);
    }
    let t = Instant::now();
    let p = PreparedScene::new(scene, BvhPreset::Fast);
    writeln!(
        log,
        "prepared {} spheres in {:.3} s (tree, light grids, σ)",
        p.spheres.len(),
        t.elapsed().as_secs_f64()
    )?;
    for &preset in &o.build_presets {
        let t = Instant::now();
        let bvh = Bvh::build(&p.spheres, preset);
        writeln!(
            log,
            "tree {preset:?}: {:.3} s, {} nodes",
            t.elapsed().as_secs_f64(),
            bvh.node_count()
        )?;
    }
    let on = Rules::new(&settings);
    let mut off = Rules::new(&settings);
    off.early_exit = false;
    let px = (p.width * p.height) as f64;
    let mut first: Option<Vec<Sample>> = None;
    for r in 0..o.repeats.max(1) {
        let mut modes = vec![("early-exit", &on)];
        if o.exhaustive {
            modes.push(("exhaustive", &off));
        }
        for (name, rules) in modes {
            let (samples, secs) = render(&p, &settings, rules);
            let max_err = samples.iter().map(|s| s.error).fold(0.0, f64::max);
            let mut worst = 0.0f64;
            if let Some(f) = &first {
                for (a, b) in samples.iter().zip(f) {
                    let d = (0..3).map(|c| (a.rgb[c] - b.rgb[c]).abs()).fold(0.0, f64::max);
                    worst = worst.max(d / (a.error + b.error).max(f64::MIN_POSITIVE));
                }
            }
            writeln!(
                log,
                "run {r} {name}: {}x{} x {} samples in {secs:.3} s, {:.0} pixels/s, max bound {max_err:.3e}, \
                 largest difference from the first render / sum of bounds {worst:.3}",
                p.width,
                p.height,
                p.camera.samples_per_axis().pow(2),
                px / secs
            )?;
            if first.is_none() {
                first = Some(samples);
            }
        }
    }
    Ok(())
}
