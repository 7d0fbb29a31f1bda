//! The scene's files on their way to the workers: by hash, in verified chunks, from a
//! cache or a shared path (`kugel_protocol::transfer`, `worker/src/fetch.rs`), with real
//! processes on 127.0.0.1.

use std::path::{Path, PathBuf};

use kugel_coordinator::local::{render_distributed_full, LocalOptions};
use kugel_shared::settings::RenderSettings;
use kugel_shared::Scene;

use super::distributed::{bins, manifest_of, reference_hash, serve, serve_to, worker_with};

/// A scene of `n` particles in a CSV file (about 40 bytes a particle) beside the scene
/// file; the image is small, so it renders in a moment.
fn csv_scene(dir: &Path, n: usize) -> (PathBuf, PathBuf) {
    let csv = dir.join("cloud.csv");
    let mut text = String::from("x,y,z,radius,r,g,b,opacity\n");
    for i in 0..n {
        // A deterministic, well-spread cloud in [-2, 2]^3.
        let f = |k: usize| ((i * 2_654_435_761 + k * 40_503) % 10_007) as f64 / 10_007.0 * 4.0 - 2.0;
        text.push_str(&format!(
            "{:.5},{:.5},{:.5},0.08,0.{},0.5,0.8,0.{}\n",
            f(1),
            f(2),
            f(3),
            1 + i % 9,
            2 + i % 7
        ));
    }
    std::fs::write(&csv, text).unwrap();
    let scene = dir.join("cloud.toml");
    std::fs::write(
        &scene,
        r#"
[image]
width = 40
height = 30
[camera]
eye = [0.0, 0.5, 9.0]
look_at = [0.0, 0.0, 0.0]
[[light]]
kind = "directional"
direction = [-0.4, -1.0, -0.3]
[render]
accuracy = "preview"
[[particles]]
file = "cloud.csv"
"#,
    )
    .unwrap();
    (scene, csv)
}

fn settings(scene: &Path) -> RenderSettings {
    RenderSettings::from_spec(&Scene::load(scene).unwrap().render)
}

#[test]
fn a_scene_larger_than_one_frame_reaches_two_workers_and_renders_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, csv) = csv_scene(dir.path(), 4000);
    bins();
    let max_frame = 64 << 10;
    let file_bytes = std::fs::metadata(&csv).unwrap().len();
    assert!(
        file_bytes > 2 * max_frame as u64,
        "the particle file must span several frames"
    );
    let opts = LocalOptions {
        workers: 2,
        threads_per_worker: Some(1),
        tile_size: 8,
        max_frame,
        worker_args: vec!["--no-shared-paths".into()],
        ..LocalOptions::default()
    };
    let r = render_distributed_full(&scene, &settings(&scene), &opts).unwrap();
    assert_eq!(r.image.hash().to_hex().to_string(), reference_hash(&scene));
    // Both workers fetched both files (the particle file and the scene file), in chunks.
    let scene_bytes = std::fs::metadata(&scene).unwrap().len();
    assert_eq!(r.scene_bytes_sent, 2 * (file_bytes + scene_bytes));
}

#[test]
fn local_workers_read_the_files_by_path_and_download_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, _) = csv_scene(dir.path(), 500);
    bins();
    let opts = LocalOptions {
        workers: 2,
        threads_per_worker: Some(1),
        tile_size: 8,
        ..LocalOptions::default()
    };
    let r = render_distributed_full(&scene, &settings(&scene), &opts).unwrap();
    assert_eq!(r.image.hash().to_hex().to_string(), reference_hash(&scene));
    assert_eq!(
        r.scene_bytes_sent, 0,
        "a worker that sees the files must not download them"
    );
}

