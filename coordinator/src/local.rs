//! `kugel render` on one machine, distributed: a coordinator on a loopback port and
//! local `kugel-worker` processes, with a random token per run passed by environment.
//! The image is bit-identical to an in-process render (MODEL.md §8).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use kugel_protocol::{random_token, AuthKey, TOKEN_ENV};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::content::CHUNK_SIZE;
use kugel_shared::image::Image;
use kugel_shared::scene_source::{self, SceneScan};
use kugel_shared::settings::RenderSettings;
use tokio::net::TcpListener;

use crate::progress::{ProgressSink, Reporter};
use crate::serve::{self, Job, JobSpec, Rendered};

/// Overrides the path of the worker binary.
pub const WORKER_BIN_ENV: &str = "KUGEL_WORKER_BIN";

/// How to split a local render.
#[derive(Clone, Debug)]
pub struct LocalOptions {
    /// Worker processes (at least 1).
    pub workers: usize,
    /// Render threads per worker; default: the cores divided among the workers.
    pub threads_per_worker: Option<usize>,
    pub tile_size: u32,
    pub bvh: BvhPreset,
    /// Fraction of tiles rendered twice (needs two workers or more).
    pub verify_fraction: f64,
    /// Journal directory, to make the render resumable.
    pub journal: Option<PathBuf>,
    /// Show progress on stderr (a bar on a terminal, else a line every few seconds).
    pub progress: bool,
    /// Workers log at info level (else warnings and errors only, unless `RUST_LOG` says).
    pub verbose: bool,
    /// Extra arguments for every `kugel-worker` (tests: `--no-shared-paths`).
    pub worker_args: Vec<String>,
    /// The frame limit (tests make it small; see `JobSpec::max_frame`).
    pub max_frame: u32,
    /// An animation's frames and where each goes (`kugel render --frames`): one job of
    /// (frame, tile) work units, the workers loading each frame once (see
    /// `crate::dist_frames`). Empty for a still.
    pub frames: Vec<kugel_shared::animation::FrameScene>,
    pub frame_outputs: Vec<serve::FrameOutput>,
}

impl Default for LocalOptions {
    fn default() -> Self {
        LocalOptions {
            workers: 1,
            threads_per_worker: None,
            tile_size: 32,
            bvh: BvhPreset::default(),
            verify_fraction: 0.0,
            journal: None,
            progress: false,
            verbose: false,
            worker_args: Vec::new(),
            max_frame: kugel_protocol::MAX_FRAME,
            frames: Vec::new(),
            frame_outputs: Vec::new(),
        }
    }
}

/// The `kugel-worker` binary: `$KUGEL_WORKER_BIN`, else beside the current executable
/// (or one folder up, for test binaries in `target/*/deps`).
pub fn worker_binary() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os(WORKER_BIN_ENV) {
        let p = PathBuf::from(p);
        if !p.is_file() {
            bail!("{WORKER_BIN_ENV}={} is not a file", p.display());
        }
        return Ok(p);
    }
    let exe = std::env::current_exe().context("locating the current executable")?;
    let name = format!("kugel-worker{}", std::env::consts::EXE_SUFFIX);
    let dir = exe.parent().context("the current executable has no folder")?;
    for d in [Some(dir), dir.parent()].into_iter().flatten() {
        let p = d.join(&name);
        if p.is_file() {
            return Ok(p);
        }
    }
    bail!(
        "cannot find {name} beside {}; build it (cargo build --release -p kugel-worker) or set {WORKER_BIN_ENV}",
        exe.display()
    )
}

/// The most worker processes one machine's render starts.
pub const MAX_LOCAL_WORKERS: usize = 256;

/// Render `scene_path` with `opts.workers` local worker processes; the image.
pub fn render_distributed(scene_path: &Path, settings: &RenderSettings, opts: &LocalOptions) -> Result<Image> {
    render_distributed_full(scene_path, settings, opts).map(|r| r.image)
}

/// As [`render_distributed`], with the manifest and counts.
pub fn render_distributed_full(scene_path: &Path, settings: &RenderSettings, opts: &LocalOptions) -> Result<Rendered> {
    let chunk = kugel_shared::content::chunk_size_within(opts.max_frame as u64 / 2).min(CHUNK_SIZE);
    let scene = scene_source::scan(scene_path, chunk).map_err(|e| anyhow::anyhow!("{e}"))?;
    render_scene_distributed(scene, scene_path, settings, opts)
}

