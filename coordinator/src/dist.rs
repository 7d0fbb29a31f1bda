//! `kugel serve`, `kugel resume`, `kugel verify`, `kugel status`: the distributed
//! subcommands. Each has an argument struct (clap) and a `run_*` function.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use kugel_protocol::{client_handshake, hex, AuthKey, CoordMsg, Role, WorkerMsg, MAX_FRAME};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::content::CHUNK_SIZE;
use kugel_shared::image::{Image, Tile};
use kugel_shared::scene_source::scan;
use kugel_shared::settings::{Accuracy, RenderSettings};
use kugel_shared::{render_tile, PreparedScene, Scene};
use tokio::net::TcpListener;

use crate::dist_frames;
use crate::journal::Journal;
use crate::manifest::{manifest_path, tiles_root, Manifest};
use crate::serve::{self, FrameOutput, Job, JobSpec, Timing};
use kugel_shared::animation::FrameSelection;

/// Set up logging to stderr (`RUST_LOG` overrides the level, default `info`).
pub fn init_logging() {
    init_logging_at("info");
}

/// Set up logging to stderr at `level` unless `RUST_LOG` says otherwise (`kugel render`
/// logs warnings and errors only, unless `-v`: its progress bar says the rest).
pub fn init_logging_at(level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

/// Options of a coordinator's network side.
#[derive(Clone, Debug, clap::Args)]
pub struct NetArgs {
    /// Address to listen on. Loopback by default; use 0.0.0.0:PORT to accept other hosts.
    #[arg(long, default_value = "127.0.0.1:7878")]
    pub listen: String,
    /// File holding the shared token; default: the KUGEL_TOKEN environment variable.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Seconds without a heartbeat after which a worker's leases go to others.
    #[arg(long, default_value_t = 30.0)]
    pub lease_timeout: f64,
    /// Seconds after which a lease lapses even if its worker heartbeats (hung renders).
    #[arg(long, default_value_t = 1800.0)]
    pub max_lease: f64,
    /// Seconds between worker heartbeats.
    #[arg(long, default_value_t = 5.0)]
    pub heartbeat: f64,
    /// Do not write the PNG preview beside the EXR.
    #[arg(long)]
    pub no_png: bool,
    /// Most connections from one address (authenticated or not).
    #[arg(long, default_value_t = 64)]
    pub max_conns_per_addr: usize,
}

impl NetArgs {
    fn timing(&self) -> Result<Timing> {
        let secs = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 && v < 1e7 {
                Ok(Duration::from_secs_f64(v))
            } else {
                Err(anyhow!("--{name} must be a positive number of seconds, got {v}"))
            }
        };
        let t = Timing {
            lease_timeout: secs("lease-timeout", self.lease_timeout)?,
            max_lease: secs("max-lease", self.max_lease)?,
            heartbeat: secs("heartbeat", self.heartbeat)?,
            handshake: Duration::from_secs(10),
        };
        if t.heartbeat >= t.lease_timeout {
            bail!(
                "--heartbeat ({} s) must be shorter than --lease-timeout ({} s)",
                self.heartbeat,
                self.lease_timeout
            );
        }
        Ok(t)
    }
}

