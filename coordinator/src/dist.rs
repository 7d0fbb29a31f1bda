//! `kugel serve`, `kugel resume`, `kugel verify`, `kugel status`: the distributed
//! subcommands. Each has an argument struct (clap) and a `run_*` function.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use kugel_protocol::{client_handshake, hex, AuthKey, CoordMsg, Role, WorkerMsg, MAX_FRAME};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::content::CHUNK_SIZE;
use kugel_shared::scene_source::{scan, SceneScan};
use kugel_shared::settings::{Accuracy, RenderSettings};
use tokio::net::TcpListener;

pub use crate::verify::{run_verify, sample_tiles, VerifyArgs};

use crate::dist_frames;
use crate::journal::Journal;
use crate::manifest::{manifest_path, Manifest};
use crate::serve::{self, FrameOutput, Job, JobSpec, Timing};
use kugel_shared::animation::{FrameScene, FrameSelection};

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
    /// Accuracy preset, overriding the scene's `[render]` table.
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
    crate::cli::warn_if_no_particles(scene.particles, scene.visible);
    check_outputs(&output, &[], args.net.no_png)?;
    let key = AuthKey::load(args.net.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let spec = serve_spec(args, scene, scene_path, &output, &key, Vec::new(), Vec::new())?;
    serve_and_write(spec, key, &args.net, args.verify_threads)
}

/// The job `kugel serve` runs, a still or an animation: the scene's settings with
/// `--accuracy` over them, the journal (`--journal`, else beside the output: `OUT.journal`
/// for a still, the animation's default; none with `--no-journal`), absolute paths, and
/// the verification and network options.
fn serve_spec(
    args: &ServeArgs,
    scene: SceneScan,
    scene_path: &Path,
    output: &Path,
    key: &AuthKey,
    frames: Vec<FrameScene>,
    frame_outputs: Vec<FrameOutput>,
) -> Result<JobSpec> {
    let mut settings = RenderSettings::from_spec(&scene.render);
    if let Some(a) = args.accuracy {
        settings.accuracy = a;
        if scene.render.tolerance.is_none() {
            settings.tolerance = a.tolerance();
        }
    }
    let journal = match (&args.journal, args.no_journal) {
        (_, true) => None,
        (Some(j), false) => Some(j.clone()),
        (None, false) if frames.is_empty() => Some(output.with_extension("journal")),
        (None, false) => Some(dist_frames::default_journal(output)),
    };
    Ok(JobSpec {
        scene,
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
        frames,
        frame_outputs,
    })
}

/// `kugel serve --frames`: the animation as one job ([`crate::dist_frames`]).
fn run_serve_frames(args: &ServeArgs, scene_path: &Path, output: &Path, sel: FrameSelection) -> Result<()> {
    crate::outputs::check_output_path(output, "-o")?;
    let t0 = std::time::Instant::now();
    let job = dist_frames::prepare(scene_path, dist_frames::Frames::Selection(sel), CHUNK_SIZE)?;
    let frame_outputs = dist_frames::outputs(output, &job.plan.frames, args.net.no_png)?;
    check_outputs(output, &frame_outputs, args.net.no_png)?;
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
    let key = AuthKey::load(args.net.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let frame_outputs = frame_outputs
        .into_iter()
        .map(|o| FrameOutput {
            exr: std::path::absolute(&o.exr).unwrap_or(o.exr),
            png: o.png.map(|p| std::path::absolute(&p).unwrap_or(p)),
        })
        .collect();
    let spec = serve_spec(args, job.scan, scene_path, output, &key, job.frames, frame_outputs)?;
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
    // An animation: plan the journal's frames again and check they make its hash; a
    // still: scan the scene and check its content hash.
    let (scene, frames, frame_outputs) = if !header.frames.is_empty() {
        let job = dist_frames::prepare(&scene_path, dist_frames::Frames::List(&header.frames), CHUNK_SIZE)
            .map_err(|e| anyhow!("resuming {}: {e}", args.dir.display()))?;
        dist_frames::check_resumable(&job, &header.scene_hash, &scene_path, &args.dir)?;
        let frame_outputs = dist_frames::outputs(&header.output, &header.frames, args.net.no_png)?;
        (job.scan, job.frames, frame_outputs)
    } else {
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
        (scene, Vec::new(), Vec::new())
    };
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
        frames,
        frame_outputs,
    };
    check_outputs(&spec.output, &spec.frame_outputs, args.net.no_png)?;
    serve_and_write(spec, key, &args.net, 1)
}

/// Every file the job will write (the EXR, PNG and manifest of a still; each frame's EXR
/// and PNG and the manifest of an animation), checked before it starts
/// ([`crate::outputs`]).
fn check_outputs(output: &Path, frames: &[FrameOutput], no_png: bool) -> Result<()> {
    let mut paths = vec![manifest_path(output)];
    if frames.is_empty() {
        paths.push(output.to_owned());
        if !no_png {
            paths.push(output.with_extension("png"));
        }
    }
    for f in frames {
        paths.push(f.exr.clone());
        paths.extend(f.png.clone());
    }
    crate::outputs::check_output_paths(paths.iter().map(PathBuf::as_path), "-o")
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
        // A coordinator drops a handshake it will not take without a word (another
        // token, or its cap on connections in their handshake is full): say both.
        let mut conn = client_handshake(stream, &key, Role::Status, "kugel status", 0)
            .await
            .with_context(|| {
                format!(
                    "no handshake with {}: the coordinator closes one that has another token, or when too many connections are in their handshake (retry in a few seconds)",
                    args.addr
                )
            })?;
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
