//! Results: checked against their lease and their tile, then accepted, held for a
//! confirmation, or sent to the coordinator's own render; hosts that lost excluded.

use std::net::IpAddr;

use kugel_protocol::{hex, Bytes, CoordMsg, TileResult};
use kugel_shared::image::Tile;
use kugel_shared::scheduler::{Check, Verdict, WorkerId};
use tracing::warn;

use crate::manifest::{FaultReport, Provenance};

use super::job::check_name;
use super::journal_writer::{commit, JournalCmd};
use super::{Shared, State};

/// What the coordinator's own render is called in provenance.
pub(super) const COORDINATOR: &str = "coordinator";

pub(super) fn on_result(shared: &Shared, id: WorkerId, r: TileResult) -> Option<CoordMsg> {
    let index = r.index;
    let reject = |st: &mut State, kind: &str, reason: String| {
        let (name, address) = st.peer_label(id);
        st.incident(kind, address, name, Some(index), reason.clone());
        Some(CoordMsg::Rejected { index, reason })
    };
    if r.job_id != shared.info.job_id {
        let reason = format!(
            "result for job {}, this coordinator runs job {}",
            hex(&r.job_id),
            hex(&shared.info.job_id)
        );
        return reject(&mut shared.lock(), "wrong-job", reason);
    }
    let units = shared.lock().sched.tile_count();
    let per = shared.tiles.len().max(1);
    let expected = (index as usize)
        .lt(&units)
        .then(|| shared.tiles.get(index as usize % per))
        .flatten();
    let Some(expected) = expected else {
        let reason = if units == per {
            format!("unknown tile {index}: the job has {units} tiles")
        } else {
            format!("unknown tile {index}: the job has {units} work units ({per} tiles per frame)")
        };
        return reject(&mut shared.lock(), "unknown-tile", reason);
    };
    let bytes = &r.canonical.0;
    let rect = (bytes.len() >= 16).then(|| {
        let u = |i: usize| u32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().expect("4 bytes"));
        Tile {
            x0: u(0),
            y0: u(1),
            width: u(2),
            height: u(3),
        }
    });
    let want_len = (expected.pixel_count() as u64)
        .checked_mul(20)
        .and_then(|b| b.checked_add(16));
    if rect != Some(*expected) || Some(bytes.len() as u64) != want_len {
        let got = rect.map_or("no rectangle".to_owned(), |t| t.to_string());
        let want = want_len.map_or("more than 2^64".to_owned(), |n| n.to_string());
        let reason = format!(
            "tile {index}: {} canonical bytes for the tile {got}, expected {want} bytes for the tile {expected}",
            bytes.len(),
        );
        let mut st = shared.lock();
        st.sched.drop_lease(id, index);
        return reject(&mut st, "malformed-result", reason);
    }
    // Values no render makes (a NaN, an alpha of 7) are refused whatever the hash says.
    if let Err(what) = kugel_shared::image::check_canonical_pixels(bytes) {
        let reason = format!("tile {index}: {what}");
        let mut st = shared.lock();
        st.sched.drop_lease(id, index);
        return reject(&mut st, "malformed-result", reason);
    }
    // Re-hash: the worker's hash must describe the bytes that arrived.
    let hash = *blake3::hash(bytes).as_bytes();
    if hash != r.hash {
        let reason = format!(
            "tile {index}: the worker's hash {} does not match its pixels ({})",
            hex(&r.hash),
            hex(&hash)
        );
        let mut st = shared.lock();
        st.sched.drop_lease(id, index);
        return reject(&mut st, "hash-mismatch", reason);
    }
    let now = shared.now();
    let mut st = shared.lock();
    if let Some(p) = st.peers.get_mut(&id) {
        p.submitted += 1;
    }
    match st.sched.submit(id, index, hash, now) {
        Verdict::Accept { hash } => {
            let prov = provenance(&st, index, false);
            commit(&mut st, index, hash, r.canonical, prov);
            None
        }
        Verdict::AwaitConfirmation => None,
        // A backup lease's result arrived first; this one is late, not wrong.
        Verdict::Superseded => None,
        Verdict::NeedLocal => {
            if st.sched.check(index) == Some(Check::Peer) {
                warn!(
                    tile = index,
                    "workers on two hosts disagree on tile {index}; the coordinator renders it to decide"
                );
            }
            drop(st);
            shared.arbiter.request(index);
            None
        }
        Verdict::NotLeased => reject(
            &mut st,
            "unleased-result",
            format!("tile {index} is not leased to this connection now; the result does not count"),
        ),
        Verdict::UnknownTile => reject(&mut st, "unknown-tile", format!("unknown tile {index}")),
        Verdict::Excluded => reject(&mut st, "excluded-result", "this worker's host is excluded".into()),
    }
}

