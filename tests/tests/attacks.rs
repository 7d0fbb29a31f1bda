//! Attacks on a coordinator by token holders and by guessers, with real processes on
//! loopback: `kugel serve`, honest `kugel-worker`s, and a small adversarial client that
//! speaks the real protocol ([`Adversary`]). Different "hosts" are different loopback
//! addresses (127.0.0.x), since the coordinator counts votes and exclusions per address.
//!
//! Every test checks that the image ends bit-identical to the in-process render and
//! that the attack shows in the coordinator's log and in the manifest.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream as StdTcpStream};
use std::time::{Duration, Instant};

use kugel_protocol::{
    client_handshake, AuthKey, Bytes, Connection, CoordMsg, JobInfo, LeasedTile, Role, TileResult, WorkerMsg, MAGIC,
    PROTOCOL_VERSION,
};
use kugel_shared::image::{Pixel, TileImage};
use tokio::net::TcpStream;

use crate::distributed::{closed_by_peer, manifest_of, reference_hash, serve, tiny_scene, worker_with, Coord, TOKEN};

pub(crate) fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// A token holder that does what it likes.
pub(crate) struct Adversary {
    conn: Connection<TcpStream>,
    info: Option<JobInfo>,
}

async fn connect_from(addr: &str, ip: [u8; 4]) -> TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(SocketAddr::from((ip, 0))).unwrap();
    socket.connect(addr.parse().unwrap()).await.unwrap()
}

impl Adversary {
    /// Complete the handshake (Hello sent) from address `ip`.
    pub(crate) async fn handshake(addr: &str, ip: [u8; 4], threads: u32, name: &str) -> Adversary {
        let key = AuthKey::from_token(TOKEN).unwrap();
        let stream = connect_from(addr, ip).await;
        let conn = client_handshake(stream, &key, Role::Worker, name, threads)
            .await
            .unwrap();
        Adversary { conn, info: None }
    }

    /// Handshake, Welcome, and Ready (claiming the scene is cached).
    pub(crate) async fn join(addr: &str, ip: [u8; 4], threads: u32, name: &str) -> Adversary {
        let mut a = Adversary::handshake(addr, ip, threads, name).await;
        let Some(CoordMsg::Welcome(info)) = a.recv().await else {
            panic!("no Welcome")
        };
        a.send(&WorkerMsg::Ready {
            scene_hash: info.scene_hash,
        })
        .await;
        a.info = Some(info);
        a
    }

    pub(crate) fn job_id(&self) -> [u8; 16] {
        self.info.as_ref().expect("joined").job_id
    }

    pub(crate) async fn send(&mut self, m: &WorkerMsg) {
        self.conn.send(m).await.unwrap();
    }

    /// The next message; `None` on close, error or after 20 s.
    pub(crate) async fn recv(&mut self) -> Option<CoordMsg> {
        tokio::time::timeout(Duration::from_secs(20), self.conn.read_frame::<CoordMsg>())
            .await
            .ok()?
            .ok()?
    }

    /// True if the coordinator closes the connection (after any messages) within 20 s.
    pub(crate) async fn closed(&mut self) -> bool {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
        loop {
            match tokio::time::timeout_at(deadline, self.conn.read_frame::<CoordMsg>()).await {
                Err(_) => return false,
                Ok(Ok(Some(_))) => continue,
                Ok(_) => return true,
            }
        }
    }

    /// A self-consistent forged result: every pixel `rgba`, hashed honestly.
    fn forged(&self, t: &LeasedTile, rgba: [f32; 4]) -> WorkerMsg {
        let img = TileImage {
            tile: t.tile,
            pixels: vec![Pixel { rgba, error: 0.0 }; t.tile.pixel_count()],
        };
        WorkerMsg::Result(TileResult {
            job_id: self.job_id(),
            index: t.index,
            hash: *img.hash().as_bytes(),
            canonical: Bytes(img.canonical_bytes()),
        })
    }