/// [`render_distributed_full`] for a scene already scanned from `scene_path`
/// (`scene_source::scan`): the coordinator never loads the particles, the workers
/// read the files.
pub fn render_scene_distributed(
    scene: SceneScan,
    scene_path: &Path,
    settings: &RenderSettings,
    opts: &LocalOptions,
) -> Result<Rendered> {
    if opts.workers == 0 {
        bail!("--workers must be at least 1");
    }
    if opts.workers > MAX_LOCAL_WORKERS {
        bail!(
            "--workers {}: at most {MAX_LOCAL_WORKERS} local worker processes; for more, run kugel serve and start kugel-worker on other machines",
            opts.workers
        );
    }
    if let Some(t) = opts.threads_per_worker {
        crate::cli::check_threads(t)?;
    }
    if opts.verify_fraction > 0.0 && opts.workers < 2 {
        bail!("--verify-fraction needs two workers or more (a tile is checked on a different worker); use --workers 2");
    }
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads = opts.threads_per_worker.unwrap_or((cores / opts.workers).max(1));
    let worker_bin = worker_binary()?;
    let token = random_token();
    let key = AuthKey::from_token(&token).map_err(|e| anyhow::anyhow!(e))?;
    let mut job = Job::open(JobSpec {
        scene_path: std::fs::canonicalize(scene_path).ok(),
        bvh: opts.bvh,
        tile_size: opts.tile_size,
        verify_fraction: opts.verify_fraction,
        journal: opts.journal.clone(),
        max_frame: opts.max_frame,
        frames: opts.frames.clone(),
        frame_outputs: opts.frame_outputs.clone(),
        ..JobSpec::new(scene, *settings, key.journal_key())
    })?;
    if opts.progress {
        let sink: Arc<dyn ProgressSink> = Arc::new(Reporter::stderr(Duration::from_secs(5)));
        job = job.with_progress(sink);
    }
    // The coordinator needs little: two runtime threads leave the cores to the workers.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = TcpListener::bind("127.0.0.1:0").await.context("binding a loopback port")?;
        let addr = listener.local_addr()?.to_string();
        let mut children = Vec::new();
        for i in 0..opts.workers {
            let mut cmd = tokio::process::Command::new(&worker_bin);
            // Each local worker connects from its own loopback address (127.0.0.2, ...), so
            // that the coordinator, which counts votes per host, lets them confirm each
            // other's tiles (--verify-fraction).
            let source = std::net::Ipv4Addr::from(u32::from(std::net::Ipv4Addr::new(127, 0, 0, 2)) + i as u32);
            cmd.args(["--connect", &addr, "--threads", &threads.to_string(), "--name", &format!("local-{i}")])
                .args(["--source-addr", &source.to_string()])
                .args(&opts.worker_args)
                .env(TOKEN_ENV, &token)
                .env(
                    "RUST_LOG",
                    std::env::var("RUST_LOG").unwrap_or_else(|_| if opts.verbose { "info" } else { "warn" }.into()),
                )
                .stdin(std::process::Stdio::null())
                .kill_on_drop(true);
            children.push(cmd.spawn().with_context(|| format!("starting {}", worker_bin.display()))?);
        }
        let exits = Arc::new(Mutex::new(Vec::new()));
        let all_exited = {
            let exits = exits.clone();
            let mut children = std::mem::take(&mut children);
            let waiter = async move {
                for c in children.iter_mut() {
                    let s = c.wait().await;
                    exits.lock().unwrap_or_else(|p| p.into_inner()).push(format!("{s:?}"));
                }
                children
            };
            tokio::spawn(waiter)
        };
        let abort = all_exited.abort_handle();
        let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
        let watcher = tokio::spawn(async move {
            // Fires only if every worker exits while the job is still running.
            let r = all_exited.await;
            let _ = done_tx.send(());
            r
        });
        let result = serve::run(listener, key, job, serve::Limits::default(), async {
            let _ = done_rx.await;
        })
        .await;
        match result {
            Ok(r) => {
                // Workers exit on `Done`; give them a moment, then make sure.
                if tokio::time::timeout(Duration::from_secs(10), watcher).await.is_err() {
                    abort.abort();
                }
                Ok(r)
            }
            Err(e) => {
                abort.abort();
                let exits = exits.lock().unwrap_or_else(|p| p.into_inner()).clone();
                if exits.len() == opts.workers {
                    bail!("all {} worker process(es) exited before the render finished ({}); their messages are above: {e}", opts.workers, exits.join(", "));
                }
                Err(e)
            }
        }
    })
}