#[test]
fn a_chunk_corrupted_in_transit_is_detected_and_fetched_again() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, _) = csv_scene(dir.path(), 500);
    let out = dir.path().join("out.exr");
    let mut c = serve(&["serve", scene.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    // Chunk 0 is the scene file, chunk 1 the particle file's first.
    let mut w = worker_with(
        &c.addr,
        "corrupted",
        &[("KUGEL_WORKER_FAULT", "corrupt-chunk:1")],
        &["--no-shared-paths"],
    );
    assert!(c.proc.wait() && w.wait(), "{}", w.stderr.text());
    let log = w.stderr.text();
    assert!(
        log.contains("failed its BLAKE3 check on arrival; fetching it again"),
        "{log}"
    );
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
}

#[test]
fn a_worker_with_a_cache_fetches_once_and_then_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, csv) = csv_scene(dir.path(), 500);
    let cache = dir.path().join("cache");
    let total = std::fs::metadata(&csv).unwrap().len() + std::fs::metadata(&scene).unwrap().len();
    for run in 0..2 {
        let out = dir.path().join(format!("out{run}.exr"));
        let mut c = serve(&["serve", scene.to_str().unwrap(), "-o", out.to_str().unwrap()]);
        let mut w = worker_with(
            &c.addr,
            "cached",
            &[],
            &["--cache-dir", cache.to_str().unwrap(), "--no-shared-paths"],
        );
        assert!(c.proc.wait() && w.wait(), "{}", w.stderr.text());
        assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
        let (log, coord) = (w.stderr.text(), c.proc.stderr.text());
        // The first job fetches and caches the files; the second finds them by hash.
        let sent = if run == 0 { total as f64 / 1e6 } else { 0.0 };
        assert!(
            coord.contains(&format!("scene files sent {sent:.1} MB")),
            "run {run}: {coord}"
        );
        assert_eq!(log.contains("from the cache"), run == 1, "run {run}: {log}");
    }
}