    /// Lease what the coordinator gives and answer every tile with forged pixels (the
    /// colour from `paint(tile index)`), until refused, done or `limit`.
    async fn forge_leased(&mut self, paint: impl Fn(u32) -> [f32; 4], limit: Duration) -> u64 {
        let deadline = Instant::now() + limit;
        let mut sent = 0;
        self.send(&WorkerMsg::Request { max: 64 }).await;
        while Instant::now() < deadline {
            match self.recv().await {
                Some(CoordMsg::Lease { tiles, .. }) => {
                    for t in &tiles {
                        let m = self.forged(t, paint(t.index));
                        self.conn.write_frame(&m).unwrap();
                        sent += 1;
                    }
                    self.conn.write_frame(&WorkerMsg::Request { max: 64 }).unwrap();
                    self.conn.flush().await.unwrap();
                }
                Some(CoordMsg::Wait { retry_ms }) => {
                    tokio::time::sleep(Duration::from_millis(retry_ms as u64)).await;
                    self.send(&WorkerMsg::Request { max: 64 }).await;
                }
                Some(CoordMsg::Rejected { .. }) => {}
                _ => break, // Refused (excluded), Done, or closed
            }
        }
        sent
    }
}

fn coordinator(dir: &std::path::Path, extra: &[&str]) -> (Coord, std::path::PathBuf, String) {
    let scene = tiny_scene(dir, 0.0);
    let out = dir.join("out.exr");
    let mut args = vec![
        "serve",
        scene.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--tile-size",
        "8",
    ];
    args.extend_from_slice(extra);
    let c = serve(&args);
    (c, out, reference_hash(&scene))
}

const MAGENTA: [f32; 4] = [1.0, 0.0, 1.0, 1.0];

/// The manifest's incident of `kind`; the test fails if there is none.
fn incident<'a>(m: &'a kugel_coordinator::manifest::Manifest, kind: &str) -> &'a kugel_coordinator::manifest::Incident {
    m.incidents
        .iter()
        .find(|i| i.kind == kind)
        .unwrap_or_else(|| panic!("no {kind} incident in {:?}", m.incidents))
}

#[test]
fn results_without_a_lease_are_rejected_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let (mut c, out, want) = coordinator(dir.path(), &[]);
    let addr = c.addr.clone();
    runtime().block_on(async {
        // Never asks for a lease; sends self-consistent magenta (and NaN, Inf) tiles for
        // every index. The impossible ones are refused for their values before the lease
        // is asked about.
        let mut a = Adversary::join(&addr, [127, 0, 0, 9], 1, "forger").await;
        let grid = kugel_shared::image::Tile::grid(64, 48, 8);
        for (i, tile) in grid.iter().enumerate() {
            let rgba = match i % 3 {
                0 => MAGENTA,
                1 => [f32::NAN; 4],
                _ => [f32::INFINITY; 4],
            };
            let m = a.forged(
                &LeasedTile {
                    index: i as u32,
                    tile: *tile,
                    frame: 0,
                },
                rgba,
            );
            a.send(&m).await;
            match a.recv().await {
                Some(CoordMsg::Rejected { reason, .. }) => {
                    let want = if i % 3 == 0 { "not leased" } else { "not finite" };
                    assert!(reason.contains(want), "tile {i}: {reason}")
                }
                other => panic!("tile {i}: expected Rejected, got {other:?}"),
            }
        }
    });
    let mut w = worker_with(&addr, "honest", &[], &["--source-addr", "127.0.0.2"]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(w.wait());
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, want);
    let inc = incident(&m, "unleased-result");
    assert_eq!((inc.count, inc.worker.as_str()), (16, "forger"));
    assert!(inc.address.starts_with("127.0.0.9:"), "{inc:?}");
    let bad = incident(&m, "malformed-result");
    assert_eq!((bad.count, bad.worker.as_str()), (32, "forger"));
    assert!(c.proc.stderr.text().contains("unleased-result"));
}