/// `kugel serve` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct ServeArgs {
    /// The scene file (TOML). Not needed with --resume.
    #[arg(required_unless_present = "resume")]
    pub scene: Option<PathBuf>,
    /// Output image: RGBA f32 linear OpenEXR; the PNG preview and OUT.manifest.json go beside it.
    #[arg(short, long, required_unless_present = "resume")]
    pub output: Option<PathBuf>,
    /// Journal directory: verified tiles are kept here, so the render can be resumed
    /// (default: OUT.journal beside the image).
    #[arg(long)]
    pub journal: Option<PathBuf>,
    /// Keep no journal: a crash loses every tile.
    #[arg(long, conflicts_with = "journal")]
    pub no_journal: bool,
    /// Continue the job journalled in DIR (scene, settings and output come from it).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["scene", "output", "journal"])]
    pub resume: Option<PathBuf>,
    /// Tile size in pixels.
    #[arg(long, default_value_t = 32)]
    pub tile_size: u32,
    /// Fraction of tiles confirmed by a second worker on another host (chosen by the
    /// coordinator); a disagreement is settled by the coordinator's own render.
    #[arg(long, default_value_t = 0.0)]
    pub verify_fraction: f64,
    /// Fraction of tiles the coordinator renders itself and compares: the check that a
    /// colluding set of token holders cannot pass (see docs/DISTRIBUTED.md).
    #[arg(long, default_value_t = 0.0)]
    pub verify_local: f64,
    /// Threads the coordinator renders its checks with.
    #[arg(long, default_value_t = 1)]
    pub verify_threads: usize,
    /// Seed of the verification samples (default: random, recorded in the manifest).
    #[arg(long)]
    pub verify_seed: Option<u64>,
    /// Accuracy preset, overriding the scene's [render] table.
    #[arg(long)]
    pub accuracy: Option<Accuracy>,
    /// BVH build preset for the workers (changes speed, never pixels).
    #[arg(long, default_value = "fast")]
    pub bvh: BvhPreset,
    /// Render these frames of an animation as one job of (frame, tile) work units:
    /// A..B (B inclusive), A..B:STEP, N or all. -o needs a run of # for the frame
    /// number (out_####.exr); each frame's EXR and PNG are written as it completes.
    #[arg(long, conflicts_with = "resume")]
    pub frames: Option<FrameSelection>,
    #[command(flatten)]
    pub net: NetArgs,
}

/// `kugel resume DIR`: `kugel serve --resume DIR`.
#[derive(Clone, Debug, clap::Args)]
pub struct ResumeArgs {
    /// The journal directory of the job.
    pub dir: PathBuf,
    /// BVH build preset for the workers (changes speed, never pixels).
    #[arg(long, default_value = "fast")]
    pub bvh: BvhPreset,
    #[command(flatten)]
    pub net: NetArgs,
}

