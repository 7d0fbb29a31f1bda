//! `kugel bench accuracy` and `kugel bench perf`: what accuracy costs in time.
//!
//! The accuracy report renders one scene at a ladder of settings (the seed's Riemann
//! sum, fixed Gauss–Legendre, adaptive Gauss–Kronrod, front-k) and compares each with a
//! converged reference render of the same scene (MODEL.md §6). The performance report
//! renders procedural clouds of 1k to 1M particles and reports pixels/s and rays/s.
//!
//! Every render here goes through [`render_pixel`], the renderer's own per-pixel entry
//! point, on rayon's pool (rows in parallel), and keeps each pixel's [`Sample`] in f64:
//! the errors are computed from f64 values, not from the f32 image a normal render
//! stores. Wall time covers building the quadrature rules and rendering, not loading
//! the scene or building the tree (reported separately).

pub mod args;
pub mod plot;
pub mod scenes;
pub mod ssim;
pub mod table;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::{Image, Pixel};
use kugel_shared::render::{render_pixel, PreparedScene, Rules, Sample, Scratch};
use kugel_shared::scene::Scene;
use kugel_shared::settings::{Accuracy, FrontK, QuadratureMethod, RenderSettings};
use rayon::prelude::*;

use self::plot::Curve;
use self::ssim::{mean_ssim, Plane};
use self::table::Table;

/// A render kept in f64: one [`Sample`] per pixel, row by row, and its wall time.
pub struct Render {
    pub width: u32,
    pub height: u32,
    pub samples: Vec<Sample>,
    pub seconds: f64,
}

/// Render every pixel with [`render_pixel`] on the current rayon pool, timed.
pub fn render_samples(scene: &PreparedScene, settings: &RenderSettings) -> Render {
    let (w, h) = (scene.width, scene.height);
    let start = Instant::now();
    let rules = Rules::new(settings);
    let rows: Vec<Vec<Sample>> = (0..h)
        .into_par_iter()
        .map_init(Scratch::default, |sc, j| {
            (0..w)
                .map(|i| render_pixel(scene, settings, &rules, i, j, sc))
                .collect()
        })
        .collect();
    let seconds = start.elapsed().as_secs_f64();
    Render {
        width: w,
        height: h,
        samples: rows.into_iter().flatten().collect(),
        seconds,
    }
}