#[test]
fn leased_results_with_impossible_pixels_are_refused_whatever_their_hash() {
    let dir = tempfile::tempdir().unwrap();
    let (mut c, out, want) = coordinator(dir.path(), &[]);
    let addr = c.addr.clone();
    let refused = runtime().block_on(async {
        // Leases tiles and answers each with pixels no render makes, hashed honestly:
        // NaN radiance, an alpha of 7, a negative error bound.
        let mut a = Adversary::join(&addr, [127, 0, 0, 9], 1, "impossible").await;
        a.send(&WorkerMsg::Request { max: 3 }).await;
        let Some(CoordMsg::Lease { tiles, .. }) = a.recv().await else {
            panic!("no lease");
        };
        let mut refused = Vec::new();
        for (k, t) in tiles.iter().enumerate() {
            let pixel = [
                Pixel {
                    rgba: [f32::NAN, 0.5, 0.5, 1.0],
                    error: 1e-5,
                },
                Pixel {
                    rgba: [0.5, 0.5, 0.5, 7.0],
                    error: 1e-5,
                },
                Pixel {
                    rgba: [0.5, 0.5, 0.5, 1.0],
                    error: -1.0,
                },
            ][k % 3];
            let img = TileImage {
                tile: t.tile,
                pixels: vec![pixel; t.tile.pixel_count()],
            };
            let m = WorkerMsg::Result(TileResult {
                job_id: a.job_id(),
                index: t.index,
                hash: *img.hash().as_bytes(),
                canonical: Bytes(img.canonical_bytes()),
            });
            a.send(&m).await;
            match a.recv().await {
                Some(CoordMsg::Rejected { reason, .. }) => refused.push(reason),
                other => panic!("tile {}: expected Rejected, got {other:?}", t.index),
            }
        }
        refused
    });
    assert!(!refused.is_empty());
    for (k, reason) in refused.iter().enumerate() {
        let what = ["not finite", "alpha 7", "error bound -1"][k % 3];
        assert!(reason.contains("pixel 0 ") && reason.contains(what), "{reason}");
    }
    // The honest worker renders every tile, those the forger held included.
    let mut w = worker_with(&addr, "honest", &[], &["--source-addr", "127.0.0.2"]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(w.wait());
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, want);
    assert!(m.tiles.iter().all(|t| t.provenance.rendered_by.starts_with("honest@")));
    let bad = incident(&m, "malformed-result");
    assert_eq!((bad.count as usize, bad.worker.as_str()), (refused.len(), "impossible"));
}

#[test]
fn colluding_connections_of_one_host_cannot_confirm_each_other_or_outvote_an_honest_worker() {
    let dir = tempfile::tempdir().unwrap();
    let (mut c, out, want) = coordinator(
        dir.path(),
        &["--verify-fraction", "1", "--lease-timeout", "2", "--heartbeat", "0.5"],
    );
    let addr = c.addr.clone();
    // Two connections of one attacker (one host), then an honest worker elsewhere.
    let attack = {
        let addr = addr.clone();
        std::thread::spawn(move || {
            runtime().block_on(async {
                let mut a = Adversary::join(&addr, [127, 0, 0, 5], 2, "mallory-1").await;
                let mut b = Adversary::join(&addr, [127, 0, 0, 5], 2, "mallory-2").await;
                let limit = Duration::from_secs(40);
                let (x, y) = tokio::join!(a.forge_leased(|_| MAGENTA, limit), b.forge_leased(|_| MAGENTA, limit));
                x + y
            })
        })
    };
    std::thread::sleep(Duration::from_millis(300));
    let mut w = worker_with(&addr, "honest", &[], &["--source-addr", "127.0.0.2"]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(w.wait(), "the honest worker must not be excluded: {}", w.stderr.text());
    let forged = attack.join().unwrap();
    assert!(forged > 0, "the attacker got no leases at all");
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, want);
    assert_eq!(m.excluded_hosts, vec!["127.0.0.5".to_string()], "{:?}", m.faults);
    assert!(!m.faults.is_empty() && m.faults.iter().all(|f| f.address.starts_with("127.0.0.5:")));
    for t in &m.tiles {
        assert!(
            t.provenance.rendered_by.starts_with("honest@")
                || t.provenance.confirmed_by.iter().any(|c| c == "coordinator"),
            "tile {} accepted on the attacker's word: {:?}",
            t.index,
            t.provenance
        );
    }
    let log = c.proc.stderr.text();
    assert!(log.contains("FAULTY WORKER") && log.contains("127.0.0.5"), "{log}");
}