#[test]
fn a_file_changed_after_the_coordinator_read_it_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, csv) = csv_scene(dir.path(), 500);
    let out = dir.path().join("out.exr");
    let c = serve(&["serve", scene.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    // The coordinator has scanned the scene; now the particle file changes (same size).
    let text = std::fs::read_to_string(&csv).unwrap().replacen("0.08,", "0.09,", 1);
    std::fs::write(&csv, text).unwrap();
    // A connect timeout well inside the test's limit: a worker that cannot reach the
    // coordinator says so instead of retrying silently past it.
    let mut w = worker_with(&c.addr, "stale", &[], &["--connect-timeout", "20"]);
    assert!(
        !w.wait_beside(&c.proc),
        "the worker must not render a scene that is not the job's"
    );
    let log = w.stderr.text();
    assert!(
        log.contains("cloud.csv") && log.contains("changed since the job started"),
        "{log}"
    );
    assert!(
        c.proc.stderr.text().contains("cloud.csv changed since the job started"),
        "{}",
        c.proc.stderr.text()
    );
}

#[test]
fn a_file_changed_keeping_its_size_and_time_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, csv) = csv_scene(dir.path(), 500);
    let out = dir.path().join("out.exr");
    let c = serve(&["serve", scene.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    // The same size and the same modification time: only the hash can tell. The worker
    // finds the chunk wrong on arrival and asks again; the coordinator hashes the chunk
    // it is asked for again and refuses, naming the file.
    let modified = std::fs::metadata(&csv).unwrap().modified().unwrap();
    let text = std::fs::read_to_string(&csv).unwrap().replacen("0.08,", "0.09,", 1);
    std::fs::write(&csv, text).unwrap();
    std::fs::File::options()
        .write(true)
        .open(&csv)
        .unwrap()
        .set_modified(modified)
        .unwrap();
    assert_eq!(std::fs::metadata(&csv).unwrap().modified().unwrap(), modified);
    let mut w = worker_with(&c.addr, "stale", &[], &[]);
    assert!(!w.wait(), "the worker must not render a scene that is not the job's");
    let log = w.stderr.text();
    assert!(
        log.contains("cloud.csv changed since the job started (its chunk 0 no longer matches"),
        "{log}"
    );
    assert_eq!(log.matches("failed its BLAKE3 check on arrival").count(), 1, "{log}");
    assert!(
        c.proc.stderr.text().contains("cloud.csv changed since the job started"),
        "{}",
        c.proc.stderr.text()
    );
}

/// A particle file of several 4 MiB chunks (`kugel serve`'s chunk size): ~10 MB of CSV.
fn multi_chunk_scene(dir: &Path) -> (PathBuf, PathBuf, u64) {
    let (scene, csv) = csv_scene(dir, 250_000);
    let len = std::fs::metadata(&csv).unwrap().len();
    assert!(
        len > 2 * kugel_shared::content::CHUNK_SIZE as u64,
        "the particle file must span three chunks or more"
    );
    (scene, csv, len)
}

/// The number after `key=` in `line`.
fn field(line: &str, key: &str) -> u64 {
    let at = line
        .find(&format!("{key}="))
        .unwrap_or_else(|| panic!("no {key}= in {line}"))
        + key.len()
        + 1;
    line[at..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn a_worker_cut_off_mid_download_resumes_and_fetches_only_what_it_lacks() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, _, csv_len) = multi_chunk_scene(dir.path());
    let cache = dir.path().join("cache");
    let out = dir.path().join("out.exr");
    let mut c = serve(&["serve", scene.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    let args = ["--cache-dir", cache.to_str().unwrap(), "--no-shared-paths"];
    // The scene file (one chunk) and the particle file's first chunk are written, then
    // the worker stops.
    let mut cut = worker_with(&c.addr, "cut", &[("KUGEL_WORKER_FAULT", "exit-after-chunks:2")], &args);
    assert!(!cut.wait(), "the faulty worker must fail");
    assert!(
        cut.stderr.text().contains("exiting after 2 chunks written"),
        "{}",
        cut.stderr.text()
    );
    let mut again = worker_with(&c.addr, "again", &[], &args);
    assert!(c.proc.wait() && again.wait(), "{}", again.stderr.text());
    let log = again.stderr.text();
    let resumed = log
        .lines()
        .find(|l| l.contains("resuming a partial download") && l.contains("cloud.csv"))
        .unwrap_or_else(|| panic!("the particle file's download did not resume: {log}"));
    // What the second worker fetched: the particle file less the chunks it kept (each
    // 4 MiB, the last one shorter), and nothing of the scene file.
    let fetching = again.stderr.wait_for("fetching the scene's files from the coordinator");
    let (bytes, kept) = (field(&fetching, "bytes"), field(resumed, "chunks"));
    let chunk = kugel_shared::content::CHUNK_SIZE as u64;
    assert_eq!(
        kept, 1,
        "exactly two chunks were written, the scene file and one of this: {log}"
    );
    assert!(
        csv_len - kept * chunk <= bytes && bytes < csv_len - (kept - 1) * chunk,
        "fetched {bytes} of {csv_len} bytes with {kept} chunks kept: {log}"
    );
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
}

#[test]
fn a_chunk_corrupted_in_a_large_file_is_fetched_again_once() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, _, csv_len) = multi_chunk_scene(dir.path());
    let scene_len = std::fs::metadata(&scene).unwrap().len();
    let out = dir.path().join("out.exr");
    let mut c = serve(&["serve", scene.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    // Received chunk 2 is the particle file's second (whole 4 MiB) chunk.
    let mut w = worker_with(
        &c.addr,
        "corrupted",
        &[("KUGEL_WORKER_FAULT", "corrupt-chunk:2")],
        &["--no-shared-paths"],
    );
    assert!(c.proc.wait() && w.wait(), "{}", w.stderr.text());
    let log = w.stderr.text();
    assert_eq!(log.matches("failed its BLAKE3 check on arrival").count(), 1, "{log}");
    // The coordinator sent every byte once, and the corrupted chunk twice.
    let sent = c.proc.stderr.wait_for("worker fetched the scene's files");
    assert_eq!(
        field(&sent, "bytes"),
        scene_len + csv_len + kugel_shared::content::CHUNK_SIZE as u64,
        "{sent}"
    );
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
}

#[test]
fn a_slow_cache_disk_slows_the_download_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, _, _) = multi_chunk_scene(dir.path());
    let out = dir.path().join("out.exr");
    // Each chunk takes longer to write than the coordinator waits for a silent worker:
    // the worker must keep heartbeating while its writer is busy.
    let mut c = serve_to(&scene, &out, &["--lease-timeout", "1", "--heartbeat", "0.2"]);
    let mut w = worker_with(
        &c.addr,
        "slow-disk",
        &[("KUGEL_WORKER_FAULT", "slow-write:1500")],
        &["--no-shared-paths"],
    );
    assert!(
        c.proc.wait() && w.wait(),
        "{}\n{}",
        w.stderr.text(),
        c.proc.stderr.text()
    );
    assert!(!c.proc.stderr.text().contains("silent"), "{}", c.proc.stderr.text());
    assert_eq!(manifest_of(&out).image_hash, reference_hash(&scene));
}