/// Run a coordinator until the image is done; writes EXR, PNG and manifest.
pub fn run_serve(args: &ServeArgs) -> Result<()> {
    if let Some(dir) = &args.resume {
        return run_resume(&ResumeArgs {
            dir: dir.clone(),
            bvh: args.bvh,
            net: args.net.clone(),
        });
    }
    let scene_path = args.scene.as_ref().context("a scene file is required")?;
    let output = args.output.clone().context("-o OUT.exr is required")?;
    if let Some(sel) = args.frames {
        return run_serve_frames(args, scene_path, &output, sel);
    }
    // Validated and hashed streaming: the coordinator never holds the particles.
    let scene = scan(scene_path, CHUNK_SIZE).map_err(|e| anyhow!("{e}"))?;
    eprintln!(
        "scene {}: {} particles in {} file(s), {:.1} MB, content hash {}",
        scene_path.display(),
        scene.particles,
        scene.files.files.len() - 1,
        scene.files.total_bytes() as f64 / 1e6,
        scene.content_hash.to_hex()
    );
    let mut settings = RenderSettings::from_spec(&scene.render);
    if let Some(a) = args.accuracy {
        settings.accuracy = a;
        if scene.render.tolerance.is_none() {
            settings.tolerance = a.tolerance();
        }
    }
    check_output_dir(&output)?;
    let key = AuthKey::load(args.net.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let journal = match (&args.journal, args.no_journal) {
        (_, true) => None,
        (Some(j), false) => Some(j.clone()),
        (None, false) => Some(output.with_extension("journal")),
    };
    let spec = JobSpec {
        scene,
        scene_path: Some(std::fs::canonicalize(scene_path).unwrap_or_else(|_| scene_path.clone())),
        output: std::path::absolute(&output).unwrap_or_else(|_| output.clone()),
        settings,
        bvh: args.bvh,
        tile_size: args.tile_size,
        verify_fraction: args.verify_fraction,
        verify_local: args.verify_local,
        verify_seed: args.verify_seed,
        journal,
        journal_key: key.journal_key(),
        timing: args.net.timing()?,
        max_frame: MAX_FRAME,
        frames: Vec::new(),
        frame_outputs: Vec::new(),
    };
    serve_and_write(spec, key, &args.net, args.verify_threads)
}

/// `kugel serve --frames`: the animation as one job ([`crate::dist_frames`]).
fn run_serve_frames(args: &ServeArgs, scene_path: &Path, output: &Path, sel: FrameSelection) -> Result<()> {
    check_output_dir(output)?;
    let t0 = std::time::Instant::now();
    let job = dist_frames::prepare(scene_path, dist_frames::Frames::Selection(sel), CHUNK_SIZE)?;
    let frame_outputs = dist_frames::outputs(output, &job.plan.frames, args.net.no_png)?;
    eprintln!(
        "animation {}: {} frame(s) ({}), {} file(s), {:.1} MB, planned and scanned in {:.2} s, animation hash {}",
        scene_path.display(),
        job.frames.len(),
        crate::journal::frames_summary(&job.plan.frames),
        job.scan.files.files.len() - 1,
        job.scan.files.total_bytes() as f64 / 1e6,
        t0.elapsed().as_secs_f64(),
        job.scan.content_hash.to_hex()
    );
    let mut settings = RenderSettings::from_spec(&job.scan.render);
    if let Some(a) = args.accuracy {
        settings.accuracy = a;
        if job.scan.render.tolerance.is_none() {
            settings.tolerance = a.tolerance();
        }
    }
    let key = AuthKey::load(args.net.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let journal = match (&args.journal, args.no_journal) {
        (_, true) => None,
        (Some(j), false) => Some(j.clone()),
        (None, false) => Some(dist_frames::default_journal(output)),
    };
    let spec = JobSpec {
        scene: job.scan,
        scene_path: Some(std::fs::canonicalize(scene_path).unwrap_or_else(|_| scene_path.to_owned())),
        output: std::path::absolute(output).unwrap_or_else(|_| output.to_owned()),
        settings,
        bvh: args.bvh,
        tile_size: args.tile_size,
        verify_fraction: args.verify_fraction,
        verify_local: args.verify_local,
        verify_seed: args.verify_seed,
        journal,
        journal_key: key.journal_key(),
        timing: args.net.timing()?,
        max_frame: MAX_FRAME,
        frames: job.frames,
        frame_outputs: frame_outputs
            .into_iter()
            .map(|o| FrameOutput {
                exr: std::path::absolute(&o.exr).unwrap_or(o.exr),
                png: o.png.map(|p| std::path::absolute(&p).unwrap_or(p)),
            })
            .collect(),
    };
    serve_and_write(spec, key, &args.net, args.verify_threads)
}

/// Continue a journalled job.
pub fn run_resume(args: &ResumeArgs) -> Result<()> {
    let key = AuthKey::load(args.net.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let header = Journal::load_job(&args.dir, &key.journal_key())?;
    // The journal names the scene file; scan it again, and refuse to go on if it (or a
    // particle file it names) no longer hashes to the journal's scene.
    let scene_path = header
        .scene_path
        .clone()
        .with_context(|| format!("the journal in {} names no scene file", args.dir.display()))?;
    if !header.frames.is_empty() {
        // An animation: plan the journal's frames again and check they make its hash.
        let job = dist_frames::prepare(&scene_path, dist_frames::Frames::List(&header.frames), CHUNK_SIZE)
            .map_err(|e| anyhow!("resuming {}: {e}", args.dir.display()))?;
        dist_frames::check_resumable(&job, &header.scene_hash, &scene_path, &args.dir)?;
        let frame_outputs = dist_frames::outputs(&header.output, &header.frames, args.net.no_png)?;
        let spec = JobSpec {
            scene: job.scan,
            scene_path: header.scene_path.clone(),
            output: header.output.clone(),
            settings: header.settings,
            bvh: args.bvh,
            tile_size: header.tile_size,
            verify_fraction: header.verify_fraction,
            verify_local: header.verify_local,
            verify_seed: Some(header.verify_seed),
            journal: Some(args.dir.clone()),
            journal_key: key.journal_key(),
            timing: args.net.timing()?,
            max_frame: MAX_FRAME,
            frames: job.frames,
            frame_outputs,
        };
        check_output_dir(&spec.output)?;
        return serve_and_write(spec, key, &args.net, 1);
    }
    let scene = scan(&scene_path, CHUNK_SIZE).map_err(|e| anyhow!("resuming {}: {e}", args.dir.display()))?;
    if scene.content_hash.as_bytes() != &header.scene_hash {
        bail!(
            "{} (or a particle file it names) changed since the journal in {} was started: its content hash is {}, the journal's {}; restore the files, or start a new job with a new --journal directory",
            scene_path.display(),
            args.dir.display(),
            scene.content_hash.to_hex(),
            hex(&header.scene_hash)
        );
    }
    let spec = JobSpec {
        scene,
        scene_path: header.scene_path.clone(),
        output: header.output.clone(),
        settings: header.settings,
        bvh: args.bvh,
        tile_size: header.tile_size,
        verify_fraction: header.verify_fraction,
        verify_local: header.verify_local,
        verify_seed: Some(header.verify_seed),
        journal: Some(args.dir.clone()),
        journal_key: key.journal_key(),
        timing: args.net.timing()?,
        max_frame: MAX_FRAME,
        frames: Vec::new(),
        frame_outputs: Vec::new(),
    };
    check_output_dir(&spec.output)?;
    serve_and_write(spec, key, &args.net, 1)
}

fn check_output_dir(output: &Path) -> Result<()> {
    let dir = match output.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        bail!(
            "output folder {} does not exist; create it or choose another -o path",
            dir.display()
        );
    }
    // Probe now, not after the render: a file that can be created, written and removed.
    let probe = tempfile::Builder::new()
        .prefix(".kugel-write-probe")
        .tempfile_in(dir)
        .and_then(|mut f| {
            use std::io::Write;
            f.write_all(b"probe")?;
            f.as_file().sync_all()?;
            Ok(f)
        });
    match probe {
        Ok(f) => drop(f),
        Err(e) => bail!(
            "cannot write to the output folder {}: {e}; fix its permissions or choose another -o path",
            dir.display()
        ),
    }
    Ok(())
}

fn serve_and_write(spec: JobSpec, key: AuthKey, net: &NetArgs, verify_threads: usize) -> Result<()> {
    let output = spec.output.clone();
    let limits = serve::Limits {
        conns_per_addr: net.max_conns_per_addr.max(1),
        verify_threads: verify_threads.max(1),
        ..serve::Limits::default()
    };
    // The farm's progress on stderr: a bar on a terminal, a line every 5 s in a log.
    let progress: std::sync::Arc<dyn crate::progress::ProgressSink> =
        std::sync::Arc::new(crate::progress::Reporter::stderr(Duration::from_secs(5)));
    let job = Job::open(spec)?.with_progress(progress);
    let total = job.tile_count();
    let frames = job.frame_count();
    let animated = job.is_animation();
    if job.resumed > 0 {
        if animated {
            eprintln!(
                "resuming job {}: {} of {} work units (frame, tile) are journalled; {} of {frames} frames were complete, with their files checked and kept",
                hex(&job.job_id()),
                job.resumed,
                total,
                job.frames_kept
            );
        } else {
            eprintln!(
                "resuming job {}: {} of {} tiles are journalled",
                hex(&job.job_id()),
                job.resumed,
                total
            );
        }
    }
    let rt = tokio::runtime::Runtime::new()?;
    let rendered = rt.block_on(async {
        let listener = TcpListener::bind(&net.listen)
            .await
            .with_context(|| format!("cannot listen on {}", net.listen))?;
        // Scripts and tests read the actual address (port 0 picks a free one) from here.
        println!("listening on {}", listener.local_addr()?);
        use std::io::Write;
        std::io::stdout().flush()?;
        serve::run(listener, key, job, limits, shutdown_signal()).await
    })?;
    let mpath = manifest_path(&output);
    if animated {
        rendered.manifest.write(&mpath)?;
        eprintln!(
            "wrote {frames} frames ({}) and {}: {} work units ({} rendered in this run, {} from the journal), scene files sent {:.1} MB, frames hash {}",
            output.display(),
            mpath.display(),
            total,
            rendered.committed,
            rendered.resumed,
            rendered.scene_bytes_sent as f64 / 1e6,
            rendered.manifest.image_hash
        );
        report_incidents(&rendered.manifest);
        return Ok(());
    }
    rendered.image.write_exr(&output)?;
    if !net.no_png {
        rendered.image.write_png(&output.with_extension("png"))?;
    }
    rendered.manifest.write(&mpath)?;
    eprintln!(
        "wrote {} and {}: {} tiles ({} rendered in this run, {} from the journal), scene files sent {:.1} MB, image hash {}",
        output.display(),
        mpath.display(),
        total,
        rendered.committed,
        rendered.resumed,
        rendered.scene_bytes_sent as f64 / 1e6,
        rendered.manifest.image_hash
    );
    report_incidents(&rendered.manifest);
    Ok(())
}

/// Faults and protocol violations of a finished job, on stderr.
fn report_incidents(m: &Manifest) {
    for f in &m.faults {
        eprintln!(
            "faulty worker {} ({}): tile {} hashed {} where the coordinator's own render has {}; its host was excluded",
            f.worker, f.address, f.tile, f.its_hash, f.accepted_hash
        );
    }
    for i in &m.incidents {
        eprintln!(
            "protocol violation {} x{} from {} {}: {}",
            i.kind, i.count, i.address, i.worker, i.detail
        );
    }
}

/// Completes on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => {
                let _ = ctrl_c.await;
                return;
            }
        };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