#[test]
fn five_conflicting_voters_on_five_hosts_never_stop_the_job() {
    let dir = tempfile::tempdir().unwrap();
    let (mut c, out, want) = coordinator(
        dir.path(),
        &["--verify-fraction", "1", "--lease-timeout", "2", "--heartbeat", "0.5"],
    );
    let addr = c.addr.clone();
    // The honest worker joins first: the coordinator renders every disputed tile itself,
    // so with a tiny scene the voters alone can finish the job before a worker started
    // after them has connected.
    let mut w = worker_with(&addr, "honest", &[], &["--source-addr", "127.0.0.2"]);
    w.stderr.wait_for("joined");
    let attackers: Vec<_> = (0..5u8)
        .map(|k| {
            let addr = addr.clone();
            std::thread::spawn(move || {
                runtime().block_on(async move {
                    let mut a = Adversary::join(&addr, [127, 0, 0, 20 + k], 1, &format!("voter-{k}")).await;
                    // Each votes a different colour for every tile it gets.
                    a.forge_leased(move |i| [k as f32, i as f32, 0.5, 1.0], Duration::from_secs(40))
                        .await
                })
            })
        })
        .collect();
    assert!(c.proc.wait(), "the job must not abort: {}", c.proc.stderr.text());
    assert!(w.wait());
    for a in attackers {
        a.join().unwrap();
    }
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, want);
    for h in &m.excluded_hosts {
        assert!(
            h.starts_with("127.0.0.2"),
            "honest host excluded: {:?}",
            m.excluded_hosts
        );
    }
    assert!(!m.excluded_hosts.is_empty(), "no voter was caught: {:?}", m.faults);
    assert!(c.proc.stderr.text().contains("FAULTY WORKER"));
}

#[test]
fn a_hoarder_holds_only_a_few_tiles_and_loses_them() {
    let dir = tempfile::tempdir().unwrap();
    let (mut c, out, want) = coordinator(
        dir.path(),
        &["--lease-timeout", "1", "--heartbeat", "0.2", "--max-lease", "2"],
    );
    let addr = c.addr.clone();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let hoarder = {
        let (addr, stop) = (addr.clone(), stop.clone());
        std::thread::spawn(move || {
            runtime().block_on(async move {
                // Declares 1000 threads, asks for everything, heartbeats, renders nothing.
                let mut a = Adversary::join(&addr, [127, 0, 0, 7], 1000, "hoarder").await;
                let mut held = 0;
                let mut most = 0;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    a.send(&WorkerMsg::Request { max: 1024 }).await;
                    a.send(&WorkerMsg::Heartbeat).await;
                    match tokio::time::timeout(Duration::from_millis(200), a.conn.read_frame::<CoordMsg>()).await {
                        Ok(Ok(Some(CoordMsg::Lease { tiles, .. }))) => {
                            held += tiles.len();
                            most = most.max(tiles.len());
                        }
                        Ok(Ok(Some(CoordMsg::Done))) | Ok(Ok(None)) | Ok(Err(_)) => break,
                        _ => {}
                    }
                }
                (held, most)
            })
        })
    };
    std::thread::sleep(Duration::from_millis(500));
    let t0 = Instant::now();
    let mut w = worker_with(&addr, "honest", &[], &["--source-addr", "127.0.0.2"]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(w.wait());
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (_, most) = hoarder.join().unwrap();
    assert!(
        most <= kugel_shared::scheduler::START_CAP,
        "one lease gave the hoarder {most} tiles"
    );
    assert!(t0.elapsed() < Duration::from_secs(30), "the hoarder delayed the job");
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, want);
    assert!(m.tiles.iter().all(|t| t.provenance.rendered_by.starts_with("honest@")));
    // It lost its tiles by a lapse or to a backup lease, whichever came first.
    let lost = m
        .incidents
        .iter()
        .find(|i| i.kind == "lease-lapsed" || i.kind == "lease-backed-up")
        .expect("an incident for the hoarder");
    assert_eq!(lost.worker, "hoarder");
    let log = c.proc.stderr.text();
    assert!(log.contains("lease-lapsed") || log.contains("lease-backed-up"), "{log}");
}

