//! `kugel render`, `kugel probe`, `kugel info`: the one-machine commands.
//!
//! Each command is a `run_*` function that returns a `Result`; `main.rs` only parses.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::{Image, Tile};
use kugel_shared::render::{l_scale, render_tile, Effects, PreparedScene};

use crate::local::{render_scene_distributed, LocalOptions};
use kugel_shared::settings::{Accuracy, FrontK, QuadratureMethod, RenderSettings};
use kugel_shared::Scene;

/// Options that override the scene's `[render]` table.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct SettingsArgs {
    /// Accuracy preset: preview (1e-2), default (1e-4) or reference (1e-6).
    #[arg(long)]
    pub accuracy: Option<Accuracy>,
    /// The seed's front-k approximation: "all" (exact) or an integer k >= 0.
    #[arg(long = "front-k")]
    pub front_k: Option<FrontK>,
    /// Quadrature: auto, adaptive, gauss or riemann.
    #[arg(long)]
    pub quadrature: Option<QuadratureMethod>,
    /// Nodes per interval (gauss) or per piece (riemann), 1..=1024.
    #[arg(long = "quadrature-nodes")]
    pub quadrature_nodes: Option<u32>,
    /// Normalised error target for quadrature = adaptive.
    #[arg(long)]
    pub tolerance: Option<f64>,
    /// BVH build preset: fastest, very-fast, fast, medium, slow (changes speed, never pixels).
    #[arg(long, default_value = "fast")]
    pub bvh: BvhPreset,
}

impl SettingsArgs {
    /// The scene's `[render]` settings with these overrides applied.
    pub fn settings(&self, scene: &Scene) -> Result<RenderSettings> {
        self.settings_for(&scene.render)
    }

    /// [`SettingsArgs::settings`] from the `[render]` table alone.
    pub fn settings_for(&self, render: &kugel_shared::scene::RenderSpec) -> Result<RenderSettings> {
        let mut s = RenderSettings::from_spec(render);
        if let Some(a) = self.accuracy {
            s.accuracy = a;
            if render.tolerance.is_none() {
                s.tolerance = a.tolerance();
            }
        }
        if let Some(k) = self.front_k {
            s.front_k = k;
        }
        if let Some(q) = self.quadrature {
            s.quadrature = q;
        }
        if let Some(n) = self.quadrature_nodes {
            if !(1..=1024).contains(&n) {
                bail!("--quadrature-nodes must be in 1..=1024, got {n}");
            }
            s.quadrature_nodes = n;
        }
        if let Some(t) = self.tolerance {
            if !(1e-12..1.0).contains(&t) {
                bail!("--tolerance must be in [1e-12, 1), got {t}");
            }
            s.tolerance = t;
        }
        Ok(s)
    }
}

/// Load and validate a scene; the error names the file and what to fix.
pub fn load_scene(path: &Path) -> Result<Scene> {
    Scene::load(path).map_err(|e| anyhow::anyhow!("{e}"))
}

/// `kugel render` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct RenderArgs {
    /// The scene file (TOML).
    pub scene: PathBuf,
    /// Output image: RGBA f32 linear OpenEXR.
    #[arg(short, long)]
    pub output: PathBuf,
    /// 8-bit sRGB PNG preview; default: the output path with extension .png.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Do not write the PNG preview.
    #[arg(long)]
    pub no_png: bool,
    /// Rendering threads (per worker process); default: the cores shared among the workers.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Local worker processes: the render runs as a coordinator on a loopback port with
    /// these workers, the same path as a distributed render.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Render in this process instead, without a coordinator (same pixels).
    #[arg(long, conflicts_with = "workers")]
    pub in_process: bool,
    /// Fraction of tiles rendered twice on different workers and compared (needs --workers 2 or more).
    #[arg(long, default_value_t = 0.0)]
    pub verify_fraction: f64,
    /// Tile size in pixels (changes scheduling, never pixels).
    #[arg(long, default_value_t = 32)]
    pub tile_size: u32,
    /// Show the coordinator's and workers' log (info level); by default only warnings and errors.
    #[arg(short, long)]
    pub verbose: bool,
    #[command(flatten)]
    pub settings: SettingsArgs,
    #[command(flatten)]
    pub frames: crate::frames::FramesArgs,
}

