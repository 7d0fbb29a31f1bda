//! Distributed rendering that recovers: a killed or silent worker's tiles go to others, a
//! killed coordinator resumes from its journal, and a journal of another job, or one
//! damaged or forged, is refused or costs only its bad records; the image stays identical.

use super::*;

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
