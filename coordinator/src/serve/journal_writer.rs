//! The journal thread and the commit of accepted tiles: a tile counts as done only after
//! its record is durable (group commit: one fsync per batch).

use std::sync::mpsc as std_mpsc;

use kugel_protocol::{tile_from_canonical, Bytes};
use kugel_shared::image::TileImage;

use crate::journal::{Journal, Record};
use crate::manifest::Provenance;

use super::{Shared, State};

pub(super) enum JournalCmd {
    Tile {
        index: u32,
        hash: [u8; 32],
        canonical: Bytes,
        provenance: Provenance,
    },
    Revoke {
        index: u32,
    },
}

/// The journal thread: write what arrives in batches, fsync once per batch, then count
/// the batch's tiles as done.
pub(super) fn journal_loop(mut journal: Journal, rx: std_mpsc::Receiver<JournalCmd>, shared: &Shared) {
    let mut batch = Vec::new();
    while let Ok(first) = rx.recv() {
        batch.push(first);
        while batch.len() < 8192 {
            match rx.try_recv() {
                Ok(c) => batch.push(c),
                Err(_) => break,
            }
        }
        // Decode the pixels now, so that the records can take the bytes without a copy.
        let mut decoded = Vec::new();
        let records: Vec<Record> = batch
            .drain(..)
            .map(|c| match c {
                JournalCmd::Tile {
                    index,
                    hash,
                    canonical,
                    provenance,
                } => {
                    if let Some(t) = tile_from_canonical(&canonical.0) {
                        decoded.push((index, t));
                    }
                    Record::Tile {
                        index,
                        hash,
                        canonical,
                        provenance,
                    }
                }
                JournalCmd::Revoke { index } => Record::Revoke { index },
            })
            .collect();
        if let Err(e) = journal.append(&records) {
            let mut st = shared.lock();
            st.fatal = Some(format!("cannot write the journal {}: {e}", journal.path().display()));
            drop(st);
            shared.changed.notify_one();
            return;
        }
        let mut st = shared.lock();
        for (index, tile) in &decoded {
            mark_committed(&mut st, *index, tile);
        }
        let complete = st.sched.is_complete();
        drop(st);
        if complete {
            shared.changed.notify_one();
        }
    }
}

pub(super) fn mark_committed(st: &mut State, index: u32, tile: &TileImage) {
    if st.sched.committed(index) {
        if let Some(write) = st.book.insert(index, tile) {
            if let Some(tx) = &st.frame_tx {
                let _ = tx.send(write);
            }
        }
        st.committed += 1;
        if st.first_commit.is_none() {
            tracing::info!("first tile committed (tile {index})");
        }
        st.first_commit.get_or_insert_with(std::time::Instant::now);
    }
}

/// Make an accepted tile durable (journal) or, without a journal, done at once.
pub(super) fn commit(st: &mut State, index: u32, hash: [u8; 32], canonical: Bytes, provenance: Provenance) {
    st.provenance[index as usize] = provenance.clone();
    match &st.journal_tx {
        Some(tx) => {
            // The journal thread marks the tile done after the fsync. If the thread has
            // died, `fatal` is set and the job is ending anyway.
            let _ = tx.send(JournalCmd::Tile {
                index,
                hash,
                canonical,
                provenance,
            });
        }
        None => {
            if let Some(tile) = tile_from_canonical(&canonical.0) {
                mark_committed(st, index, &tile);
            }
        }
    }
}