impl RenderArgs {
    /// How the local coordinator and its worker processes run (a still; an animation
    /// adds its frames).
    pub fn local_options(&self) -> LocalOptions {
        LocalOptions {
            workers: self.workers,
            threads_per_worker: self.threads,
            tile_size: self.tile_size.max(1),
            bvh: self.settings.bvh,
            verify_fraction: self.verify_fraction,
            progress: true,
            verbose: self.verbose,
            ..LocalOptions::default()
        }
    }
}

/// Render a scene on this machine and write the EXR and PNG: by default as a
/// coordinator with local worker processes, with `--in-process` directly. With
/// `--frames`, every frame of an animation ([`crate::frames`]).
pub fn run_render(args: &RenderArgs) -> Result<()> {
    if !(0.0..=1.0).contains(&args.verify_fraction) {
        bail!("--verify-fraction must be in [0, 1], got {}", args.verify_fraction);
    }
    crate::frames::run_render_frames(args)
}

/// What [`render_still`] renders: a scene loaded in this process (`--in-process`), or a
/// scene file that the local workers read themselves (the coordinator only scans it).
pub enum Still {
    Loaded(Box<Scene>),
    File(PathBuf),
}

/// Render one still scene (one frame) and write its EXR and PNG (`png`, if any).
/// `label` prefixes the summary line (the frame, in an animation); `t_load` is the time
/// already spent loading it.
pub fn render_still(
    args: &RenderArgs,
    still: Still,
    output: &Path,
    png: Option<&Path>,
    label: &str,
    t_load: Duration,
) -> Result<()> {
    let t0 = Instant::now();
    let (image, how, effects, l_scale, t_scan, settings) = match still {
        Still::Loaded(scene) => {
            let scene = *scene;
            // This process holds the whole image, as a coordinator does.
            crate::limits::check_image_memory(scene.image.width, scene.image.height)?;
            let settings = args.settings.settings(&scene)?;
            let effects = Effects::of_scene(&scene, &settings);
            let l_scale = l_scale(&scene);
            let pool = thread_pool(args.threads)?;
            let spinner = stage(&format!("building the BVH over {} particles", scene.particles.len()));
            let prepared = pool.install(|| {
                let p = PreparedScene::new(scene, args.settings.bvh);
                p.ready_for(&settings);
                p
            });
            spinner.finish_and_clear();
            print_scene_line(&prepared);
            let image = pool.install(|| render_with_progress(&prepared, &settings, args.tile_size.max(1)));
            (
                image,
                "in process".to_owned(),
                effects,
                l_scale,
                Duration::ZERO,
                settings,
            )
        }
        Still::File(scene_path) => {
            // The coordinator scans the scene (validates and hashes it without holding its
            // particles); the workers read the files themselves.
            let spinner = stage("checking the scene and hashing its particle files");
            let scene = kugel_shared::scene_source::scan(&scene_path, kugel_shared::content::CHUNK_SIZE)
                .map_err(|e| anyhow::anyhow!("{e}"));
            spinner.finish_and_clear();
            let scene = scene?;
            let settings = args.settings.settings_for(&scene.render)?;
            let effects = Effects::new(
                scene.lights.len(),
                scene.visible as usize,
                scene.opaque as usize,
                &settings,
            );
            let l_scale = scene.l_scale();
            let t_scan = t0.elapsed();
            warn_if_no_particles(scene.particles, scene.visible);
            eprintln!(
                "{} particles in {} file(s) ({:.1} MB), rendering with {} local worker process(es)",
                scene.particles,
                scene.files.files.len() - 1,
                scene.files.total_bytes() as f64 / 1e6,
                args.workers
            );
            let image = render_scene_distributed(scene, &scene_path, &settings, &args.local_options())?.image;
            let how = format!("{} worker process(es)", args.workers);
            (image, how, effects, l_scale, t_scan, settings)
        }
    };
    let t_render = t0.elapsed().saturating_sub(t_scan);
    let t_load = t_load + t_scan;
    image.write_exr(output)?;
    if let Some(png) = png {
        image.write_png(png)?;
    }
    let pixels = image.width as f64 * image.height as f64;
    eprintln!(
        "{label}rendered {}x{} in {:.2} s ({how}; load {:.2} s, {:.0} pixels/s); model {}, {} light(s), global shadows {}, opaque limit {}, quadrature {}, accuracy {}, max error bound {:.3e} ({:.2e} of L_scale), {} of {} bounds estimated, the rest proven; image {}",
        image.width,
        image.height,
        t_render.as_secs_f64(),
        t_load.as_secs_f64(),
        pixels / t_render.as_secs_f64().max(1e-9),
        effects.model,
        effects.lights,
        yes_no(effects.global_shadows),
        yes_no(effects.opaque_limit),
        effects.quadrature,
        settings.accuracy.name(),
        image.max_error(),
        image.max_error() as f64 / l_scale.max(f64::MIN_POSITIVE),
        image.estimated_count(),
        image.pixels.len(),
        image.hash(),
    );
    Ok(())
}

