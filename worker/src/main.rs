//! `kugel-worker --connect ADDR`: render tiles for a coordinator (see the library).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, Result};
use clap::Parser;
use kugel_protocol::AuthKey;

#[derive(Parser)]
#[command(
    name = "kugel-worker",
    version,
    about = "Render tiles for a `kugel serve` coordinator"
)]
struct Args {
    /// The coordinator's address, HOST:PORT.
    #[arg(long)]
    connect: String,
    /// Rendering threads; default: all cores.
    #[arg(long)]
    threads: Option<usize>,
    /// File holding the shared token; default: the KUGEL_TOKEN environment variable.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Name shown in the coordinator's logs and `kugel status`; default: HOST:PID.
    #[arg(long)]
    name: Option<String>,
    /// Keep the scene's files here by BLAKE3 hash, so a later job or a reconnect fetches
    /// nothing it has (an interrupted download resumes).
    #[arg(long)]
    cache_dir: Option<PathBuf>,
    /// Always fetch the scene's files from the coordinator, even where this machine sees
    /// them at the coordinator's paths (a shared file system).
    #[arg(long)]
    no_shared_paths: bool,
    /// Connect from this local address (on a host with several networks).
    #[arg(long)]
    source_addr: Option<std::net::IpAddr>,
    /// Seconds to keep trying to reach the coordinator.
    #[arg(long, default_value_t = 60)]
    connect_timeout: u64,
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("kugel-worker: error: {}", kugel_shared::api::error_text(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> Result<()> {
    let key = AuthKey::load(args.token_file.as_deref()).map_err(|e| anyhow!(e))?;
    let mut opts = kugel_worker::WorkerOptions::from_env(args.threads)?;
    if let Some(n) = args.name {
        opts.name = n;
    }
    opts.cache_dir = args.cache_dir;
    opts.shared_paths = !args.no_shared_paths;
    // One runtime thread is plenty: it only moves messages; tiles render on rayon.
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let stream = kugel_worker::connect(
            &args.connect,
            Duration::from_secs(args.connect_timeout),
            args.source_addr,
        )
        .await?;
        kugel_worker::run(stream, &key, &opts).await.map(|_| ())
    })
}