#[test]
fn an_unauthenticated_client_sees_nothing_that_depends_on_the_token() {
    let dir = tempfile::tempdir().unwrap();
    let (mut c, out, want) = coordinator(dir.path(), &[]);
    let addr = c.addr.clone();
    // What a guesser sees: the preamble, then a close after its Noise message built
    // with a guessed token. The same bytes every time, whatever the guess.
    let mut transcripts = Vec::new();
    for guess in 0..3u8 {
        let mut s = StdTcpStream::connect(&addr).unwrap();
        s.write_all(&MAGIC).unwrap();
        s.write_all(&PROTOCOL_VERSION.to_le_bytes()).unwrap();
        let mut pre = [0u8; 14];
        s.read_exact(&mut pre).unwrap();
        let psk = blake3::derive_key(kugel_protocol::handshake::PSK_CONTEXT, &[guess; 32]);
        let mut prologue = b"kugel noise prologue v2\0".to_vec();
        prologue.extend_from_slice(&MAGIC);
        prologue.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
        prologue.extend_from_slice(&pre[..12]);
        let mut noise = snow::Builder::new(kugel_protocol::NOISE_PARAMS.parse().unwrap())
            .psk(0, &psk)
            .unwrap()
            .prologue(&prologue)
            .unwrap()
            .build_initiator()
            .unwrap();
        let mut msg = [0u8; 256];
        let n = noise.write_message(&[], &mut msg).unwrap();
        s.write_all(&(n as u16).to_le_bytes()).unwrap();
        s.write_all(&msg[..n]).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        let mut rest = Vec::new();
        let _ = s.read_to_end(&mut rest);
        assert!(
            rest.is_empty(),
            "the coordinator answered a wrong token with {} bytes",
            rest.len()
        );
        transcripts.push(pre);
        let mut s2 = StdTcpStream::connect(&addr).unwrap();
        s2.write_all(&[0; 12]).unwrap();
        assert!(closed_by_peer(&mut s2));
    }
    assert!(
        transcripts.windows(2).all(|w| w[0] == w[1]),
        "the preamble must be constant"
    );
    let mut w = worker_with(&addr, "honest", &[], &[]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(w.wait());
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, want);
    let wrong = incident(&m, "wrong-token");
    assert_eq!(wrong.count, 3);
    assert!(c.proc.stderr.text().contains("handshake failed"));
}

#[test]
fn many_silent_connections_from_one_address_do_not_delay_a_worker_elsewhere() {
    let dir = tempfile::tempdir().unwrap();
    let (mut c, out, want) = coordinator(dir.path(), &[]);
    let addr = c.addr.clone();
    let mut silent = Vec::new();
    for _ in 0..300 {
        let socket = std::net::TcpStream::connect(&addr);
        if let Ok(s) = socket {
            silent.push(s);
        }
    }
    let t0 = Instant::now();
    let mut w = worker_with(
        &addr,
        "honest\n\u{1b}[31mFORGED log line",
        &[],
        &["--source-addr", "127.0.0.2"],
    );
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(w.wait());
    assert!(t0.elapsed() < Duration::from_secs(15), "took {:?}", t0.elapsed());
    drop(silent);
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, want);
    let log = c.proc.stderr.text();
    assert!(log.contains("dropped a connection"), "{log}");
    assert!(m.incidents.iter().any(|i| i.kind == "connection-cap"));
    // The worker's name is escaped: no line starts with the forged text, no escape byte.
    assert!(
        !log.lines().any(|l| l.starts_with("FORGED")) && !log.contains('\u{1b}'),
        "{log}"
    );
    assert!(
        m.tiles[0].provenance.rendered_by.contains("\\u{a}"),
        "{:?}",
        m.tiles[0].provenance
    );
}