/// `kugel verify` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct VerifyArgs {
    /// The manifest written beside the image (OUT.manifest.json).
    pub manifest: PathBuf,
    /// The image (default: OUT.exr beside the manifest).
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// How many tiles to re-render (at least 1).
    #[arg(long, default_value_t = 8)]
    pub sample: usize,
    /// Seed of the sample (default: random; printed so the check can be repeated).
    #[arg(long)]
    pub seed: Option<u64>,
    /// The scene file, if it moved since the render (default: the path in the manifest).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Rendering threads; default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
}

/// `splitmix64`: a tiny, well-mixed generator for picking the sample.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `n` distinct tile indices out of `total`, chosen by `seed` (partial Fisher–Yates).
pub fn sample_tiles(seed: u64, total: usize, n: usize) -> Vec<u32> {
    let mut idx: Vec<u32> = (0..total as u32).collect();
    let mut state = seed;
    let n = n.min(total);
    for i in 0..n {
        let j = i + (splitmix64(&mut state) % (total - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx.truncate(n);
    idx.sort_unstable();
    idx
}

/// Re-render a seeded sample of tiles and compare with the manifest. Returns the report
/// text; an error if any tile differs or the manifest is inconsistent.
pub fn run_verify(args: &VerifyArgs) -> Result<String> {
    if args.sample == 0 {
        bail!("--sample 0 would re-render nothing and prove nothing; use --sample 1 or more");
    }
    let m = Manifest::read(&args.manifest)?;
    let scene_path = args
        .scene
        .clone()
        .or_else(|| m.scene_path.clone())
        .context("the manifest names no scene file; pass --scene PATH")?;
    if !m.frames.is_empty() {
        if args.image.is_some() {
            bail!("--image is for a still: an animation's manifest names each frame's EXR (beside the manifest)");
        }
        let seed = args
            .seed
            .unwrap_or_else(|| u64::from_le_bytes(kugel_protocol::random_bytes::<8>()));
        return dist_frames::verify(&m, &args.manifest, &scene_path, args.sample, seed, args.threads);
    }
    let scene = Scene::load(&scene_path).map_err(|e| anyhow!("{e}"))?;
    if scene.content_hash().to_hex().as_str() != m.scene_hash {
        bail!(
            "{} has scene hash {}, the manifest's is {}: the scene changed since the render (or pass the right one with --scene)",
            scene_path.display(),
            scene.content_hash().to_hex(),
            m.scene_hash
        );
    }
    if m.renderer_version != kugel_shared::RENDERER_VERSION {
        eprintln!(
            "note: rendered by renderer {}, verifying with {}",
            m.renderer_version,
            kugel_shared::RENDERER_VERSION
        );
    }
    let grid = Tile::grid(m.width, m.height, m.tile_size);
    let mut hashes = Vec::with_capacity(m.tiles.len());
    for (i, (t, e)) in grid.iter().zip(&m.tiles).enumerate() {
        let h = kugel_protocol::parse_hex::<32>(&e.hash)
            .with_context(|| format!("manifest tile {i}: bad hash {:?}", e.hash))?;
        if e.index as usize != i || (e.x0, e.y0, e.width, e.height) != (t.x0, t.y0, t.width, t.height) {
            bail!(
                "manifest tile {i} does not match the {}-pixel grid of a {}x{} image",
                m.tile_size,
                m.width,
                m.height
            );
        }
        hashes.push(h);
    }
    if hashes.len() != grid.len() {
        bail!("the manifest lists {} tiles, the grid has {}", hashes.len(), grid.len());
    }
    if tiles_root(&hashes).to_hex().as_str() != m.tiles_root {
        bail!("the manifest's tiles_root does not match its tile hashes: the manifest was edited or damaged");
    }
    // The image file itself: every tile's canonical bytes and the whole image's hash.
    let image_path = match &args.image {
        Some(p) => p.clone(),
        None => image_beside(&args.manifest)?,
    };
    if !image_path.is_file() {
        bail!(
            "image {} is missing: the manifest describes an image that is not there (pass --image PATH if it moved)",
            image_path.display()
        );
    }
    let image = Image::read_exr(&image_path).map_err(|e| anyhow!(e))?;
    if (image.width, image.height) != (m.width, m.height) {
        bail!(
            "{} is {}x{}, the manifest's image is {}x{}",
            image_path.display(),
            image.width,
            image.height,
            m.width,
            m.height
        );
    }
    let changed: Vec<u32> = grid
        .iter()
        .enumerate()
        .filter(|(i, t)| image.tile(t).hash().as_bytes() != &hashes[*i])
        .map(|(i, _)| i as u32)
        .collect();
    if !changed.is_empty() {
        bail!(
            "{}: {} tile(s) differ from the manifest's hashes: {:?}{}; the image was changed after the render",
            image_path.display(),
            changed.len(),
            &changed[..changed.len().min(16)],
            if changed.len() > 16 { " ..." } else { "" }
        );
    }
    if image.hash().to_hex().as_str() != m.image_hash {
        bail!(
            "{}: image hash {} differs from the manifest's image_hash {}: the manifest was edited",
            image_path.display(),
            image.hash().to_hex(),
            m.image_hash
        );
    }
    eprintln!(
        "{}: all {} tiles and the image hash match the manifest",
        image_path.display(),
        grid.len()
    );
    let seed = args
        .seed
        .unwrap_or_else(|| u64::from_le_bytes(kugel_protocol::random_bytes::<8>()));
    eprintln!("verify seed: {seed} (repeat this check with --seed {seed})");
    let picks = sample_tiles(seed, grid.len(), args.sample);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()?;
    let prepared = pool.install(|| PreparedScene::new(scene, BvhPreset::default()));
    let results: Vec<(u32, blake3::Hash)> = pool.install(|| {
        use rayon::prelude::*;
        picks
            .par_iter()
            .map(|&i| (i, render_tile(&prepared, &m.settings, grid[i as usize]).hash()))
            .collect()
    });
    let mut report = String::new();
    let mut bad = Vec::new();
    for (i, h) in &results {
        let ok = h.as_bytes() == &hashes[*i as usize];
        report.push_str(&format!("tile {i}: {}\n", if ok { "ok" } else { "MISMATCH" }));
        if !ok {
            bad.push(*i);
        }
    }
    if !bad.is_empty() {
        bail!(
            "{report}{} of {} sampled tiles differ from the manifest: {:?} (seed {seed})",
            bad.len(),
            results.len(),
            bad
        );
    }
    report.push_str(&format!(
        "{} of {} tiles re-rendered, all match the manifest and the image file (seed {seed})\n",
        results.len(),
        grid.len()
    ));
    Ok(report)
}

/// `kugel token` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct TokenArgs {
    /// Write the token to this file (created with permissions 0600; refused if it
    /// exists) instead of printing it.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
}

/// Make a new shared token: 256 bits from the operating system's random generator.
pub fn run_token(args: &TokenArgs) -> Result<String> {
    let token = kugel_protocol::random_token();
    match &args.output {
        None => Ok(format!("{token}\n")),
        Some(path) => {
            use std::io::Write;
            let mut opts = std::fs::OpenOptions::new();
            opts.write(true).create_new(true);
            #[cfg(unix)]
            {
                use std::os::unix::fs::OpenOptionsExt;
                opts.mode(0o600);
            }
            let mut f = opts
                .open(path)
                .with_context(|| format!("cannot create token file {} (it must not exist yet)", path.display()))?;
            f.write_all(format!("{token}\n").as_bytes())
                .and_then(|_| f.sync_all())
                .with_context(|| format!("cannot write token file {}", path.display()))?;
            Ok(format!(
                "wrote a new token to {}; give it to the coordinator and every worker with --token-file\n",
                path.display()
            ))
        }
    }
}

/// The image a manifest describes: `OUT.manifest.json` → `OUT.exr`.
fn image_beside(manifest: &Path) -> Result<PathBuf> {
    let name = manifest
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_suffix(".manifest.json"))
        .with_context(|| {
            format!(
                "{} is not named OUT.manifest.json; pass the image with --image PATH",
                manifest.display()
            )
        })?;
    Ok(manifest.with_file_name(format!("{name}.exr")))
}

/// `kugel status` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct StatusArgs {
    /// The coordinator's address, HOST:PORT.
    pub addr: String,
    /// File holding the shared token; default: the KUGEL_TOKEN environment variable.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Ask a coordinator for its progress; the report text.
pub fn run_status(args: &StatusArgs) -> Result<String> {
    let key = AuthKey::load(args.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let report = rt.block_on(async {
        let stream = tokio::time::timeout(Duration::from_secs(10), tokio::net::TcpStream::connect(&args.addr))
            .await
            .map_err(|_| anyhow!("timed out connecting to {}", args.addr))?
            .with_context(|| format!("cannot connect to {}", args.addr))?;
        let mut conn = client_handshake(stream, &key, Role::Status, "kugel status", 0).await?;
        conn.send(&WorkerMsg::StatusQuery).await?;
        match kugel_protocol::expect_frame::<_, CoordMsg>(&mut conn, "Status", Duration::from_secs(10)).await? {
            CoordMsg::Status(r) => Ok(r),
            CoordMsg::Refused { reason } => Err(anyhow!("the coordinator refused: {reason}")),
            other => Err(anyhow!("unexpected answer {}", kugel_protocol::coord_msg_name(&other))),
        }
    })?;
    if args.json {
        return Ok(serde_json::to_string_pretty(&serde_json::json!({
            "job_id": hex(&report.job_id),
            "tiles_total": report.tiles_total,
            "tiles_done": report.tiles_done,
            "tiles_leased": report.tiles_leased,
            "tiles_per_second": report.tiles_per_second,
            "eta_seconds": report.eta_seconds,
            "workers": report.workers.iter().map(|w| serde_json::json!({
                "id": w.id, "name": w.name, "address": w.address, "threads": w.threads,
                "connected": w.connected, "tiles_submitted": w.tiles_submitted, "excluded": w.excluded,
                "scene_bytes_fetched": w.scene_bytes_fetched,
            })).collect::<Vec<_>>(),
        }))? + "\n");
    }
    let pct = 100.0 * report.tiles_done as f64 / report.tiles_total.max(1) as f64;
    let eta = report
        .eta_seconds
        .map(|s| format!("{s:.0} s"))
        .unwrap_or_else(|| "unknown".into());
    let mut out = format!(
        "job {}: {}/{} tiles done ({pct:.1}%), {} leased, {:.1} tiles/s, ETA {eta}\n",
        hex(&report.job_id),
        report.tiles_done,
        report.tiles_total,
        report.tiles_leased,
        report.tiles_per_second
    );
    let connected = report.workers.iter().filter(|w| w.connected).count();
    out.push_str(&format!(
        "workers: {connected} connected, {} seen\n",
        report.workers.len()
    ));
    for w in &report.workers {
        out.push_str(&format!(
            "  {:>4} {:<24} {:<21} {:>3} threads {:>8} tiles{}{}\n",
            w.id,
            kugel_protocol::escape(&w.name),
            kugel_protocol::escape(&w.address),
            w.threads,
            w.tiles_submitted,
            if w.connected { "" } else { " (left)" },
            if w.excluded { " EXCLUDED (faulty)" } else { "" }
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_distinct_seeded_and_bounded() {
        let a = sample_tiles(42, 100, 10);
        assert_eq!(a, sample_tiles(42, 100, 10));
        assert_ne!(a, sample_tiles(43, 100, 10));
        let mut d = a.clone();
        d.dedup();
        assert_eq!(d.len(), 10);
        assert!(a.iter().all(|&i| i < 100));
        assert_eq!(sample_tiles(1, 3, 10), vec![0, 1, 2]);
    }
}
