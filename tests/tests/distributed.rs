//! Distributed rendering with real processes on 127.0.0.1: `kugel serve`, `kugel resume`
//! and `kugel-worker`, against the in-process render of the same tiny scene.
//!
//! Every wait is bounded. Tests synchronise on what the processes say (the coordinator's
//! "listening on" line, log lines, `kugel status`), not on sleeps.
//!
//! This file holds the harness (the binaries, the tiny scene, child processes and their
//! lines) and the plain runs; recovery from dead workers, coordinators and journals is in
//! `distributed/recovery.rs`, hostile peers and faulty workers in `distributed/hostile.rs`.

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

mod hostile;
mod recovery;
