//! Results: checked against their tile, voted on, accepted or rejected; losers excluded.

use kugel_protocol::{hex, CoordMsg, TileResult};
use kugel_shared::image::Tile;
use kugel_shared::scheduler::{Verdict, WorkerId};
use tracing::warn;

use crate::manifest::FaultReport;

use super::journal_writer::{commit, JournalCmd};
use super::{Shared, State};

pub(super) fn on_result(shared: &Shared, id: WorkerId, r: TileResult) -> Option<CoordMsg> {
    let index = r.index;
    let reject = |reason: String| {
        warn!(worker = id, tile = index, "rejected result: {reason}");
        Some(CoordMsg::Rejected { index, reason })
    };
    if r.job_id != shared.info.job_id {
        return reject(format!(
            "result for job {}, this coordinator runs job {}",
            hex(&r.job_id),
            hex(&shared.info.job_id)
        ));
    }
    let Some(expected) = shared.tiles.get(index as usize) else {
        return reject(format!(
            "unknown tile {index}: the job has {} tiles",
            shared.tiles.len()
        ));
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
    if rect != Some(*expected) || bytes.len() != 16 + 20 * expected.pixel_count() {
        return reject(format!(
            "tile {index}: {} canonical bytes for {:?}, expected {} bytes for {:?}",
            bytes.len(),
            rect,
            16 + 20 * expected.pixel_count(),
            expected
        ));
    }
    // Re-hash: the worker's hash must describe the bytes that arrived.
    let hash = *blake3::hash(bytes).as_bytes();
    if hash != r.hash {
        return reject(format!(
            "tile {index}: the worker's hash {} does not match its pixels ({})",
            hex(&r.hash),
            hex(&hash)
        ));
    }
    let mut st = shared.lock();
    if let Some(p) = st.peers.get_mut(&id) {
        p.submitted += 1;
    }
    match st.sched.submit(id, index, hash) {
        Verdict::Accept { hash, faulty } => {
            for f in faulty {
                let its = st.votes.get(&(index, f)).map(|h| hex(h)).unwrap_or_default();
                exclude(&mut st, f, index, its, hex(&hash));
            }
            st.votes.retain(|k, _| k.0 != index);
            commit(&mut st, index, hash, r.canonical);
            None
        }
        Verdict::Recorded => {
            st.votes.insert((index, id), hash);
            None
        }
        Verdict::Dispute => {
            warn!(tile = index, "two workers disagree on tile {index}; asking a third");
            st.votes.insert((index, id), hash);
            None
        }
        Verdict::Duplicate { matches } => {
            if !matches {
                warn!(worker = id, tile = index, "late result differs from the accepted one");
            }
            None
        }
        Verdict::Repeat => None,
        Verdict::UnknownTile => reject(format!("unknown tile {index}")),
        Verdict::Excluded => reject("this worker is excluded".into()),
        Verdict::Unresolvable => {
            st.fatal = Some(format!(
                "tile {index}: {} renders on different workers and no two agree; check the workers' builds (renderer version {})",
                kugel_shared::scheduler::MAX_RENDERS_PER_TILE,
                kugel_shared::RENDERER_VERSION
            ));
            drop(st);
            shared.changed.notify_one();
            None
        }
    }
}

/// Exclude a worker that lost a vote: report it, drop its leases and votes, reopen the
/// tiles it decided alone (revoking their journal records), and disconnect it.
pub(super) fn exclude(st: &mut State, w: WorkerId, tile: u32, its_hash: String, majority_hash: String) {
    let ex = st.sched.exclude(w);
    st.votes.retain(|k, _| k.1 != w);
    let (name, address) = match st.peers.get_mut(&w) {
        Some(p) => {
            p.excluded = true;
            let _ = p.tx.send(CoordMsg::Refused {
                reason: format!("excluded: your render of tile {tile} disagreed with the majority"),
            });
            (p.name.clone(), p.address.clone())
        }
        None => (format!("worker {w}"), String::new()),
    };
    warn!(
        worker = %name, peer = %address, tile,
        "FAULTY WORKER: its tile {tile} hashes to {its_hash}, the majority's to {majority_hash}; excluded, {} tile(s) it decided alone will be rendered again",
        ex.revoked.len()
    );
    st.faults.push(FaultReport {
        worker: name,
        address,
        tile,
        its_hash,
        majority_hash,
    });
    if let Some(tx) = &st.journal_tx {
        for &index in &ex.revoked {
            let _ = tx.send(JournalCmd::Revoke { index });
        }
    }
}