/// The provenance of an accepted tile, from the scheduler's record of its votes.
fn provenance(st: &State, index: u32, local: bool) -> Provenance {
    let p = st.sched.provenance(index);
    let label = |w: WorkerId| {
        st.peers
            .get(&w)
            .map(|p| p.label())
            .unwrap_or_else(|| format!("worker {w}"))
    };
    let mut confirmed_by: Vec<String> = p.confirmed_by.iter().map(|&w| label(w)).collect();
    let rendered_by = match p.rendered_by {
        Some(w) => label(w),
        None => COORDINATOR.to_owned(),
    };
    if local && p.rendered_by.is_some() {
        confirmed_by.push(COORDINATOR.to_owned());
    }
    Provenance {
        check: check_name(st.sched.check(index).unwrap_or(Check::None)).to_owned(),
        rendered_by,
        confirmed_by,
    }
}

/// The coordinator rendered `index` itself: accept its render, and exclude the hosts
/// of every worker whose result differed.
pub(super) fn settle(shared: &Shared, index: u32, canonical: Vec<u8>) {
    let hash = *blake3::hash(&canonical).as_bytes();
    let mut st = shared.lock();
    let Some(s) = st.sched.local_result(index, hash) else {
        return;
    };
    let prov = provenance(&st, index, true);
    for (w, host, theirs) in s.losers {
        exclude_host(&mut st, host, w, index, hex(&theirs), hex(&hash));
    }
    commit(&mut st, index, hash, Bytes(canonical), prov);
}

/// Exclude `host` for the rest of the job: its result for `tile` (from worker `w`)
/// differed from the coordinator's render. Its connections are told and dropped; tiles
/// accepted on its renders alone are reopened (their journal records revoked).
fn exclude_host(st: &mut State, host: IpAddr, w: WorkerId, tile: u32, its_hash: String, accepted_hash: String) {
    let already = st.sched.is_host_excluded(host);
    let ex = st.sched.exclude_host(host);
    let (name, address) = st.peer_label(w);
    for c in &ex.workers {
        if let Some(p) = st.peers.get_mut(c) {
            p.excluded = true;
            let _ = p.tx.send(CoordMsg::Refused {
                reason: format!(
                    "excluded: a render of tile {tile} from your host differs from the coordinator's own render"
                ),
            });
        }
    }
    warn!(
        worker = %name, peer = %address, tile,
        "FAULTY WORKER: its tile {tile} hashes to {its_hash}, the coordinator's own render to {accepted_hash}; host {host} is excluded for the rest of the job ({} connection(s)), {} tile(s) accepted on its renders alone will be rendered again",
        ex.workers.len(),
        ex.revoked.len()
    );
    if !already || !st.faults.iter().any(|f| f.tile == tile && f.address == address) {
        st.faults.push(FaultReport {
            worker: name,
            address,
            tile,
            its_hash,
            accepted_hash,
        });
    }
    for &index in &ex.revoked {
        st.book.revoke(index);
        st.provenance[index as usize].rendered_by.clear();
        st.provenance[index as usize].confirmed_by.clear();
    }
    if let Some(tx) = &st.journal_tx {
        for &index in &ex.revoked {
            let _ = tx.send(JournalCmd::Revoke { index });
        }
    }
}