/// Render only every `stride`-th pixel in each axis (the pixel at offset `stride / 2`
/// of each `stride × stride` block), timed: a uniform sample of a large image's pixels
/// whose cost, times `stride²`, estimates the full render's.
pub fn render_strided(scene: &PreparedScene, settings: &RenderSettings, stride: u32) -> Render {
    let stride = stride.max(1);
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

/// Planes of the tone-mapped image: R', G', B' and the Rec. 709 luma
/// `Y' = 0.2126 R' + 0.7152 G' + 0.0722 B'`.
fn planes(r: &Render) -> ([Plane; 3], Plane) {
    let (w, h) = (r.width as usize, r.height as usize);
    let ch = |c: usize| Plane::new(w, h, r.samples.iter().map(|s| tone_map(s.rgb[c])).collect());
    let rgb = [ch(0), ch(1), ch(2)];
    let luma = Plane::new(
        w,
        h,
        (0..w * h)
            .map(|i| 0.2126 * rgb[0].values[i] + 0.7152 * rgb[1].values[i] + 0.0722 * rgb[2].values[i])
            .collect(),
    );
    (rgb, luma)
}

/// How one render compares with the reference.
#[derive(Clone, Debug, PartialEq)]
pub struct Comparison {
    /// `max |I − I_ref| / L_scale` over pixels and channels.
    pub max_error: f64,
    /// Root mean square of `(I − I_ref) / L_scale` over pixels and channels.
    pub rms_error: f64,
    /// The renderer's own estimate, `/ L_scale`: largest and mean over pixels.
    pub estimate_max: f64,
    pub estimate_mean: f64,
    /// Fraction of pixels whose true error (largest channel) is within the estimate
    /// plus the reference's own estimate.
    pub bounded: f64,
    /// Mean SSIM on the luma of the tone-mapped images, and the mean of the three
    /// per-channel mean SSIMs of the tone-mapped R', G', B'.
    pub ssim_luma: f64,
    pub ssim_rgb: f64,
}

pub fn compare(r: &Render, reference: &Render, l_scale: f64) -> Comparison {
    assert_eq!(r.samples.len(), reference.samples.len());
    let scale = if l_scale > 0.0 { l_scale } else { 1.0 };
    let (mut max_error, mut sq, mut est_max, mut est_sum, mut bounded) = (0.0f64, 0.0, 0.0f64, 0.0, 0usize);
    for (s, q) in r.samples.iter().zip(&reference.samples) {
        let mut px = 0.0f64;
        for c in 0..3 {
            let e = (s.rgb[c] - q.rgb[c]).abs();
            px = px.max(e);
            sq += (e / scale) * (e / scale);
        }
        max_error = max_error.max(px / scale);
        est_max = est_max.max(s.error / scale);
        est_sum += s.error / scale;
        if px <= s.error + q.error {
            bounded += 1;
        }
    }
    let n = r.samples.len() as f64;
    let (rgb_a, luma_a) = planes(r);
    let (rgb_b, luma_b) = planes(reference);
    let ssim_rgb = (0..3).map(|c| mean_ssim(&rgb_a[c], &rgb_b[c])).sum::<f64>() / 3.0;
    Comparison {
        max_error,
        rms_error: (sq / (3.0 * n)).sqrt(),
        estimate_max: est_max,
        estimate_mean: est_sum / n,
        bounded: bounded as f64 / n,
        ssim_luma: mean_ssim(&luma_a, &luma_b),
        ssim_rgb,
    }
}

/// One rung of the ladder: a method, its parameter, and the settings it renders with.
#[derive(Clone, Debug, PartialEq)]
pub struct Rung {
    pub method: &'static str,
    pub param: String,
    pub settings: RenderSettings,
}

/// What `bench accuracy` renders.
#[derive(Clone, Debug, PartialEq)]
pub struct AccuracyOptions {
    pub scene: PathBuf,
    pub out: PathBuf,
    /// Adaptive tolerance of the reference render.
    pub reference_tolerance: f64,
    pub riemann_nodes: Vec<u32>,
    pub gauss_nodes: Vec<u32>,
    pub tolerances: Vec<f64>,
    pub front_k: Vec<u64>,
    /// Adaptive tolerance of the front-k renders (their model error dominates).
    pub front_k_tolerance: f64,
    /// Override the scene's image size.
    pub size: Option<(u32, u32)>,
    /// The error at which methods are compared for speed (max normalised error).
    pub target_error: f64,
    /// The command line, recorded in the report.
    pub command: String,
}

impl AccuracyOptions {
    /// The ladder of the issue: Riemann 4…1024, Gauss 1…32, adaptive 1e-2…1e-8,
    /// front-k 0, 1, 2, 5, 10 at 1e-6, reference adaptive 1e-10.
    pub fn standard(scene: PathBuf, out: PathBuf) -> AccuracyOptions {
        AccuracyOptions {
            scene,
            out,
            reference_tolerance: 1e-10,
            riemann_nodes: vec![4, 8, 16, 32, 64, 128, 256, 512, 1024],
            gauss_nodes: vec![1, 2, 3, 4, 6, 8, 12, 16, 24, 32],
            tolerances: vec![1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8],
            front_k: vec![0, 1, 2, 5, 10],
            front_k_tolerance: 1e-6,
            size: None,
            target_error: 1e-4,
            command: String::new(),
        }
    }

    fn settings(quadrature: QuadratureMethod, nodes: u32, tolerance: f64, front_k: FrontK) -> RenderSettings {
        RenderSettings {
            accuracy: Accuracy::Reference,
            front_k,
            quadrature,
            quadrature_nodes: nodes,
            tolerance,
        }
    }

    /// The reference settings: adaptive at `reference_tolerance`, exact model.
    pub fn reference(&self) -> RenderSettings {
        Self::settings(QuadratureMethod::Adaptive, 16, self.reference_tolerance, FrontK::All)
    }

    /// The ladder in order. Riemann and Gauss rungs use the reference tolerance for
    /// the renderer's deep-ray cut-off, so their error is the rule's alone.
    pub fn ladder(&self) -> Vec<Rung> {
        let mut out = Vec::new();
        for &n in &self.riemann_nodes {
            out.push(Rung {
                method: "riemann",
                param: format!("n={n}"),
                settings: Self::settings(QuadratureMethod::Riemann, n, self.reference_tolerance, FrontK::All),
            });
        }
        for &n in &self.gauss_nodes {
            out.push(Rung {
                method: "gauss",
                param: format!("n={n}"),
                settings: Self::settings(QuadratureMethod::Gauss, n, self.reference_tolerance, FrontK::All),
            });
        }
        for &t in &self.tolerances {
            out.push(Rung {
                method: "adaptive",
                param: format!("tol={t:.0e}"),
                settings: Self::settings(QuadratureMethod::Adaptive, 16, t, FrontK::All),
            });
        }
        for &k in &self.front_k {
            out.push(Rung {
                method: "front-k",
                param: format!("k={k}"),
                settings: Self::settings(QuadratureMethod::Adaptive, 16, self.front_k_tolerance, FrontK::First(k)),
            });
        }
        out
    }
}

/// A rung's result.
pub struct RungResult {
    pub rung: Rung,
    pub seconds: f64,
    pub evaluations_per_sample: f64,
    pub comparison: Comparison,
}

/// The first rung of `method`, in ladder order, whose max error is at most `target`,
/// and the time at which the method's curve crosses `target` by log–log interpolation
/// between the rung before it and that rung.
pub fn time_to_reach(results: &[RungResult], method: &str, target: f64) -> Option<(usize, f64)> {
    time_to_reach_by(results, method, target, |c| c.max_error)
}

/// [`time_to_reach`] for any error measure of a [`Comparison`].
pub fn time_to_reach_by(
    results: &[RungResult],
    method: &str,
    target: f64,
    error: impl Fn(&Comparison) -> f64,
) -> Option<(usize, f64)> {
    let idx: Vec<usize> = (0..results.len())
        .filter(|&i| results[i].rung.method == method)
        .collect();
    let pos = idx.iter().position(|&i| error(&results[i].comparison) <= target)?;
    let i = idx[pos];
    let (t1, e1) = (results[i].seconds, error(&results[i].comparison));
    if pos == 0 || e1 <= 0.0 {
        return Some((i, t1));
    }
    let p = idx[pos - 1];
    let (t0, e0) = (results[p].seconds, error(&results[p].comparison));
    let f = (target.ln() - e0.ln()) / (e1.ln() - e0.ln());
    Some((i, (t0.ln() + f * (t1.ln() - t0.ln())).exp()))
}

/// The seed's front-k table (mean SSIM against the exact image), for the report.
pub const SEED_FRONT_K_SSIM: [(u64, f64); 4] = [(1, 77.1702), (2, 91.8247), (5, 99.9166), (10, 99.9996)];

fn sci(v: f64) -> String {
    format!("{v:.3e}")
}

/// `kugel bench accuracy`: render the ladder, write `accuracy.csv`, `accuracy.md`,
/// `accuracy.svg`, `accuracy.png` and the reference image `reference.png` into `out`.
pub fn run_accuracy(opts: &AccuracyOptions, log: &mut dyn std::io::Write) -> Result<()> {
    let mut scene = Scene::load(&opts.scene).with_context(|| format!("loading {}", opts.scene.display()))?;
    if let Some((w, h)) = opts.size {
        scene.image.width = w;
        scene.image.height = h;
    }
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let (particles, lights) = (scene.particles.len(), scene.lights.len());
    let (width, height, spp) = (scene.image.width, scene.image.height, scene.image.samples_per_axis);
    let build = Instant::now();
    let prepared = PreparedScene::new(scene, BvhPreset::Fast);
    let build_s = build.elapsed().as_secs_f64();
    let threads = rayon::current_num_threads();
    writeln!(log, "scene {}: {particles} particles, {lights} lights, {width}x{height} px, {spp}x{spp} samples, L_scale {}, {threads} threads", opts.scene.display(), prepared.l_scale)?;

    let reference_settings = opts.reference();
    let reference = render_samples(&prepared, &reference_settings);
    let samples_total = (width as u64 * height as u64 * (spp * spp) as u64) as f64;
    let reference_evals = reference.evaluations() as f64 / samples_total;
    let reference_estimate = reference.samples.iter().map(|s| s.error).fold(0.0, f64::max) / prepared.l_scale;
    writeln!(
        log,
        "reference (adaptive tol {:e}): {:.3} s, {reference_evals:.1} evaluations per sample, max estimate {reference_estimate:.3e}",
        opts.reference_tolerance, reference.seconds
    )?;

    let mut results = Vec::new();
    for rung in opts.ladder() {
        let r = render_samples(&prepared, &rung.settings);
        let comparison = compare(&r, &reference, prepared.l_scale);
        writeln!(
            log,
            "{:>9} {:>10}: {:8.3} s  max {:.3e}  rms {:.3e}  est {:.3e}  ssim {:.6}",
            rung.method,
            rung.param,
            r.seconds,
            comparison.max_error,
            comparison.rms_error,
            comparison.estimate_max,
            comparison.ssim_luma
        )?;
        results.push(RungResult {
            rung,
            seconds: r.seconds,
            evaluations_per_sample: r.evaluations() as f64 / samples_total,
            comparison,
        });
    }

    // Table.
    let mut t = Table::new(&[
        "method",
        "parameter",
        "wall_s",
        "max_error",
        "rms_error",
        "estimate_max",
        "estimate_mean",
        "bounded_fraction",
        "ssim_luma",
        "ssim_rgb",
        "evaluations_per_sample",
    ]);
    for r in &results {
        let c = &r.comparison;
        t.push(vec![
            r.rung.method.into(),
            r.rung.param.clone(),
            format!("{:.4}", r.seconds),
            sci(c.max_error),
            sci(c.rms_error),
            sci(c.estimate_max),
            sci(c.estimate_mean),
            format!("{:.4}", c.bounded),
            format!("{:.6}", c.ssim_luma),
            format!("{:.6}", c.ssim_rgb),
            format!("{:.1}", r.evaluations_per_sample),
        ]);
    }
    std::fs::write(opts.out.join("accuracy.csv"), t.to_csv())?;

    let name = opts
        .scene
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    if !plots_from_csv(&opts.out, &name)? {
        writeln!(log, "no TrueType font found: the plots have no text")?;
    }
    prepared_png(&reference, &opts.out.join("reference.png"))?;

    // Markdown report.
    let mut md = String::new();
    writeln!(md, "# Accuracy report: {}\n", opts.scene.display())?;
    if !opts.command.is_empty() {
        writeln!(md, "Command: `{}`\n", opts.command)?;
    }
    writeln!(md, "- scene: {particles} particles, {lights} lights, {width}×{height} pixels, {spp}×{spp} samples per pixel; L_scale = {}", prepared.l_scale)?;
    writeln!(
        md,
        "- machine: {threads} rayon threads; tree build {build_s:.3} s (not in the times below)"
    )?;
    writeln!(
        md,
        "- reference: adaptive Gauss–Kronrod, tolerance {:e}, exact model: {:.3} s",
        opts.reference_tolerance, reference.seconds
    )?;
    writeln!(md, "- errors: `|I − I_ref| / L_scale` per channel per pixel in f64 (max and RMS over pixels and channels); estimate: the renderer's per-pixel bound / L_scale; bounded: share of pixels whose true error ≤ estimate + the reference's estimate")?;
    writeln!(md, "- SSIM: Wang et al. 2004 (11×11 Gaussian σ = 1.5, K1 = 0.01, K2 = 0.03, L = 1) on the tone-mapped image (clamp to [0, 1], sRGB curve): `ssim_luma` on Rec. 709 luma Y', `ssim_rgb` the mean over R', G', B'")?;
    writeln!(md, "- Riemann and Gauss rungs use the reference tolerance for the deep-ray cut-off; front-k rungs use adaptive at {:e}\n", opts.front_k_tolerance)?;
    md.push_str(&t.to_markdown());
    type Measure = fn(&Comparison) -> f64;
    let measures: [(&str, Measure); 2] = [("max", |c| c.max_error), ("RMS", |c| c.rms_error)];
    for (name, measure) in measures {
        writeln!(md, "\n## Time to {name} error ≤ {:e}\n", opts.target_error)?;
        let mut reach = Table::new(&["method", "first rung reaching it", "its wall_s", "interpolated wall_s"]);
        for m in ["riemann", "gauss", "adaptive"] {
            match time_to_reach_by(&results, m, opts.target_error, measure) {
                Some((i, t_interp)) => reach.push(vec![
                    m.into(),
                    results[i].rung.param.clone(),
                    format!("{:.4}", results[i].seconds),
                    format!("{t_interp:.4}"),
                ]),
                None => reach.push(vec![m.into(), "not reached".into(), "-".into(), "-".into()]),
            }
        }
        md.push_str(&reach.to_markdown());
        if let (Some((ra, ta)), Some((rr, tr))) = (
            time_to_reach_by(&results, "adaptive", opts.target_error, measure),
            time_to_reach_by(&results, "riemann", opts.target_error, measure),
        ) {
            writeln!(
                md,
                "\nRiemann / adaptive at {name} error {:e}: {:.1}× (first rungs: {} vs {}), {:.1}× interpolated.",
                opts.target_error,
                results[rr].seconds / results[ra].seconds,
                results[rr].rung.param,
                results[ra].rung.param,
                tr / ta
            )?;
        }
    }
    writeln!(md, "\n## Front-k against the seed (mean SSIM vs exact, %)\n")?;
    let mut fk = Table::new(&[
        "k",
        "seed",
        "Kugel ssim_luma",
        "Kugel ssim_rgb",
        "Kugel max_error",
        "Kugel wall_s",
    ]);
    for r in results.iter().filter(|r| r.rung.method == "front-k") {
        let FrontK::First(k) = r.rung.settings.front_k else {
            continue;
        };
        let seed = SEED_FRONT_K_SSIM
            .iter()
            .find(|s| s.0 == k)
            .map(|s| format!("{:.4}", s.1))
            .unwrap_or_else(|| "-".into());
        fk.push(vec![
            k.to_string(),
            seed,
            format!("{:.4}", 100.0 * r.comparison.ssim_luma),
            format!("{:.4}", 100.0 * r.comparison.ssim_rgb),
            sci(r.comparison.max_error),
            format!("{:.4}", r.seconds),
        ]);
    }
    md.push_str(&fk.to_markdown());
    std::fs::write(opts.out.join("accuracy.md"), md)?;
    writeln!(
        log,
        "wrote {}/accuracy.{{md,csv,svg,png}} and reference.png",
        opts.out.display()
    )?;
    Ok(())
}

/// Draw the report's plots from `dir/accuracy.csv`: max error against wall time
/// (`accuracy.{svg,png}`) and against source evaluations per sample, the machine-load-free
/// cost (`accuracy-evaluations.{svg,png}`), one curve per method. Returns whether text was
/// drawn (a font was found).
pub fn plots_from_csv(dir: &Path, name: &str) -> Result<bool> {
    let path = dir.join("accuracy.csv");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let t = table::parse_csv(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let col = |c: &str| {
        t.columns
            .iter()
            .position(|x| x == c)
            .with_context(|| format!("{}: no column {c}", path.display()))
    };
    let (method, wall, evals, max) = (
        col("method")?,
        col("wall_s")?,
        col("evaluations_per_sample")?,
        col("max_error")?,
    );
    let num = |r: &Vec<String>, i: usize| -> Result<f64> {
        r[i].parse::<f64>()
            .with_context(|| format!("{}: {:?} is not a number", path.display(), r[i]))
    };
    let mut by_time: Vec<Curve> = Vec::new();
    let mut by_evals: Vec<Curve> = Vec::new();
    for r in &t.rows {
        for (curves, x) in [(&mut by_time, num(r, wall)?), (&mut by_evals, num(r, evals)?)] {
            let point = (x, num(r, max)?);
            match curves.iter_mut().find(|c| c.name == r[method]) {
                Some(c) => c.points.push(point),
                None => curves.push(Curve {
                    name: r[method].clone(),
                    points: vec![point],
                }),
            }
        }
    }
    let y = "max |I - I_ref| / L_scale";
    let a = plot::write_plot(
        dir,
        "accuracy",
        &format!("{name}: max normalised error vs time"),
        ("wall time [s]", y),
        &by_time,
    )?;
    let b = plot::write_plot(
        dir,
        "accuracy-evaluations",
        &format!("{name}: max normalised error vs cost"),
        ("source evaluations per sample", y),
        &by_evals,
    )?;
    Ok(a && b)
}

fn prepared_png(r: &Render, path: &Path) -> Result<()> {
    r.to_image().write_png(path).map_err(|e| anyhow::anyhow!("{e}"))
}

/// `CANDIDATE_LIMIT` of `shared/src/render.rs` (private there): the most spheres a
/// light's region query may return before that primary ray's secondary rays fall back to
/// a tree traversal each.
pub const RENDER_CANDIDATE_LIMIT: usize = 48;

/// How often the renderer's per-primary-ray candidate lists for secondary rays overflow.
#[derive(Clone, Debug, PartialEq)]
pub struct CandidateStats {
    /// Primary rays sampled that cross at least one sphere.
    pub rays: usize,
    /// Share of (ray, light) pairs whose region query exceeded the limit, so every
    /// secondary ray of that pair traverses the tree.
    pub fallback: f64,
    /// Mean list length where the list was kept.
    pub mean_kept: f64,
    /// Share of the source evaluations (at `default` accuracy) made by rays with a
    /// fallback pair: how much of the extended model's work traverses the tree.
    pub fallback_evaluations: f64,
}

/// Replay the renderer's candidate query (render.rs `integrate_extended`) for every
/// `stride`-th pixel per axis: the region from the first chord entry to the last chord
/// exit of the primary ray towards each light, limit [`RENDER_CANDIDATE_LIMIT`].
pub fn candidate_stats(scene: &PreparedScene, stride: u32) -> CandidateStats {
    let src = kugel_shared::model::SourceScene {
        spheres: &scene.spheres,
        bvh: &scene.bvh,
        lights: &scene.lights,
    };
    let stride = stride.max(1) as usize;
    let settings = RenderSettings::default().with_accuracy(Accuracy::Default);
    let rules = Rules::new(&settings);
    let mut scratch = Scratch::default();
    let (mut evals, mut evals_fallback) = (0u64, 0u64);
    let (mut rays, mut pairs, mut fell_back, mut kept, mut kept_len) = (0usize, 0usize, 0usize, 0usize, 0usize);
    for j in (0..scene.height).step_by(stride) {
        for i in (0..scene.width).step_by(stride) {
            let ray = scene.camera.sample_ray(i, j, 0, 0);
            let (mut t_s, mut t_e) = (f64::INFINITY, f64::NEG_INFINITY);
            scene.bvh.ray_candidates(ray.origin, ray.dir, f64::INFINITY, |k| {
                let s = &scene.spheres[k as usize];
                if let Some((t_in, t_out)) = kugel_shared::geometry::chord(ray.origin, ray.dir, s.center, s.radius) {
                    if t_out > 0.0 {
                        t_s = t_s.min(t_in.max(0.0));
                        t_e = t_e.max(t_out);
                    }
                }
            });
            if t_s > t_e {
                continue;
            }
            rays += 1;
            let (a, b) = (ray.origin + t_s * ray.dir, ray.origin + t_e * ray.dir);
            let e =
                kugel_shared::render::render_sample(scene, &settings, &rules, &ray, &mut scratch).evaluations as u64;
            evals += e;
            let before = fell_back;
            for l in 0..scene.lights.len() {
                pairs += 1;
                match src.candidates(a, b, l, RENDER_CANDIDATE_LIMIT).ids {
                    Some(ids) => {
                        kept += 1;
                        kept_len += ids.len();
                    }
                    None => fell_back += 1,
                }
            }
            if fell_back > before {
                evals_fallback += e;
            }
        }
    }
    CandidateStats {
        rays,
        fallback: if pairs > 0 {
            fell_back as f64 / pairs as f64
        } else {
            0.0
        },
        mean_kept: if kept > 0 { kept_len as f64 / kept as f64 } else { 0.0 },
        fallback_evaluations: if evals > 0 {
            evals_fallback as f64 / evals as f64
        } else {
            0.0
        },
    }
}

/// What `bench perf` renders.
#[derive(Clone, Debug, PartialEq)]
pub struct PerfOptions {
    pub out: PathBuf,
    pub counts: Vec<usize>,
    pub lights: Vec<usize>,
    pub accuracies: Vec<Accuracy>,
    pub size: (u32, u32),
    /// Image-size sweep on `sweep_count` particles, one light, default accuracy.
    pub sweep_sizes: Vec<(u32, u32)>,
    pub sweep_count: usize,
    /// The target run: `target_count` particles at `target_size`, one light, default
    /// accuracy, extended and simple model side by side.
    pub target: Option<(usize, (u32, u32))>,
    /// The target's extended render covers every `target_stride`-th pixel per axis
    /// (see [`render_strided`]); 1 renders it whole.
    pub target_stride: u32,
    pub command: String,
}

/// One perf measurement.
struct PerfRow {
    case: &'static str,
    particles: usize,
    lights: usize,
    model: &'static str,
    accuracy: Accuracy,
    size: (u32, u32),
    build_s: f64,
    render: Render,
}

impl PerfRow {
    fn cells(&self) -> Vec<String> {
        let px = self.render.samples.len() as f64;
        let s = self.render.seconds;
        let primary = px; // 1 sample per pixel in these scenes
        let secondary = self.render.evaluations() as f64 * self.lights as f64;
        vec![
            self.case.into(),
            self.particles.to_string(),
            self.lights.to_string(),
            self.model.into(),
            self.accuracy.name().into(),
            format!("{}x{}", self.size.0, self.size.1),
            format!("{}", self.render.samples.len()),
            format!("{:.3}", self.build_s),
            format!("{:.3}", s),
            format!("{:.0}", px / s),
            format!("{:.0}", primary / s),
            format!("{:.0}", (primary + secondary) / s),
            format!("{:.1}", self.render.evaluations() as f64 / primary),
            format!("{:.1}", self.render.intervals() as f64 / primary),
        ]
    }
}

const PERF_COLUMNS: [&str; 14] = [
    "case",
    "particles",
    "lights",
    "model",
    "accuracy",
    "size",
    "pixels_rendered",
    "build_s",
    "render_s",
    "pixels_per_s",
    "primary_rays_per_s",
    "all_rays_per_s",
    "evaluations_per_pixel",
    "intervals_per_pixel",
];

fn settings_for(accuracy: Accuracy, simple: bool) -> RenderSettings {
    let mut s = RenderSettings::default().with_accuracy(accuracy);
    if simple {
        s.front_k = FrontK::First(0);
    }
    s
}

/// `kugel bench perf`: write `perf.csv` and `perf.md` into `out`.
pub fn run_perf(opts: &PerfOptions, log: &mut dyn std::io::Write) -> Result<()> {
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let mut rows: Vec<PerfRow> = Vec::new();
    let mut t = Table::new(&PERF_COLUMNS);
    let mut emit = |row: PerfRow, t: &mut Table, log: &mut dyn std::io::Write| -> Result<()> {
        let cells = row.cells();
        writeln!(log, "{}", cells.join("  "))?;
        t.push(cells);
        rows.push(row);
        Ok(())
    };
    let prepare = |count: usize, lights: usize, size: (u32, u32)| {
        let scene = scenes::perf_scene(count, lights, size.0, size.1);
        let start = Instant::now();
        let p = PreparedScene::new(scene, BvhPreset::Fast);
        (p, start.elapsed().as_secs_f64())
    };
    let mut cand = Table::new(&[
        "particles",
        "lights",
        "primary rays hitting",
        "fallback share",
        "mean kept list",
        "evaluations on fallback rays",
    ]);
    writeln!(log, "{}", PERF_COLUMNS.join("  "))?;
    for &count in &opts.counts {
        for &m in &opts.lights {
            let (p, build_s) = prepare(count, m, opts.size);
            if m > 0 {
                let c = candidate_stats(&p, 4);
                writeln!(log, "candidates {count} particles {m} lights: {c:?}")?;
                cand.push(vec![
                    count.to_string(),
                    m.to_string(),
                    c.rays.to_string(),
                    format!("{:.3}", c.fallback),
                    format!("{:.1}", c.mean_kept),
                    format!("{:.3}", c.fallback_evaluations),
                ]);
            }
            for &acc in &opts.accuracies {
                // Without lights the accuracy changes nothing: the closed form has no quadrature.
                if m == 0 && acc != opts.accuracies[0] {
                    continue;
                }
                let render = render_samples(&p, &settings_for(acc, false));
                let model = if m == 0 { "simple" } else { "extended" };
                emit(
                    PerfRow {
                        case: "matrix",
                        particles: count,
                        lights: m,
                        model,
                        accuracy: acc,
                        size: opts.size,
                        build_s,
                        render,
                    },
                    &mut t,
                    log,
                )?;
            }
        }
    }
    for &size in &opts.sweep_sizes {
        let (p, build_s) = prepare(opts.sweep_count, 1, size);
        let render = render_samples(&p, &settings_for(Accuracy::Default, false));
        emit(
            PerfRow {
                case: "size",
                particles: opts.sweep_count,
                lights: 1,
                model: "extended",
                accuracy: Accuracy::Default,
                size,
                build_s,
                render,
            },
            &mut t,
            log,
        )?;
    }
    let mut target_summary = String::new();
    if let Some((count, size)) = opts.target {
        let (p, build_s) = prepare(count, 1, size);
        let stride = opts.target_stride.max(1);
        // Side by side on the same pixels: the simple model whole and on the subset, the
        // extended model on the subset.
        let simple_full = render_samples(&p, &settings_for(Accuracy::Default, true));
        let simple = render_strided(&p, &settings_for(Accuracy::Default, true), stride);
        let extended = render_strided(&p, &settings_for(Accuracy::Default, false), stride);
        let ratio = extended.seconds / simple.seconds;
        let scale = (size.0 as f64 * size.1 as f64) / extended.samples.len() as f64;
        let estimate = extended.seconds * scale;
        writeln!(
            target_summary,
            "\n## Targets\n\n- {count} particles, {}×{}, one light, `default` accuracy: extended model on {} of {} pixels (every {stride}th per axis) in {:.2} s, so the whole image ≈ {estimate:.0} s (× {scale:.1}) + {build_s:.1} s tree build (target: under 60 s)\n- the simple model on the whole image: {:.2} s\n- extended / simple model on the same {} pixels (simple = `front_k = 0`, same tree, same run): {:.3} s / {:.3} s = {ratio:.0}× (target: ≤ 20×)",
            size.0,
            size.1,
            extended.samples.len(),
            size.0 * size.1,
            extended.seconds,
            simple_full.seconds,
            simple.samples.len(),
            extended.seconds,
            simple.seconds
        )?;
        emit(
            PerfRow {
                case: "target",
                particles: count,
                lights: 1,
                model: "simple (k=0)",
                accuracy: Accuracy::Default,
                size,
                build_s,
                render: simple_full,
            },
            &mut t,
            log,
        )?;
        emit(
            PerfRow {
                case: "target",
                particles: count,
                lights: 1,
                model: "simple (k=0)",
                accuracy: Accuracy::Default,
                size,
                build_s,
                render: simple,
            },
            &mut t,
            log,
        )?;
        emit(
            PerfRow {
                case: "target",
                particles: count,
                lights: 1,
                model: "extended",
                accuracy: Accuracy::Default,
                size,
                build_s,
                render: extended,
            },
            &mut t,
            log,
        )?;
    }
    std::fs::write(opts.out.join("perf.csv"), t.to_csv())?;
    let mut md = String::new();
    writeln!(md, "# Performance report\n")?;
    if !opts.command.is_empty() {
        writeln!(md, "Command: `{}`\n", opts.command)?;
    }
    writeln!(
        md,
        "Scenes: uniform clouds in [-1, 1]³ (SplitMix64, fixed seed), radius scaled so a ray crosses about {} spheres, opacity 0.2–0.6; {} rayon threads. `all_rays` counts primary rays plus one secondary ray per light per source evaluation.\n",
        scenes::PERF_DEPTH,
        rayon::current_num_threads()
    )?;
    md.push_str(&t.to_markdown());
    md.push_str(&target_summary);
    writeln!(
        md,
        "\n## Secondary-ray candidate lists\n\nThe renderer's region query per primary ray and light (limit {RENDER_CANDIDATE_LIMIT}), replayed for every 4th pixel per axis of the matrix scenes (one thread): the share of (ray, light) pairs whose secondary rays each traverse the tree instead.\n"
    )?;
    md.push_str(&cand.to_markdown());
    std::fs::write(opts.out.join("perf.md"), md)?;
    writeln!(log, "wrote {}/perf.{{md,csv}}", opts.out.display())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_scene(dir: &Path) -> PathBuf {
        let mut s = scenes::dense_scene(7, 30, 8, 8);
        s.camera.fov_y_deg = 40.0;
        let path = dir.join("tiny.toml");
        std::fs::write(&path, scenes::scene_to_toml(&s, "tiny test scene")).unwrap();
        path
    }

    #[test]
    fn accuracy_end_to_end_writes_parseable_files() {
        let dir = tempfile::tempdir().unwrap();
        let scene = tiny_scene(dir.path());
        let out = dir.path().join("report");
        let mut opts = AccuracyOptions::standard(scene, out.clone());
        opts.reference_tolerance = 1e-8;
        opts.riemann_nodes = vec![4, 16];
        opts.gauss_nodes = vec![2, 8];
        opts.tolerances = vec![1e-2, 1e-5];
        opts.front_k = vec![0, 1];
        let mut log = Vec::new();
        run_accuracy(&opts, &mut log).unwrap();
        for f in [
            "accuracy.csv",
            "accuracy.md",
            "accuracy.svg",
            "accuracy.png",
            "reference.png",
        ] {
            assert!(out.join(f).is_file(), "{f} missing");
        }
        let csv = table::parse_csv(&std::fs::read_to_string(out.join("accuracy.csv")).unwrap()).unwrap();
        assert_eq!(csv.rows.len(), 8);
        let col = |name: &str| csv.columns.iter().position(|c| c == name).unwrap();
        for r in &csv.rows {
            let max: f64 = r[col("max_error")].parse().unwrap();
            let rms: f64 = r[col("rms_error")].parse().unwrap();
            let ssim: f64 = r[col("ssim_luma")].parse().unwrap();
            assert!(max >= 0.0 && rms <= max + 1e-15 && ssim <= 1.0 + 1e-12, "{r:?}");
        }
        // The tighter adaptive rung is closer to the reference than the loose one.
        let adaptive: Vec<f64> = csv
            .rows
            .iter()
            .filter(|r| r[0] == "adaptive")
            .map(|r| r[col("max_error")].parse().unwrap())
            .collect();
        assert!(adaptive[1] <= adaptive[0]);
        let md = std::fs::read_to_string(out.join("accuracy.md")).unwrap();
        assert!(md.contains("| method | parameter |") && md.contains("Front-k against the seed"));
    }

    #[test]
    fn comparison_of_a_render_with_itself_is_perfect() {
        let p = PreparedScene::new(scenes::dense_scene(3, 20, 12, 12), BvhPreset::Fast);
        let s = RenderSettings::default();
        let r = render_samples(&p, &s);
        let c = compare(&r, &r, p.l_scale);
        assert_eq!((c.max_error, c.rms_error), (0.0, 0.0));
        assert!((c.ssim_luma - 1.0).abs() < 1e-12 && (c.ssim_rgb - 1.0).abs() < 1e-12);
        assert_eq!(c.bounded, 1.0);
    }

    #[test]
    fn time_to_reach_interpolates_on_log_axes() {
        let mk = |m: &'static str, s: f64, e: f64| RungResult {
            rung: Rung {
                method: m,
                param: String::new(),
                settings: RenderSettings::default(),
            },
            seconds: s,
            evaluations_per_sample: 0.0,
            comparison: Comparison {
                max_error: e,
                rms_error: e,
                estimate_max: 0.0,
                estimate_mean: 0.0,
                bounded: 1.0,
                ssim_luma: 1.0,
                ssim_rgb: 1.0,
            },
        };
        let rs = vec![mk("a", 1.0, 1e-2), mk("b", 5.0, 1e-9), mk("a", 100.0, 1e-6)];
        let (i, t) = time_to_reach(&rs, "a", 1e-4).unwrap();
        assert_eq!(i, 2);
        // Halfway in log error between 1e-2 and 1e-6 is halfway in log time: 10 s.
        assert!((t - 10.0).abs() < 1e-9, "{t}");
        assert_eq!(time_to_reach(&rs, "b", 1e-4), Some((1, 5.0)));
        assert!(time_to_reach(&rs, "a", 1e-7).is_none());
    }

    #[test]
    fn candidate_stats_are_shares() {
        let p = PreparedScene::new(scenes::perf_scene(1000, 1, 12, 8), BvhPreset::Fast);
        let c = candidate_stats(&p, 2);
        assert!(c.rays > 0 && c.rays <= 24, "{c:?}");
        assert!((0.0..=1.0).contains(&c.fallback) && (0.0..=1.0).contains(&c.fallback_evaluations));
        assert!(c.mean_kept <= RENDER_CANDIDATE_LIMIT as f64);
        // No lights: no pairs, nothing falls back.
        let dark = PreparedScene::new(scenes::perf_scene(1000, 0, 12, 8), BvhPreset::Fast);
        assert_eq!(candidate_stats(&dark, 2).fallback, 0.0);
    }

    #[test]
    fn tone_map_is_the_srgb_curve() {
        assert_eq!(tone_map(-1.0), 0.0);
        assert!((tone_map(2.0) - 1.0).abs() < 1e-15);
        assert!((tone_map(0.5) * 255.0 - 187.5).abs() < 0.5);
        assert!((tone_map(0.002) - 0.02584).abs() < 1e-12);
    }
}
