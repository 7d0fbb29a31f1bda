//! Distributed rendering with real processes on 127.0.0.1: `kugel serve`, `kugel resume`
//! and `kugel-worker`, against the in-process render of the same tiny scene.
//!
//! Every wait is bounded. Tests synchronise on what the processes say (the coordinator's
//! "listening on" line, log lines, `kugel status`), not on sleeps.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

use kugel_coordinator::local::{render_distributed, LocalOptions};
use kugel_coordinator::manifest::Manifest;
use kugel_protocol::{CoordMsg, WorkerMsg, MAGIC, PROTOCOL_VERSION};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::render::render_image;
use kugel_shared::settings::RenderSettings;
use kugel_shared::{PreparedScene, Scene};

/// A fixed token for the tests (64 hex digits, as `kugel token` makes).
pub(crate) const TOKEN: &str = "3f6c1d2e9a8b7c4d5e0f1a2b3c4d5e6f708192a3b4c5d6e7f8091a2b3c4d5e6f";
pub(crate) const LIMIT: Duration = Duration::from_secs(60);

/// `target/<profile>/`, from this test binary's path (`target/<profile>/deps/…`).
pub(crate) fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().and_then(Path::parent).unwrap().to_owned()
}

/// Paths of `kugel` and `kugel-worker`, built (once per test run) with this test's
/// profile, so the tests never run stale binaries.
pub(crate) fn bins() -> &'static (PathBuf, PathBuf) {
    static BINS: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    BINS.get_or_init(|| {
        let dir = profile_dir();
        if let Ok(cargo) = std::env::var("CARGO") {
            let mut cmd = Command::new(cargo);
            cmd.args([
                "build",
                "--quiet",
                "-p",
                "kugel-coordinator",
                "-p",
                "kugel-worker",
                "--bins",
                // The tests make workers misbehave on purpose; release builds cannot.
                "--features",
                "kugel-worker/fault-injection",
            ]);
            if dir.file_name().is_some_and(|n| n == "release") {
                cmd.arg("--release");
            }
            cmd.arg("--target-dir").arg(dir.parent().unwrap());
            let status = cmd.status().expect("running cargo build for the binaries");
            assert!(status.success(), "cargo build of kugel and kugel-worker failed");
        }
        let exe = std::env::consts::EXE_SUFFIX;
        let (k, w) = (dir.join(format!("kugel{exe}")), dir.join(format!("kugel-worker{exe}")));
        assert!(
            k.is_file() && w.is_file(),
            "{} or {} missing: cargo build -p kugel-coordinator -p kugel-worker",
            k.display(),
            w.display()
        );
        (k, w)
    })
}

/// A 64×48 scene with three particles and one light: renders in milliseconds.
pub(crate) fn tiny_scene(dir: &Path, shift: f64) -> PathBuf {
    let path = dir.join(format!("tiny-{shift}.toml"));
    let text = format!(
        r#"
[image]
width = 64
height = 48
background = [0.02, 0.02, 0.03]

[camera]
eye = [0.0, 1.5, 9.0]
look_at = [0.0, 0.0, 0.0]
fov_y_deg = 35.0

[[light]]
kind = "directional"
direction = [-0.4, -1.0, -0.3]
intensity = [1.0, 0.95, 0.9]

[[particle]]
center = [{x}, 0.0, 0.0]
radius = 1.3
color = [0.9, 0.25, 0.2]
opacity = 0.6

[[particle]]
center = [1.0, 0.2, -0.4]
radius = 1.4
color = [0.2, 0.5, 0.95]
opacity = 0.45

[[particle]]
center = [0.3, -1.2, 1.4]
radius = 0.5
color = [0.85, 0.85, 0.85]
opacity = 1.0
"#,
        x = -1.1 + shift
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// The in-process render's image hash (hex).
pub(crate) fn reference_hash(scene: &Path) -> String {
    let s = Scene::load(scene).unwrap();
    let settings = RenderSettings::from_spec(&s.render);
    let prepared = PreparedScene::new(s, BvhPreset::default());
    render_image(&prepared, &settings, 32).hash().to_hex().to_string()
}

/// Lines a child process writes, collected by a thread, waited on with a deadline.
#[derive(Clone, Default)]
pub(crate) struct Log(Arc<(Mutex<Vec<String>>, Condvar)>);

impl Log {
    fn collect(pipe: impl Read + Send + 'static) -> Log {
        let log = Log::default();
        let l = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines() {
                let Ok(line) = line else { break };
                let (m, c) = &*l.0;
                m.lock().unwrap_or_else(|p| p.into_inner()).push(line);
                c.notify_all();
            }
            // Mark the end of the stream, so waiters stop early.
            let (m, c) = &*l.0;
            m.lock().unwrap_or_else(|p| p.into_inner()).push("\u{0}EOF".into());
            c.notify_all();
        });
        log
    }

    /// The first line containing `needle`; panics (with the log) after `LIMIT` or at EOF.
    pub(crate) fn wait_for(&self, needle: &str) -> String {
        let (m, c) = &*self.0;
        let deadline = Instant::now() + LIMIT;
        let mut lines = m.lock().unwrap();
        loop {
            if let Some(l) = lines.iter().find(|l| l.contains(needle)) {
                return l.clone();
            }
            let now = Instant::now();
            if now >= deadline || lines.last().is_some_and(|l| l == "\u{0}EOF") {
                panic!("no line containing {needle:?}; the log was:\n{}", lines.join("\n"));
            }
            lines = c.wait_timeout(lines, deadline - now).unwrap().0;
        }
    }

    pub(crate) fn text(&self) -> String {
        self.0 .0.lock().unwrap().join("\n")
    }
}

