//! `kugel bench accuracy`: the ladder of settings against a converged reference, the
//! report (Markdown, CSV) and its plots.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::render::PreparedScene;
use kugel_shared::scene::Scene;
use kugel_shared::settings::{Accuracy, FrontK, QuadratureMethod, RenderSettings};

use super::plot::{self, Curve};
use super::ssim::{mean_ssim, Plane};
use super::table::{self, Table};
use super::{render_samples, tone_map, Render};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::scenes;
    use kugel_shared::render::PreparedScene;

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
}