/// A scene without a visible particle renders the background alone: legal, but what an
/// empty or truncated particle file also gives, so say so.
pub fn warn_if_no_particles(total: u64, visible: u64) {
    if visible > 0 {
        return;
    }
    let why = if total == 0 {
        "its particle files and tables hold no particles".to_owned()
    } else {
        format!("all {total} have opacity 0")
    };
    eprintln!(
        "warning: the scene has no visible particle ({why}): the image is the background alone; check the particle files (an empty or truncated file reads as no particles)"
    );
}

/// Counts, bounds and memory of a prepared scene, on stderr.
fn print_scene_line(prepared: &PreparedScene) {
    warn_if_no_particles(
        (prepared.spheres.len() + prepared.dropped_transparent) as u64,
        prepared.spheres.len() as u64,
    );
    if let Some((lo, hi)) = prepared.world_bounds() {
        eprintln!(
            "{} particles ({} dropped with opacity 0, {} opaque), bounds {} .. {}, {:.1} MiB",
            prepared.spheres.len(),
            prepared.dropped_transparent,
            prepared.opaque_count,
            corner([lo.x, lo.y, lo.z]),
            corner([hi.x, hi.y, hi.z]),
            prepared.memory_bytes() as f64 / (1 << 20) as f64,
        );
    }
}

/// A point for people, `[x, y, z]`, each coordinate as [`length`] writes it.
fn corner(p: [f64; 3]) -> String {
    format!("[{}, {}, {}]", length(p[0]), length(p[1]), length(p[2]))
}

/// A coordinate for people: four decimals where that shows its digits, else five
/// significant ones (a scene may be of any size, docs/MODEL.md §9.5).
fn length(x: f64) -> String {
    if x == 0.0 || (1e-2..1e7).contains(&x.abs()) {
        format!("{x:.4}")
    } else {
        format!("{x:.4e}")
    }
}

/// A spinner for a stage without a known length, on a terminal only.
pub fn stage(message: &str) -> ProgressBar {
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new_spinner();
    b.set_message(message.to_owned());
    b.enable_steady_tick(std::time::Duration::from_millis(120));
    b
}

fn yes_no(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

/// Refuse a thread count outside `1..=MAX_THREADS` (1024, what a worker may declare).
pub fn check_threads(n: usize) -> Result<()> {
    let max = kugel_shared::scheduler::MAX_THREADS as usize;
    if n == 0 {
        bail!("--threads must be at least 1");
    }
    if n > max {
        bail!("--threads {n}: at most {max} rendering threads");
    }
    Ok(())
}

/// A rayon pool with `threads` threads (default: all cores).
pub fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        check_threads(n)?;
        b = b.num_threads(n);
    }
    b.build().context("cannot start the rendering threads")
}

/// Render all tiles in parallel with a progress bar (on a terminal only).
pub fn render_with_progress(prepared: &PreparedScene, settings: &RenderSettings, tile_size: u32) -> Image {
    use rayon::prelude::*;
    let tiles = Tile::grid(prepared.width, prepared.height, tile_size);
    let bar = if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        let b = ProgressBar::new(tiles.len() as u64);
        b.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} tiles, ETA {eta}")
                .expect("the template is valid")
                .progress_chars("=> "),
        );
        b
    } else {
        ProgressBar::hidden()
    };
    let done = AtomicUsize::new(0);
    let results: Vec<_> = tiles
        .par_iter()
        .map(|&t| {
            let r = render_tile(prepared, settings, t);
            done.fetch_add(1, Ordering::Relaxed);
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    let mut image = Image::new(prepared.width, prepared.height);
    for t in &results {
        image.insert(t);
    }
    image
}

/// `kugel probe` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct ProbeArgs {
    pub scene: PathBuf,
    /// The pixel: column X from the left, row Y from the top.
    #[arg(long, num_args = 2, value_names = ["X", "Y"], required = true)]
    pub pixel: Vec<u32>,
    #[command(flatten)]
    pub settings: SettingsArgs,
}

