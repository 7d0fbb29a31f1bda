//! The journal's tests: records survive a reopen and a torn tail, a flipped byte costs its
//! record only, records without the key are refused, and another job's journal is named.

use super::*;
use kugel_shared::image::{Pixel, Tile, TileImage};
use kugel_shared::Scene;

const KEY: JournalKey = [3; 32];

fn scene() -> Scene {
    let text = r#"
            [image]
            width = 8
            height = 4
            [camera]
            eye = [0.0, 0.0, 5.0]
            look_at = [0.0, 0.0, 0.0]
            up = [0.0, 1.0, 0.0]
            fov_y_deg = 40.0
        "#;
    Scene::from_toml_str(text, Path::new("t.toml"), Path::new(".")).unwrap()
}

fn header(s: &Scene) -> JobHeader {
    JobHeader {
        format: JOURNAL_FORMAT,
        job_id: [1; 16],
        scene_hash: *s.content_hash().as_bytes(),
        settings: RenderSettings::default(),
        width: 8,
        height: 4,
        tile_size: 4,
        verify_fraction: 0.0,
        verify_local: 0.0,
        verify_seed: 0,
        renderer_version: "test".into(),
        output: "out.exr".into(),
        scene_path: None,
        frames: Vec::new(),
    }
}

#[test]
fn frame_lists_read_as_ranges() {
    assert_eq!(frames_summary(&[]), "still (no --frames)");
    assert_eq!(frames_summary(&[3]), "frame 3");
    assert_eq!(frames_summary(&[0, 1, 2, 3]), "0..3 (4 frames)");
    assert_eq!(frames_summary(&[0, 5, 10]), "0..10:5 (3 frames)");
    assert_eq!(frames_summary(&[0, 7]), "frames 0, 7");
    assert_eq!(frames_summary(&[0, 1, 5]), "3 frames from 0 to 5");
    let mut a = header(&scene());
    let mut b = a.clone();
    a.frames = vec![0, 1, 2];
    b.frames = vec![0, 1, 2, 3];
    let (field, theirs, ours) = a.mismatch(&b).unwrap();
    assert_eq!(
        (field, theirs.as_str(), ours.as_str()),
        ("frames", "0..2 (3 frames)", "0..3 (4 frames)")
    );
}

fn tile_record(index: u32, v: f32) -> Record {
    let t = TileImage {
        tile: Tile {
            x0: 4 * index,
            y0: 0,
            width: 4,
            height: 4,
        },
        pixels: vec![
            Pixel {
                rgba: [v; 4],
                error: 0.0
            };
            16
        ],
    };
    Record::Tile {
        index,
        hash: *t.hash().as_bytes(),
        canonical: Bytes(t.canonical_bytes()),
        provenance: Provenance::default(),
    }
}

#[test]
fn records_survive_reopen_and_a_torn_tail_is_discarded() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene();
    let h = header(&s);
    let (mut j, r) = Journal::open(dir.path(), &KEY, &h).unwrap();
    assert!(r.created);
    j.append(&[tile_record(0, 0.5)]).unwrap();
    j.append(&[tile_record(1, 0.25)]).unwrap();
    drop(j);
    // Tear the last record in half.
    let path = dir.path().join(JOURNAL_FILE);
    let len = std::fs::metadata(&path).unwrap().len();
    let f = OpenOptions::new().write(true).open(&path).unwrap();
    f.set_len(len - 40).unwrap();
    drop(f);
    let (mut j, r) = Journal::open(dir.path(), &KEY, &h).unwrap();
    assert!(!r.created);
    assert_eq!(r.tiles.keys().copied().collect::<Vec<_>>(), vec![0]);
    assert!(r.discarded_bytes > 0 && r.bad_tail == r.discarded_bytes);
    // Appending after the truncation yields a clean journal again; replay twice agrees.
    j.append(&[tile_record(1, 0.25), Record::Revoke { index: 0 }]).unwrap();
    drop(j);
    for _ in 0..2 {
        let r = Journal::replay(&path, &KEY).unwrap();
        assert_eq!(r.discarded_bytes, 0);
        assert_eq!(r.tiles.keys().copied().collect::<Vec<_>>(), vec![1]);
    }
    assert_eq!(Journal::load_job(dir.path(), &KEY).unwrap(), h);
}

