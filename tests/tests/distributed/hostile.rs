//! Distributed rendering among hostile peers: wrong tokens and malformed messages are
//! dropped while the coordinator carries on, and a faulty worker is caught by a worker on
//! another host and excluded.

use super::*;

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
            (result(job, 1, None), "expected 5136 bytes"),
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
