//! Coordinator throughput: how many verified tile results per second `serve::run`
//! accepts from simulated workers over loopback TCP.
//!
//! The simulated workers do the real protocol (handshake, token proof, leases, results
//! with hashes) but send precomputed tiles, so the coordinator is the bottleneck: every
//! result is decoded, re-hashed, checked against its lease and grid, voted on and
//! (with `--journal`) written and fsynced in group commits.
//!
//!     cargo run --release -p kugel-coordinator --example coord_bench -- \
//!         [--width 2048] [--height 1024] [--tile-size 8] [--workers 4] [--journal] [--verify-fraction F]

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use kugel_coordinator::serve::{self, Job, JobSpec, Timing};
use kugel_protocol::{client_handshake, expect_frame, AuthKey, Bytes, CoordMsg, Role, TileResult, WorkerMsg};
use kugel_shared::image::{Pixel, Tile, TileImage};
use kugel_shared::settings::RenderSettings;
use kugel_shared::Scene;
use tokio::net::{TcpListener, TcpStream};

struct Args {
    width: u32,
    height: u32,
    tile_size: u32,
    workers: usize,
    journal: bool,
    verify_fraction: f64,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        width: 2048,
        height: 1024,
        tile_size: 8,
        workers: 4,
        journal: false,
        verify_fraction: 0.0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().ok_or_else(|| anyhow!("{flag} needs a value"));
        match flag.as_str() {
            "--width" => a.width = val()?.parse()?,
            "--height" => a.height = val()?.parse()?,
            "--tile-size" => a.tile_size = val()?.parse()?,
            "--workers" => a.workers = val()?.parse()?,
            "--verify-fraction" => a.verify_fraction = val()?.parse()?,
            "--journal" => a.journal = true,
            other => bail!("unknown option {other}"),
        }
    }
    Ok(a)
}

/// A simulated worker: real protocol, precomputed tiles.
async fn sim_worker(addr: String, key: AuthKey, tiles: Arc<Vec<(Bytes, [u8; 32])>>, id: usize) -> Result<u64> {
    let stream = TcpStream::connect(&addr).await?;
    stream.set_nodelay(true)?;
    let mut conn = client_handshake(stream, &key, Role::Worker, &format!("sim-{id}"), 1).await?;
    let info = match expect_frame::<_, CoordMsg>(&mut conn, "Welcome", Duration::from_secs(10)).await? {
        CoordMsg::Welcome(i) => i,
        other => bail!("expected Welcome, got {other:?}"),
    };
    // The scene is "cached": no download.
    conn.send(&WorkerMsg::Ready {
        scene_hash: info.scene_hash,
    })
    .await?;
    conn.send(&WorkerMsg::Request { max: 256 }).await?;
    let mut sent = 0u64;
    loop {
        match conn.read_frame::<CoordMsg>().await? {
            Some(CoordMsg::Lease { tiles: leased, .. }) => {
                let n = leased.len() as u32;
                for t in leased {
                    let (img, hash) = &tiles[t.index as usize];
                    conn.write_frame(&WorkerMsg::Result(TileResult {
                        job_id: info.job_id,
                        index: t.index,
                        hash: *hash,
                        canonical: img.clone(),
                    }))?;
                    sent += 1;
                }
                conn.write_frame(&WorkerMsg::Request { max: n })?;
                conn.flush().await?;
            }
            Some(CoordMsg::Wait { retry_ms }) => {
                tokio::time::sleep(Duration::from_millis(retry_ms as u64)).await;
                conn.send(&WorkerMsg::Request { max: 256 }).await?;
            }
            Some(CoordMsg::Done) | None => return Ok(sent),
            Some(other) => bail!("unexpected {other:?}"),
        }
    }
}

fn main() -> Result<()> {
    let args = parse_args()?;
    let text = format!(
        "[image]\nwidth = {}\nheight = {}\n[camera]\neye = [0.0, 0.0, 5.0]\nlook_at = [0.0, 0.0, 0.0]\n",
        args.width, args.height
    );
    let scene = Scene::from_toml_str(&text, Path::new("bench.toml"), Path::new("."))?;
    let grid = Tile::grid(args.width, args.height, args.tile_size);
    // Precompute each tile's pixels (distinct per tile) and hash.
    let tiles: Arc<Vec<(Bytes, [u8; 32])>> = Arc::new(
        grid.iter()
            .enumerate()
            .map(|(i, &tile)| {
                let v = i as f32 * 1e-6;
                let img = TileImage {
                    tile,
                    pixels: vec![
                        Pixel {
                            rgba: [v, 0.5, 0.25, 1.0],
                            error: 0.0
                        };
                        tile.pixel_count()
                    ],
                };
                let h = *img.hash().as_bytes();
                (Bytes(img.canonical_bytes()), h)
            })
            .collect(),
    );
    let journal_dir = tempfile::tempdir()?;
    let job = Job::open(JobSpec {
        scene,
        scene_path: None,
        output: "bench.exr".into(),
        settings: RenderSettings::default(),
        bvh: Default::default(),
        tile_size: args.tile_size,
        verify_fraction: args.verify_fraction,
        verify_seed: Some(1),
        journal: args.journal.then(|| journal_dir.path().join("journal")),
        timing: Timing::default(),
    })?;
    let token = kugel_protocol::random_token();
    let key = AuthKey::from_token(&token).map_err(|e| anyhow!(e))?;
    let coord_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let listener = coord_rt.block_on(TcpListener::bind("127.0.0.1:0"))?;
    let addr = listener.local_addr()?.to_string();
    // The simulated workers get their own runtime thread, as separate processes would.
    let workers = {
        let (addr, key, tiles, n) = (addr.clone(), key.clone(), tiles.clone(), args.workers);
        std::thread::spawn(move || -> Result<u64> {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            rt.block_on(async move {
                let handles: Vec<_> = (0..n)
                    .map(|i| tokio::spawn(sim_worker(addr.clone(), key.clone(), tiles.clone(), i)))
                    .collect();
                let mut total = 0;
                for h in handles {
                    total += h.await??;
                }
                Ok(total)
            })
        })
    };
    let t0 = Instant::now();
    let rendered = coord_rt.block_on(serve::run(listener, key, job, std::future::pending()))?;
    let secs = t0.elapsed().as_secs_f64();
    let sent = workers.join().map_err(|_| anyhow!("worker thread panicked"))??;
    let n = grid.len();
    println!(
        "{} tiles of {}x{} px ({} B canonical each), {} simulated workers, journal {}, verify fraction {}: \
         {} results received, {} verified tiles committed in {:.3} s = {:.0} verified tiles/s",
        n,
        args.tile_size,
        args.tile_size,
        16 + 20 * args.tile_size * args.tile_size,
        args.workers,
        if args.journal { "on (fsync per batch)" } else { "off" },
        args.verify_fraction,
        sent,
        rendered.committed,
        secs,
        rendered.committed as f64 / secs
    );
    Ok(())
}
