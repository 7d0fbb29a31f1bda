//! `kugel bench perf`: pixels/s and rays/s on procedural clouds, the targets, and how
//! often the renderer's secondary-ray candidate lists overflow.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::model::{LightCandidates, GRID_CANDIDATE_LIMIT, REGION_CANDIDATE_LIMIT};
use kugel_shared::render::{PreparedScene, Rules, Scratch};
use kugel_shared::settings::{Accuracy, FrontK, RenderSettings};

use super::table::Table;
use super::{render_samples, render_strided, scenes, Render};

/// How often the renderer's candidate lists for secondary rays fall back to the tree.
#[derive(Clone, Debug, PartialEq)]
pub struct CandidateStats {
    /// Primary rays sampled that cross at least one sphere.
    pub rays: usize,
    /// Share of (piece, light) pairs without a list, so every secondary ray of that pair
    /// walks the tree.
    pub fallback: f64,
    /// Mean list length where the list was kept.
    pub mean_kept: f64,
    /// Share of the light evaluations (at `default` accuracy) made by rays with a
    /// fallback pair: how much of the extended model's work walks the tree.
    pub fallback_evaluations: f64,
}

/// Replay the renderer's candidate queries (render.rs `piece_candidates`) for every
/// `stride`-th pixel per axis: one per light and piece of the primary ray (first the
/// light's grid, then the tree's region query; see `SourceScene::candidates`).
pub fn candidate_stats(scene: &PreparedScene, stride: u32) -> CandidateStats {
    let src = scene.source_scene();
    let stride = stride.max(1) as usize;
    let settings = RenderSettings::default().with_accuracy(Accuracy::Default);
    let rules = Rules::new(&settings);
    let mut scratch = Scratch::default();
    let mut cands = LightCandidates::default();
    let mut chords: Vec<(f64, f64)> = Vec::new();
    let (mut evals, mut evals_fallback) = (0u64, 0u64);
    let (mut rays, mut pairs, mut fell_back, mut kept, mut kept_len) = (0usize, 0usize, 0usize, 0usize, 0usize);
    for j in (0..scene.height).step_by(stride) {
        for i in (0..scene.width).step_by(stride) {
            let ray = scene.camera.sample_ray(i, j, 0, 0);
            chords.clear();
            scene.bvh.ray_candidates(ray.origin, ray.dir, f64::INFINITY, |k| {
                let s = &scene.spheres[k as usize];
                if let Some((t_in, t_out)) = kugel_shared::geometry::chord(ray.origin, ray.dir, s.center, s.radius) {
                    if t_out > 0.0 {
                        chords.push((t_in.max(0.0), t_out));
                    }
                }
            });
            if chords.is_empty() {
                continue;
            }
            rays += 1;
            // Pieces: between consecutive chord end points, where some chord covers.
            let mut ends: Vec<f64> = chords.iter().flat_map(|&(a, b)| [a, b]).collect();
            ends.sort_by(f64::total_cmp);
            ends.dedup();
            let runs: Vec<(f64, f64)> = ends
                .windows(2)
                .map(|w| (w[0], w[1]))
                .filter(|&(a, b)| chords.iter().any(|&(c0, c1)| c0 <= a && b <= c1))
                .collect();
            let e =
                kugel_shared::render::render_sample(scene, &settings, &rules, &ray, &mut scratch).evaluations as u64;
            evals += e;
            let before = fell_back;
            for &(t0, t1) in &runs {
                let (a, b) = (ray.origin + t0 * ray.dir, ray.origin + t1 * ray.dir);
                for l in 0..scene.lights.len() {
                    pairs += 1;
                    src.candidates(a, b, l, &mut cands);
                    match cands.list() {
                        Some(ids) => {
                            kept += 1;
                            kept_len += ids.len();
                        }
                        None => fell_back += 1,
                    }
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
        let secondary = self.render.evaluations() as f64;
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
    let target = opts.target.map(|(count, _)| count);
    for &count in opts.counts.iter().chain([&opts.sweep_count]).chain(target.as_ref()) {
        scenes::check_count(count)?;
    }
    if opts.target_stride == 0 {
        anyhow::bail!("--target-stride must be at least 1");
    }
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
        // The lit renders' grids in the build time, as before they were built lazily,
        // not in the first timed render.
        if lights > 0 {
            p.light_grids();
        }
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
        let extended_line = if stride == 1 {
            format!(
                "extended model on the whole image ({} pixels) in {:.2} s + {build_s:.1} s to build the tree and light grid",
                extended.samples.len(),
                extended.seconds
            )
        } else {
            format!(
                "extended model on {} of {} pixels (every {stride}th per axis) in {:.2} s, so the whole image ≈ {estimate:.0} s (× {scale:.1}) + {build_s:.1} s to build the tree and light grid",
                extended.samples.len(),
                size.0 * size.1,
                extended.seconds
            )
        };
        writeln!(
            target_summary,
            "\n## Targets\n\n- {count} particles, {}×{}, one light, `default` accuracy: {extended_line} (target: under 60 s)\n- the simple model on the whole image: {:.2} s\n- extended / simple model on the same {} pixels (simple = `front_k = 0`, same tree, same run): {:.3} s / {:.3} s = {ratio:.1}× (target: ≤ 20×)",
            size.0,
            size.1,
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
        "Scenes: uniform clouds in [-1, 1]³ (SplitMix64, fixed seed), radius scaled so a ray crosses about {} spheres, opacity 0.2–0.6; {} rayon threads. `all_rays` counts primary rays plus secondary rays; an evaluation is one light's `L_j(x)`, one secondary ray.\n",
        scenes::PERF_DEPTH,
        rayon::current_num_threads()
    )?;
    md.push_str(&t.to_markdown());
    md.push_str(&target_summary);
    writeln!(
        md,
        "\n## Secondary-ray candidate lists\n\nThe renderer's candidate queries per piece of a primary ray and per light (the light's grid, limit {GRID_CANDIDATE_LIMIT}; for a light without a grid the tree's region query, limit {REGION_CANDIDATE_LIMIT}), replayed for every 4th pixel per axis of the matrix scenes (one thread): the share of (piece, light) pairs whose secondary rays each walk the tree instead.\n"
    )?;
    md.push_str(&cand.to_markdown());
    std::fs::write(opts.out.join("perf.md"), md)?;
    writeln!(log, "wrote {}/perf.{{md,csv}}", opts.out.display())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidate_stats_are_shares() {
        let p = PreparedScene::new(scenes::perf_scene(1000, 1, 12, 8), BvhPreset::Fast);
        let c = candidate_stats(&p, 2);
        assert!(c.rays > 0 && c.rays <= 24, "{c:?}");
        assert!((0.0..=1.0).contains(&c.fallback) && (0.0..=1.0).contains(&c.fallback_evaluations));
        assert!(c.mean_kept <= GRID_CANDIDATE_LIMIT.max(REGION_CANDIDATE_LIMIT) as f64);
        // No lights: no pairs, nothing falls back.
        let dark = PreparedScene::new(scenes::perf_scene(1000, 0, 12, 8), BvhPreset::Fast);
        assert_eq!(candidate_stats(&dark, 2).fallback, 0.0);
    }
}

#[cfg(test)]
mod dense_tests {
    use super::*;

    /// The light grids keep every piece's list on the accuracy report's dense scene
    /// (big, heavily overlapping spheres, two directional lights and a point light):
    /// every tangency there is a break point (docs/ACCURACY.md relies on it).
    #[test]
    fn dense_scene_lists_are_all_kept() {
        let s = scenes::dense_scene(scenes::DENSE_SEED, scenes::DENSE_COUNT, 48, 48);
        let p = PreparedScene::new(s, BvhPreset::Fast);
        let c = candidate_stats(&p, 2);
        assert!(c.rays > 200, "{c:?}");
        assert_eq!(c.fallback, 0.0, "{c:?}");
        assert!(c.mean_kept > 1.0, "{c:?}");
    }
}