/// Print one JSON line for one pixel: f64 radiance, alpha, error bound, effects.
pub fn run_probe(args: &ProbeArgs) -> Result<String> {
    let scene = load_scene(&args.scene)?;
    let settings = args.settings.settings(&scene)?;
    let (x, y) = (args.pixel[0], args.pixel[1]);
    if x >= scene.image.width || y >= scene.image.height {
        bail!(
            "pixel ({x}, {y}) is outside the {}x{} image: X must be < width and Y < height",
            scene.image.width,
            scene.image.height
        );
    }
    let prepared = PreparedScene::new(scene, args.settings.bvh);
    let record = kugel_shared::api::probe_record(&prepared, &settings, x, y).map_err(anyhow::Error::msg)?;
    Ok(record.to_string())
}

/// `kugel info` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct InfoArgs {
    pub scene: PathBuf,
    #[command(flatten)]
    pub settings: SettingsArgs,
}

/// Describe what the scene holds and what a render will simulate.
pub fn run_info(args: &InfoArgs) -> Result<String> {
    let t0 = Instant::now();
    let scene = load_scene(&args.scene)?;
    let settings = args.settings.settings(&scene)?;
    let (w, h, s) = (scene.image.width, scene.image.height, scene.image.samples_per_axis);
    let n_lights = scene.lights.len();
    let n_dir = scene
        .lights
        .iter()
        .filter(|l| matches!(l, kugel_shared::scene::Light::Directional { .. }))
        .count();
    let total = scene.particles.len();
    let prepared = PreparedScene::new(scene, args.settings.bvh);
    // What a render with these settings holds: the light grids only where it is lit.
    prepared.ready_for(&settings);
    let e = prepared.effects(&settings);
    let mut out = String::new();
    use std::fmt::Write;
    let _ = writeln!(out, "scene      {}", args.scene.display());
    let _ = writeln!(out, "image      {w} x {h}, {s}x{s} samples per pixel");
    let _ = writeln!(
        out,
        "particles  {total} ({} invisible with opacity 0, dropped; {} opaque; {} rendered)",
        prepared.dropped_transparent,
        prepared.opaque_count,
        prepared.spheres.len()
    );
    if let Some((lo, hi)) = prepared.world_bounds() {
        let _ = writeln!(
            out,
            "bounds     {} .. {}",
            corner([lo.x, lo.y, lo.z]),
            corner([hi.x, hi.y, hi.z])
        );
    }
    let _ = writeln!(
        out,
        "lights     {n_lights} ({n_dir} directional, {} point)",
        n_lights - n_dir
    );
    let _ = writeln!(out, "model      {} (front_k {:?})", e.model, settings.front_k);
    let _ = writeln!(
        out,
        "shadows    {}",
        if e.global_shadows {
            "global, through every particle"
        } else {
            "none"
        }
    );
    let _ = writeln!(
        out,
        "opaque     {}",
        if e.opaque_limit {
            "the Θ = 1 limit of MODEL.md §5"
        } else {
            "none"
        }
    );
    let _ = writeln!(
        out,
        "quadrature {} (accuracy {}, tolerance {:e}, nodes {})",
        e.quadrature,
        settings.accuracy.name(),
        settings.effective_tolerance(),
        settings.quadrature_nodes
    );
    let _ = writeln!(out, "L_scale    {}", prepared.l_scale);
    out.push_str(&crate::frames::describe_files(&args.scene)?);
    let built = prepared.built_light_grids();
    let grids = built.unwrap_or_default().iter().flatten().count();
    let _ = writeln!(
        out,
        "memory     {:.1} MiB (spheres, a 4-wide BVH: {} nodes, {} in the binary build over {}; {}); prepared in {:.2} s",
        prepared.memory_bytes() as f64 / (1 << 20) as f64,
        prepared.bvh.wide_node_count(),
        prepared.bvh.node_count(),
        match prepared.bvh.cluster() {
            1 => "single spheres".to_owned(),
            c => format!("clusters of {c} spheres"),
        },
        match built {
            Some(_) => format!("light grids for {grids} of {} lights", prepared.lights.len()),
            None => "no light grids: the closed form does not use them".to_owned(),
        },
        t0.elapsed().as_secs_f64()
    );
    if built.is_some() && grids < prepared.lights.len() {
        let _ = writeln!(
            out,
            "           the other lights' secondary rays walk the BVH: their grids would pass the {:.1} GiB budget",
            kugel_shared::lightgrid::grids_budget_bytes(prepared.spheres.len()) as f64 / (1u64 << 30) as f64
        );
    }
    Ok(out)
}