#[test]
fn a_flipped_byte_mid_journal_costs_that_record_only_and_a_copy_is_kept() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene();
    let h = header(&s);
    let (mut j, _) = Journal::open(dir.path(), &KEY, &h).unwrap();
    for i in 0..5 {
        j.append(&[tile_record(i, 0.5)]).unwrap();
    }
    drop(j);
    let path = dir.path().join(JOURNAL_FILE);
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    // A byte in the middle of the third tile record (of five, after the header).
    let rec = (n - header_len(&h)) / 5;
    bytes[header_len(&h) + 2 * rec + rec / 2] ^= 0x10;
    std::fs::write(&path, &bytes).unwrap();
    let (mut j, r) = Journal::open(dir.path(), &KEY, &h).unwrap();
    assert_eq!(r.tiles.keys().copied().collect::<Vec<_>>(), vec![0, 1, 3, 4]);
    assert_eq!(r.damaged.len(), 1);
    assert_eq!(r.bad_tail, 0);
    let copy = r.damaged_copy.clone().unwrap();
    assert_eq!(
        std::fs::read(&copy).unwrap(),
        bytes,
        "the damaged file is kept as found"
    );
    assert_eq!(std::fs::metadata(&path).unwrap().len(), n as u64, "nothing truncated");
    j.append(&[tile_record(2, 0.5)]).unwrap();
    drop(j);
    let r = Journal::replay(&path, &KEY).unwrap();
    assert_eq!(r.tiles.len(), 5);
}

fn header_len(h: &JobHeader) -> usize {
    let mut v = Vec::new();
    encode_record(&KEY, &Record::Header(h.clone()), &mut v);
    v.len()
}

#[test]
fn records_without_the_key_and_absurd_sizes_are_not_accepted() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene();
    let h = header(&s);
    let (mut j, _) = Journal::open(dir.path(), &KEY, &h).unwrap();
    j.append(&[tile_record(0, 0.5)]).unwrap();
    drop(j);
    let path = dir.path().join(JOURNAL_FILE);
    // A forger without the token writes a well-framed record under another key.
    let mut forged = Vec::new();
    encode_record(&[7; 32], &tile_record(1, 9.0), &mut forged);
    // And a record claiming 2^31 x 2^31 pixels, framed with the right key.
    let huge = Record::Tile {
        index: 1,
        hash: [0; 32],
        canonical: Bytes(
            [0u32, 0, 1 << 31, 1 << 31]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        ),
        provenance: Provenance::default(),
    };
    encode_record(&KEY, &huge, &mut forged);
    let mut f = OpenOptions::new().append(true).open(&path).unwrap();
    f.write_all(&forged).unwrap();
    drop(f);
    let r = Journal::replay(&path, &KEY).unwrap();
    assert_eq!(
        r.tiles.len(),
        2,
        "the forged record is skipped, the huge one is framed correctly"
    );
    assert!(
        kugel_protocol::tile_from_canonical(&r.tiles[&1].1 .0).is_none(),
        "and rejected on decoding"
    );
    assert!(
        Journal::replay(&path, &[8; 32]).is_err(),
        "another token cannot read the header"
    );
}

#[test]
fn another_jobs_journal_is_refused_with_the_differing_field() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene();
    let h = header(&s);
    Journal::open(dir.path(), &KEY, &h).unwrap();
    let mut other = h.clone();
    other.tile_size = 8;
    let err = Journal::open(dir.path(), &KEY, &other).err().unwrap().to_string();
    assert!(err.contains("tile size is 4, this render's is 8"), "{err}");
    let mut other = h.clone();
    other.scene_hash = [9; 32];
    let err = Journal::open(dir.path(), &KEY, &other).err().unwrap().to_string();
    assert!(err.contains("scene hash"), "{err}");
    // A different job id alone is a resume, not a mismatch.
    let mut same = h.clone();
    same.job_id = [2; 16];
    let (_, r) = Journal::open(dir.path(), &KEY, &same).unwrap();
    assert_eq!(r.header.job_id, [1; 16]);
}
