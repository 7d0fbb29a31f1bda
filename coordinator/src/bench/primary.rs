//! `kugel bench primary`: what the primary rays cost on a scene file, with and without
//! early exit (render/primary.rs), side by side in one run, and what the tree costs to
//! build (docs/PERFORMANCE-14.md, "Issue 14: primary rays").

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
    /// Also render ray by ray with early exit off (the walk before issue 14).
    pub exhaustive: bool,
    /// Tree presets to time builds of (none: skip).
    pub build_presets: Vec<BvhPreset>,
}

/// Render every pixel: ray by ray with [`render_pixel`], or by bundles as `kugel
/// render` does ([`super::render_blocks`]).
fn render(p: &PreparedScene, s: &RenderSettings, rules: &Rules, bundles: bool) -> (Vec<Sample>, f64) {
    let start = Instant::now();
    if bundles {
        let all = super::render_blocks(p, s, rules);
        return (all, start.elapsed().as_secs_f64());
    }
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
    let t = Instant::now();
    let mut scene = Scene::load(&o.scene).with_context(|| format!("loading {}", o.scene.display()))?;
    writeln!(
        log,
        "loaded {} particles in {:.3} s (scene file and particle files)",
        scene.particles.len(),
        t.elapsed().as_secs_f64()
    )?;
    if let Some(s) = o.samples_per_axis {
        scene.image.samples_per_axis = s;
    }
    let mut settings = RenderSettings::default();
    if let Some(k) = o.front_k {
        settings.front_k = FrontK::First(k);
    }
    let t = Instant::now();
    let p = PreparedScene::new(scene.clone(), BvhPreset::Fast);
    let prepared = t.elapsed().as_secs_f64();
    let t = Instant::now();
    p.ready_for(&settings);
    writeln!(
        log,
        "prepared {} spheres in {prepared:.3} s (σ, tree); light grids: {}",
        p.spheres.len(),
        match p.built_light_grids() {
            Some(g) => format!("{} in {:.3} s", g.iter().flatten().count(), t.elapsed().as_secs_f64()),
            None => "none (the closed form does not use them)".to_owned(),
        }
    )?;
    let on = Rules::new(&settings);
    let mut off = Rules::new(&settings);
    off.early_exit = false;
    let px = (p.width * p.height) as f64;
    let mut first: Option<Vec<Sample>> = None;
    let mut identical = true;
    for r in 0..o.repeats.max(1) {
        let mut modes = vec![("bundles", &on, true), ("single-ray", &on, false)];
        if o.exhaustive {
            modes.push(("exhaustive", &off, false));
        }
        for (name, rules, bundles) in modes {
            let (samples, secs) = render(&p, &settings, rules, bundles);
            let max_err = samples.iter().map(|s| s.error).fold(0.0, f64::max);
            let mut worst = 0.0f64;
            if let Some(f) = &first {
                if name == "single-ray" && samples != *f {
                    identical = false;
                }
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
    // Each preset: the tree alone, the whole preparation, and a render with that tree.
    drop(p);
    for &preset in &o.build_presets {
        let t = Instant::now();
        let p = PreparedScene::new(scene.clone(), preset);
        let prep = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let bvh = Bvh::build(&p.spheres, preset);
        let build = t.elapsed().as_secs_f64();
        let (_, secs) = render(&p, &settings, &on, false);
        writeln!(
            log,
            "tree {preset:?}: build {build:.3} s, {} nodes over {} sphere(s) a primitive; whole preparation {prep:.3} s; render {secs:.3} s",
            bvh.node_count(),
            bvh.cluster()
        )?;
    }
    anyhow::ensure!(identical, "bundles and single rays gave different samples");
    Ok(())
}