/// A child process killed when dropped.
pub(crate) struct Proc {
    pub(crate) child: Child,
    pub(crate) stderr: Log,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Proc {
    /// Wait for the process to exit; its success.
    pub(crate) fn wait(&mut self) -> bool {
        self.wait_with(None)
    }

    /// [`Proc::wait`], with `other`'s log (the coordinator's) in the message where this
    /// process does not exit in time: a worker that never joined says nothing itself.
    pub(crate) fn wait_beside(&mut self, other: &Proc) -> bool {
        self.wait_with(Some(other))
    }

    fn wait_with(&mut self, other: Option<&Proc>) -> bool {
        let deadline = Instant::now() + LIMIT;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s.success();
            }
            assert!(
                Instant::now() < deadline,
                "process did not exit in time; stderr:\n{}{}",
                self.stderr.text(),
                other.map_or(String::new(), |o| format!(
                    "\nthe other process's stderr:\n{}",
                    o.stderr.text()
                ))
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    pub(crate) fn sigkill(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

/// A coordinator process and the address it listens on.
pub(crate) struct Coord {
    pub(crate) proc: Proc,
    pub(crate) addr: String,
}

pub(crate) fn serve(args: &[&str]) -> Coord {
    let mut child = Command::new(&bins().0)
        .args(args)
        .args(["--listen", "127.0.0.1:0"])
        .env("KUGEL_TOKEN", TOKEN)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = Log::collect(child.stdout.take().unwrap());
    let stderr = Log::collect(child.stderr.take().unwrap());
    let proc = Proc { child, stderr };
    let line = stdout.wait_for("listening on ");
    let addr = line.trim_start_matches("listening on ").trim().to_owned();
    Coord { proc, addr }
}

/// `kugel serve SCENE -o OUT` with `extra` arguments.
pub(crate) fn serve_to(scene: &Path, out: &Path, extra: &[&str]) -> Coord {
    let mut args = vec!["serve", scene.to_str().unwrap(), "-o", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    serve(&args)
}

pub(crate) fn worker(addr: &str, name: &str, env: &[(&str, &str)]) -> Proc {
    worker_with(addr, name, env, &[])
}

pub(crate) fn worker_with(addr: &str, name: &str, env: &[(&str, &str)], args: &[&str]) -> Proc {
    let mut cmd = Command::new(&bins().1);
    cmd.args(["--connect", addr, "--threads", "2", "--name", name])
        .args(args)
        .env("KUGEL_TOKEN", TOKEN)
        .env("RUST_LOG", "info")
        .env_remove("KUGEL_WORKER_FAULT")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().unwrap();
    let stderr = Log::collect(child.stderr.take().unwrap());
    Proc { child, stderr }
}

pub(crate) fn status(addr: &str) -> serde_json::Value {
    let out = Command::new(&bins().0)
        .args(["status", addr, "--json"])
        .env("KUGEL_TOKEN", TOKEN)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "kugel status failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Poll `kugel status` until `tiles_done >= n`.
pub(crate) fn wait_tiles_done(addr: &str, n: u64) -> serde_json::Value {
    let deadline = Instant::now() + LIMIT;
    loop {
        let s = status(addr);
        if s["tiles_done"].as_u64().unwrap() >= n {
            return s;
        }
        assert!(Instant::now() < deadline, "coordinator stuck at {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub(crate) fn manifest_of(out: &Path) -> Manifest {
    Manifest::read(&out.with_extension("manifest.json")).unwrap()
}

#[test]
fn local_render_with_one_and_three_workers_matches_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let want = reference_hash(&scene);
    // render_distributed finds kugel-worker in target/<profile>/, beside this test's deps/.
    bins();
    let settings = RenderSettings::from_spec(&Scene::load(&scene).unwrap().render);
    for workers in [1, 3] {
        let opts = LocalOptions {
            workers,
            threads_per_worker: Some(1),
            tile_size: 8,
            ..LocalOptions::default()
        };
        let image = render_distributed(&scene, &settings, &opts).unwrap();
        assert_eq!(image.hash().to_hex().to_string(), want, "{workers} worker(s)");
    }
}

#[test]
fn serve_with_three_workers_writes_image_and_manifest_and_verify_passes() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let out = dir.path().join("out.exr");
    let mut c = serve_to(&scene, &out, &["--tile-size", "8"]);
    let mut ws: Vec<Proc> = (0..3).map(|i| worker(&c.addr, &format!("w{i}"), &[])).collect();
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    for w in &mut ws {
        assert!(w.wait(), "worker failed: {}", w.stderr.text());
    }
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, reference_hash(&scene));
    assert_eq!(m.tiles.len(), 8 * 6);
    assert_eq!(m.renderer_version, kugel_shared::RENDERER_VERSION);
    assert!(out.is_file() && out.with_extension("png").is_file());
    let v = Command::new(&bins().0)
        .args([
            "verify",
            out.with_extension("manifest.json").to_str().unwrap(),
            "--sample",
            "5",
            "--seed",
            "7",
        ])
        .output()
        .unwrap();
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    assert!(String::from_utf8_lossy(&v.stdout).contains("5 of 48 tiles re-rendered, all match"));
    // A manifest edited after the fact fails verification.
    let mpath = out.with_extension("manifest.json");
    let text = std::fs::read_to_string(&mpath)
        .unwrap()
        .replacen(&m.tiles[3].hash, &"0".repeat(64), 1);
    std::fs::write(&mpath, text).unwrap();
    let v = Command::new(&bins().0)
        .args(["verify", mpath.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!v.status.success());
    assert!(String::from_utf8_lossy(&v.stderr).contains("tiles_root does not match"));
    m.write(&mpath).unwrap();
    let verify = |extra: &[&str]| {
        let v = Command::new(&bins().0)
            .args(["verify", mpath.to_str().unwrap(), "--seed", "3"])
            .args(extra)
            .output()
            .unwrap();
        (v.status.success(), String::from_utf8_lossy(&v.stderr).into_owned())
    };
    assert!(verify(&[]).0, "{}", verify(&[]).1);
    // --sample 0 proves nothing.
    let (ok, e) = verify(&["--sample", "0"]);
    assert!(!ok && e.contains("--sample 0"), "{e}");
    // An edited image_hash.
    let mut edited = m.clone();
    edited.image_hash = "0".repeat(64);
    edited.write(&mpath).unwrap();
    let (ok, e) = verify(&[]);
    assert!(!ok && e.contains("image_hash"), "{e}");
    // Another scene's manifest (its scene hash no longer matches the scene file).
    let mut edited = m.clone();
    edited.scene_hash = "1".repeat(64);
    edited.write(&mpath).unwrap();
    let (ok, e) = verify(&[]);
    assert!(!ok && e.contains("scene changed"), "{e}");
    m.write(&mpath).unwrap();
    // One changed pixel in the EXR.
    let mut img = kugel_shared::image::Image::read_exr(&out).unwrap();
    img.pixels[8 * 64 + 9].rgba[1] += 0.25;
    img.write_exr(&out).unwrap();
    let (ok, e) = verify(&[]);
    assert!(!ok && e.contains("1 tile(s) differ") && e.contains("[9]"), "{e}");
    // A deleted EXR.
    std::fs::remove_file(&out).unwrap();
    let (ok, e) = verify(&[]);
    assert!(!ok && e.contains("is missing"), "{e}");
}

#[test]
fn a_worker_killed_mid_render_is_replaced_and_the_image_is_identical() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let out = dir.path().join("out.exr");
    // A long lease timeout: recovery must come from noticing the disconnect.
    let mut c = serve_to(&scene, &out, &["--tile-size", "4"]);
    let mut a = worker(&c.addr, "doomed", &[("KUGEL_WORKER_FAULT", "hang-after:5")]);
    a.stderr.wait_for("hanging after 5 tiles");
    // It holds leases now; kill it for real.
    a.sigkill();
    let mut b = worker(&c.addr, "rescuer", &[]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(b.wait());
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
}

#[test]
fn a_silent_worker_loses_its_leases_to_others() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let out = dir.path().join("out.exr");
    let mut c = serve_to(
        &scene,
        &out,
        &["--tile-size", "8", "--lease-timeout", "1", "--heartbeat", "0.2"],
    );
    let hung = worker(&c.addr, "hung", &[("KUGEL_WORKER_FAULT", "hang-after:2")]);
    hung.stderr.wait_for("hanging after 2 tiles");
    let mut b = worker(&c.addr, "healthy", &[]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(b.wait());
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
    // Whichever noticed first: the lapsed lease or the silent connection.
    let log = c.proc.stderr.text();
    assert!(log.contains("lapsed") || log.contains("silent for"), "{log}");
}

#[test]
fn a_coordinator_killed_and_resumed_re_renders_only_what_was_not_journalled() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let out = dir.path().join("out.exr");
    let journal = dir.path().join("journal");
    let args = [
        "serve",
        scene.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--tile-size",
        "8",
        "--journal",
        journal.to_str().unwrap(),
    ];
    let mut c1 = serve(&args);
    let a = worker(&c1.addr, "first", &[("KUGEL_WORKER_FAULT", "hang-after:7")]);
    a.stderr.wait_for("hanging after 7 tiles");
    let s = wait_tiles_done(&c1.addr, 7);
    assert_eq!(s["tiles_total"], 48);
    assert_eq!(s["workers"][0]["name"], "first");
    c1.proc.sigkill();
    drop(a);
    assert!(!out.exists());
    // A torn record at the end, as a crash in mid-write leaves.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(journal.join("journal.kgj"))
        .unwrap();
    f.write_all(&kugel_coordinator::journal::SYNC).unwrap();
    f.write_all(&[200, 0, 0, 0, 1, 2, 3, 4, 5]).unwrap();
    drop(f);

    let mut c2 = serve(&["resume", journal.to_str().unwrap()]);
    let mut b = worker(&c2.addr, "second", &[]);
    assert!(c2.proc.wait(), "{}", c2.proc.stderr.text());
    assert!(b.wait());
    c2.proc.stderr.wait_for("(41 rendered in this run, 7 from the journal)");
    c2.proc.stderr.wait_for("damaged byte(s)");
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
}

#[test]
fn a_journal_of_another_scene_or_other_settings_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let other = tiny_scene(dir.path(), 0.25);
    let out = dir.path().join("out.exr");
    let journal = dir.path().join("journal");
    let mut c = serve_to(
        &scene,
        &out,
        &["--tile-size", "16", "--journal", journal.to_str().unwrap()],
    );
    let mut w = worker(&c.addr, "w", &[]);
    assert!(c.proc.wait() && w.wait());
    let run = |scene: &Path, extra: &[&str]| {
        let o = Command::new(&bins().0)
            .args([
                "serve",
                scene.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
                "--listen",
                "127.0.0.1:0",
            ])
            .args(["--journal", journal.to_str().unwrap()])
            .args(extra)
            .env("KUGEL_TOKEN", TOKEN)
            .output()
            .unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = run(&scene, &["--tile-size", "8"]);
    assert!(
        e.contains("belongs to another job") && e.contains("tile size is 16, this render's is 8"),
        "{e}"
    );
    let e = run(&other, &["--tile-size", "16"]);
    assert!(e.contains("belongs to another job") && e.contains("scene hash"), "{e}");
    let e = run(&scene, &["--tile-size", "16", "--accuracy", "preview"]);
    assert!(e.contains("render settings"), "{e}");
}

/// True if the coordinator closes the connection (EOF or reset) within the limit.
pub(crate) fn closed_by_peer(s: &mut TcpStream) -> bool {
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut buf = [0u8; 256];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue, // e.g. the preamble before the close
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                return false
            }
            Err(_) => return true,
        }
    }
}

#[test]
fn wrong_tokens_and_hostile_peers_are_dropped_and_the_coordinator_carries_on() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let out = dir.path().join("out.exr");
    let mut c = serve_to(&scene, &out, &["--tile-size", "16"]);
    let addr = c.addr.clone();
    let connect = || TcpStream::connect(&addr).unwrap();

    // A worker with another token cannot complete the handshake.
    let other = kugel_protocol::random_token();
    let mut bad = worker(&addr, "intruder", &[("KUGEL_TOKEN", other.as_str())]);
    assert!(!bad.wait());
    bad.stderr.wait_for("different tokens");
    // A weak token is refused before any connection.
    let mut weak = worker(&addr, "weak", &[("KUGEL_TOKEN", "integration-test-token-0123456789")]);
    assert!(!weak.wait());
    weak.stderr.wait_for("64 hexadecimal digits");

    // Random bytes.
    let mut s = connect();
    let junk: Vec<u8> = (0..2000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let _ = s.write_all(&junk);
    assert!(closed_by_peer(&mut s), "garbage");
    // The right preamble, then a Noise message claiming 64 KiB.
    let mut s = connect();
    s.write_all(&MAGIC).unwrap();
    s.write_all(&PROTOCOL_VERSION.to_le_bytes()).unwrap();
    s.write_all(&[0xff, 0xff]).unwrap();
    assert!(closed_by_peer(&mut s), "huge handshake message");
    // Another protocol version is told why.
    let mut s = connect();
    s.write_all(&MAGIC).unwrap();
    s.write_all(&(PROTOCOL_VERSION + 7).to_le_bytes()).unwrap();
    let mut reply = Vec::new();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let _ = s.read_to_end(&mut reply);
    assert!(
        String::from_utf8_lossy(&reply).contains("protocol version"),
        "{:?}",
        String::from_utf8_lossy(&reply)
    );
    // A truncated preamble, then EOF.
    let mut s = connect();
    s.write_all(&MAGIC[..5]).unwrap();
    s.shutdown(std::net::Shutdown::Write).unwrap();
    assert!(closed_by_peer(&mut s), "truncated preamble");
    // A silent client stays connected meanwhile; it must not stall anyone else.
    let _silent = connect();

    // Authenticated attacks, with the real protocol.
    let rt = crate::attacks::runtime();
    rt.block_on(async {
        use crate::attacks::Adversary;
        // A message that does not belong before Ready.
        let mut a = Adversary::handshake(&addr, [127, 0, 0, 1], 1, "early").await;
        a.send(&WorkerMsg::Request { max: 4 }).await;
        assert!(a.closed().await, "request before Ready");
        // Fully joined, then results that must be rejected: another job's, an unknown
        // tile, a hash that does not match the bytes, the wrong size.
        let mut a = Adversary::join(&addr, [127, 0, 0, 1], 1, "rejects").await;
        let tile = kugel_shared::image::Tile {
            x0: 0,
            y0: 0,
            width: 16,
            height: 16,
        };
        let image = kugel_shared::image::TileImage {
            tile,
            pixels: vec![Default::default(); 256],
        };
        let job = a.job_id();
        let result = |job_id, index, hash: Option<[u8; 32]>| {
            WorkerMsg::Result(kugel_protocol::TileResult {
                job_id,
                index,
                hash: hash.unwrap_or(*image.hash().as_bytes()),
                canonical: kugel_protocol::Bytes(image.canonical_bytes()),
            })
        };
        for (msg, why) in [
            (result([9; 16], 0, None), "result for job"),
            (result(job, 9999, None), "unknown tile 9999"),
            (result(job, 0, Some([0; 32])), "does not match its pixels"),
            (result(job, 1, None), "expected Some(5136) bytes"),
            (result(job, 0, None), "not leased to this connection"),
        ] {
            a.send(&msg).await;
            match a.recv().await {
                Some(CoordMsg::Rejected { reason, .. }) => assert!(reason.contains(why), "{reason}"),
                other => panic!("expected Rejected ({why}), got {other:?}"),
            }
        }
        // A worker that loaded another scene is refused.
        let mut a = Adversary::handshake(&addr, [127, 0, 0, 1], 1, "other-scene").await;
        let Some(CoordMsg::Welcome(_)) = a.recv().await else {
            panic!("no welcome")
        };
        a.send(&WorkerMsg::Ready { scene_hash: [7; 32] }).await;
        match a.recv().await {
            Some(CoordMsg::Refused { reason }) => assert!(reason.contains("worker has scene 0707"), "{reason}"),
            other => panic!("expected Refused, got {other:?}"),
        }
    });

    // The coordinator still works for an honest worker.
    let st = status(&addr);
    assert_eq!(st["tiles_done"], 0);
    let mut w = worker(&addr, "honest", &[]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(w.wait());
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, reference_hash(&scene));
    let log = c.proc.stderr.text();
    for reason in [
        "handshake failed",
        "not a Kugel peer",
        "exceeds the limit",
        "protocol version",
        "unexpected message",
        "hash-mismatch",
        "unleased-result",
    ] {
        assert!(log.contains(reason), "no {reason:?} in the coordinator's log:\n{log}");
    }
    let kinds: Vec<&str> = m.incidents.iter().map(|i| i.kind.as_str()).collect();
    for kind in [
        "wrong-token",
        "failed-handshake",
        "hash-mismatch",
        "unleased-result",
        "malformed-result",
    ] {
        assert!(kinds.contains(&kind), "no {kind} incident in {kinds:?}");
    }
}

#[test]
fn a_faulty_worker_is_caught_by_a_worker_on_another_host_and_excluded() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let out = dir.path().join("out.exr");
    let mut c = serve_to(&scene, &out, &["--tile-size", "16", "--verify-fraction", "1"]);
    // Every tile is confirmed by a worker on another host (the workers connect from
    // three loopback addresses), and the faulty one gets wrong every tile it renders:
    // whichever tiles the scheduler hands it, the first confirmation of one of them
    // disagrees, and the coordinator's own render settles it. (A fault on one chosen tile
    // would be a race: with three hosts, the two good ones may render that tile both.)
    let mut f = worker_with(
        &c.addr,
        "faulty",
        &[("KUGEL_WORKER_FAULT", "flip-bit:all")],
        &["--source-addr", "127.0.0.2"],
    );
    let mut g = worker_with(&c.addr, "good", &[], &["--source-addr", "127.0.0.3"]);
    // A third host, connected from the start: once the faulty host is excluded, the two
    // good ones finish its share. (Started only after the disagreement, it could find the
    // job already finished by `good` and the coordinator gone.)
    let mut g2 = worker_with(&c.addr, "good-2", &[], &["--source-addr", "127.0.0.4"]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(g.wait(), "{}", g.stderr.text());
    assert!(g2.wait(), "{}", g2.stderr.text());
    assert!(!f.wait(), "the faulty worker is refused");
    f.stderr.wait_for("excluded");
    let m = manifest_of(&out);
    assert_eq!(m.image_hash, reference_hash(&scene));
    // Renders of the faulty host still in flight when it is excluded may be caught too,
    // each on its own tile; none of them is in the image.
    assert!(!m.faults.is_empty(), "no fault reported");
    for fault in &m.faults {
        assert_eq!(fault.worker, "faulty", "{:?}", m.faults);
        c.proc.stderr.wait_for(&format!("disagree on tile {}", fault.tile));
        assert_eq!(
            m.tiles[fault.tile as usize]
                .provenance
                .confirmed_by
                .last()
                .map(|s| s.as_str()),
            Some("coordinator")
        );
    }
    assert_eq!(m.excluded_hosts, vec!["127.0.0.2".to_string()]);
    for t in &m.tiles {
        assert_eq!(t.provenance.check, "peer");
        assert!(!t.provenance.confirmed_by.is_empty(), "tile {} unconfirmed", t.index);
    }
    c.proc.stderr.wait_for("FAULTY WORKER");
}

#[test]
fn a_damaged_or_forged_journal_keeps_every_valid_record_and_the_image_is_identical() {
    use kugel_coordinator::journal::{encode_record, Record};
    use kugel_coordinator::manifest::Provenance;
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    let out = dir.path().join("out.exr");
    let journal = dir.path().join("journal");
    let mut c1 = serve_to(
        &scene,
        &out,
        &["--tile-size", "8", "--journal", journal.to_str().unwrap()],
    );
    let a = worker(&c1.addr, "first", &[("KUGEL_WORKER_FAULT", "hang-after:10")]);
    a.stderr.wait_for("hanging after 10 tiles");
    wait_tiles_done(&c1.addr, 10);
    c1.proc.sigkill();
    drop(a);
    let path = journal.join("journal.kgj");
    let mut bytes = std::fs::read(&path).unwrap();
    // One flipped byte in the middle of the file: inside one tile record.
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x20;
    // A record forged without the token, and one claiming 2^31 x 2^31 pixels framed
    // with the right key (as a buggy or hostile token holder could write).
    let tile = |rect: [u32; 4]| -> Vec<u8> { rect.iter().flat_map(|v| v.to_le_bytes()).collect() };
    let forged = Record::Tile {
        index: 40,
        hash: [1; 32],
        canonical: kugel_protocol::Bytes(tile([0, 40, 8, 8])),
        provenance: Provenance::default(),
    };
    encode_record(&[9; 32], &forged, &mut bytes);
    let huge = Record::Tile {
        index: 47,
        hash: *blake3::hash(&tile([0, 0, 1 << 31, 1 << 31])).as_bytes(),
        canonical: kugel_protocol::Bytes(tile([0, 0, 1 << 31, 1 << 31])),
        provenance: Provenance::default(),
    };
    let key = kugel_protocol::AuthKey::from_token(TOKEN).unwrap().journal_key();
    encode_record(&key, &huge, &mut bytes);
    std::fs::write(&path, &bytes).unwrap();

    let mut c2 = serve(&["resume", journal.to_str().unwrap()]);
    let mut b = worker(&c2.addr, "second", &[]);
    assert!(c2.proc.wait(), "{}", c2.proc.stderr.text());
    assert!(b.wait());
    // Ten journalled, one damaged: the other nine are kept.
    c2.proc.stderr.wait_for("(39 rendered in this run, 9 from the journal)");
    c2.proc.stderr.wait_for("damaged byte(s)");
    c2.proc.stderr.wait_for("journal record of tile 47 does not fit");
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
    let copies: Vec<_> = std::fs::read_dir(&journal)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".damaged-"))
        .collect();
    assert_eq!(copies.len(), 1, "a copy of the damaged journal is kept");
    assert_eq!(std::fs::read(copies[0].path()).unwrap(), bytes);
}

#[test]
fn an_unwritable_output_folder_is_refused_before_rendering() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiny_scene(dir.path(), 0.0);
    // /proc accepts no new files, even from root.
    let o = Command::new(&bins().0)
        .args([
            "serve",
            scene.to_str().unwrap(),
            "-o",
            "/proc/out.exr",
            "--listen",
            "127.0.0.1:0",
        ])
        .env("KUGEL_TOKEN", TOKEN)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("cannot write to the output folder /proc"), "{e}");
}

#[test]
fn kugel_token_makes_tokens_the_coordinator_accepts() {
    let o = Command::new(&bins().0).arg("token").output().unwrap();
    assert!(o.status.success());
    let t = String::from_utf8(o.stdout).unwrap();
    assert!(kugel_protocol::AuthKey::from_token(&t).is_ok(), "{t:?}");
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("token");
    let o = Command::new(&bins().0)
        .args(["token", "-o", f.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success());
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(std::fs::metadata(&f).unwrap().permissions().mode() & 0o777, 0o600);
    assert!(kugel_protocol::AuthKey::load(Some(&f)).is_ok());
    // It never overwrites a token file.
    let o = Command::new(&bins().0)
        .args(["token", "-o", f.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
}
