//! The tile scheduler: a pure state machine over tiles (pending, leased until a
//! deadline, voted, committed) and workers. Time comes in as an argument (milliseconds
//! on any monotonic clock), so it is tested without sockets or sleeps.
//!
//! A tile needs one result, or two from different workers if it is in the verification
//! sample. Two results that disagree call for a third render on a third worker; the
//! hash with two votes wins and the workers that voted otherwise are reported as faulty
//! (the caller excludes them). A tile the scheduler accepts is `Committing` until the
//! caller has made it durable (journalled) and calls [`Scheduler::committed`]; only then
//! does it count as done.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

/// A connection's identity, assigned by the caller.
pub type WorkerId = u64;
/// Milliseconds on the caller's monotonic clock.
pub type Millis = u64;
/// A tile's BLAKE3 hash.
pub type Hash = [u8; 32];

/// More renders than this for one tile without two agreeing means something other than
/// one faulty worker is wrong; the job stops.
pub const MAX_RENDERS_PER_TILE: usize = 6;

#[derive(Clone, Debug, PartialEq, Eq)]
enum Phase {
    Open,
    Committing(Hash),
    Done(Hash),
}

#[derive(Clone, Debug)]
struct Lease {
    worker: WorkerId,
    deadline: Millis,
    /// A lease is never renewed past this, so a worker that heartbeats but never
    /// finishes (a hung render thread) loses the tile.
    hard_deadline: Millis,
}

#[derive(Clone, Debug)]
struct Slot {
    phase: Phase,
    needed: usize,
    votes: Vec<(WorkerId, Hash)>,
    leases: Vec<Lease>,
    /// The workers whose votes decided the tile (for revocation on exclusion).
    deciders: Vec<WorkerId>,
}

impl Slot {
    fn wants_lease(&self) -> bool {
        self.phase == Phase::Open && self.votes.len() + self.leases.len() < self.needed
    }
    fn involves(&self, w: WorkerId) -> bool {
        self.votes.iter().any(|v| v.0 == w) || self.leases.iter().any(|l| l.worker == w)
    }
}

#[derive(Clone, Debug, Default)]
struct WorkerState {
    leased: BTreeSet<u32>,
    excluded: bool,
    connected: bool,
}

/// Lease and expiry policy.
#[derive(Clone, Copy, Debug)]
pub struct LeasePolicy {
    /// A lease lapses this long after it was granted or last renewed by a heartbeat.
    pub timeout: Millis,
    /// A lease lapses this long after it was granted, whatever the heartbeats.
    pub max_age: Millis,
}

/// The outcome of a submitted result.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// The tile is decided: make it durable, then call `committed`. `faulty` lists
    /// workers whose results disagreed with the majority.
    Accept { hash: Hash, faulty: Vec<WorkerId> },
    /// The vote was recorded; the tile needs more results before it is decided.
    Recorded,
    /// Two results disagree: a further render was requested.
    Dispute,
    /// The tile was already decided; `matches` says whether this result agrees.
    Duplicate { matches: bool },
    /// The worker has already voted on this tile: ignored.
    Repeat,
    /// No such tile.
    UnknownTile,
    /// The worker is excluded (or unknown): its results no longer count.
    Excluded,
    /// `MAX_RENDERS_PER_TILE` results and no two agree: the job cannot finish correctly.
    Unresolvable,
}

/// What exclusion undid.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Exclusion {
    /// Tiles that had been decided on this worker's vote alone and must be rendered
    /// again (their journal records should be revoked).
    pub revoked: Vec<u32>,
}

/// Queue one entry per lease the tile still wants, in front (released tiles go first,
/// since they are the oldest work). Surplus entries are harmless: `lease` skips them.
fn requeue(queue: &mut VecDeque<u32>, slot: &Slot, t: u32) {
    if slot.wants_lease() {
        for _ in 0..slot.needed - slot.votes.len() - slot.leases.len() {
            queue.push_front(t);
        }
    }
}

/// The scheduler. See the module documentation.
#[derive(Clone, Debug)]
pub struct Scheduler {
    slots: Vec<Slot>,
    /// Tiles that may want another lease; stale entries are skipped when popped.
    queue: VecDeque<u32>,
    workers: BTreeMap<WorkerId, WorkerState>,
    policy: LeasePolicy,
    done: usize,
}

impl Scheduler {
    /// A scheduler over `tiles` tiles; `verify(i)` says whether tile `i` is in the
    /// verification sample (rendered by two different workers).
    pub fn new(tiles: usize, verify: impl Fn(u32) -> bool, policy: LeasePolicy) -> Scheduler {
        let slots = (0..tiles as u32)
            .map(|i| Slot {
                phase: Phase::Open,
                needed: if verify(i) { 2 } else { 1 },
                votes: Vec::new(),
                leases: Vec::new(),
                deciders: Vec::new(),
            })
            .collect::<Vec<_>>();
        let mut queue = VecDeque::with_capacity(tiles * 2);
        for (i, s) in slots.iter().enumerate() {
            for _ in 0..s.needed {
                queue.push_back(i as u32);
            }
        }
        Scheduler {
            slots,
            queue,
            workers: BTreeMap::new(),
            policy,
            done: 0,
        }
    }

    pub fn tile_count(&self) -> usize {
        self.slots.len()
    }

    /// Tiles committed.
    pub fn done_count(&self) -> usize {
        self.done
    }

    pub fn is_complete(&self) -> bool {
        self.done == self.slots.len()
    }

    pub fn is_done(&self, tile: u32) -> bool {
        matches!(self.slots.get(tile as usize).map(|s| &s.phase), Some(Phase::Done(_)))
    }

    /// Tiles currently leased (to any worker).
    pub fn leased_count(&self) -> usize {
        self.workers.values().map(|w| w.leased.len()).sum()
    }

    /// Mark a tile done from an earlier run's journal, without a vote.
    pub fn restore(&mut self, tile: u32, hash: Hash) {
        if let Some(s) = self.slots.get_mut(tile as usize) {
            if !matches!(s.phase, Phase::Done(_)) {
                self.done += 1;
            }
            s.phase = Phase::Done(hash);
        }
    }

    pub fn connect(&mut self, w: WorkerId) {
        self.workers.entry(w).or_default().connected = true;
    }

    pub fn is_excluded(&self, w: WorkerId) -> bool {
        self.workers.get(&w).is_some_and(|s| s.excluded)
    }

    /// Lease up to `max` tiles to worker `w`: tiles it has no lease on or vote for.
    pub fn lease(&mut self, w: WorkerId, now: Millis, max: usize) -> Vec<u32> {
        let Some(ws) = self.workers.get(&w) else {
            return Vec::new();
        };
        if ws.excluded || !ws.connected {
            return Vec::new();
        }
        let mut out = Vec::new();
        let mut skipped = Vec::new();
        // Look at each queued entry at most once per call.
        let mut budget = self.queue.len();
        while out.len() < max && budget > 0 {
            budget -= 1;
            let Some(t) = self.queue.pop_front() else {
                break;
            };
            let slot = &mut self.slots[t as usize];
            if !slot.wants_lease() {
                continue; // stale entry
            }
            if slot.involves(w) {
                skipped.push(t);
                continue;
            }
            slot.leases.push(Lease {
                worker: w,
                deadline: now + self.policy.timeout,
                hard_deadline: now + self.policy.max_age,
            });
            if slot.wants_lease() {
                self.queue.push_front(t);
            }
            out.push(t);
        }
        // Tiles this worker may not take go back in front, in order, for other workers.
        for t in skipped.into_iter().rev() {
            self.queue.push_front(t);
        }
        let ws = self.workers.get_mut(&w).expect("checked above");
        ws.leased.extend(out.iter().copied());
        out
    }

    /// A heartbeat from `w`: renew its leases up to their hard deadlines.
    pub fn renew(&mut self, w: WorkerId, now: Millis) {
        let Some(ws) = self.workers.get(&w) else {
            return;
        };
        for &t in &ws.leased {
            for l in self.slots[t as usize].leases.iter_mut().filter(|l| l.worker == w) {
                l.deadline = (now + self.policy.timeout).min(l.hard_deadline);
            }
        }
    }

    /// Drop every lease whose deadline has passed; returns the tiles released.
    pub fn expire(&mut self, now: Millis) -> Vec<u32> {
        let mut released = Vec::new();
        for (t, slot) in self.slots.iter_mut().enumerate() {
            let before = slot.leases.len();
            let workers = &mut self.workers;
            slot.leases.retain(|l| {
                let keep = l.deadline > now;
                if !keep {
                    if let Some(ws) = workers.get_mut(&l.worker) {
                        ws.leased.remove(&(t as u32));
                    }
                }
                keep
            });
            if slot.leases.len() < before {
                released.push(t as u32);
            }
        }
        // Requeue in reverse so that the released tiles leave the queue in tile order.
        for &t in released.iter().rev() {
            requeue(&mut self.queue, &self.slots[t as usize], t);
        }
        released
    }

    /// The worker disconnected: its leases return to the queue at once.
    pub fn disconnect(&mut self, w: WorkerId) {
        if let Some(ws) = self.workers.get_mut(&w) {
            ws.connected = false;
        }
        self.release_leases(w);
    }

    fn release_leases(&mut self, w: WorkerId) {
        let Some(ws) = self.workers.get_mut(&w) else {
            return;
        };
        let leased = std::mem::take(&mut ws.leased);
        for t in leased.into_iter().rev() {
            let slot = &mut self.slots[t as usize];
            slot.leases.retain(|l| l.worker != w);
            requeue(&mut self.queue, slot, t);
        }
    }

    /// Exclude a faulty worker: drop its leases and undecided votes, and reopen tiles
    /// decided on its vote alone.
    pub fn exclude(&mut self, w: WorkerId) -> Exclusion {
        self.workers.entry(w).or_default().excluded = true;
        self.release_leases(w);
        let mut revoked = Vec::new();
        for (t, slot) in self.slots.iter_mut().enumerate() {
            let before = slot.votes.len();
            if slot.phase == Phase::Open {
                slot.votes.retain(|v| v.0 != w);
            }
            let decided_by_w_alone = !matches!(slot.phase, Phase::Open) && slot.deciders == [w];
            if decided_by_w_alone {
                if matches!(slot.phase, Phase::Done(_)) {
                    self.done -= 1;
                }
                slot.phase = Phase::Open;
                slot.votes.clear();
                slot.deciders.clear();
                revoked.push(t as u32);
            }
            if slot.votes.len() < before || decided_by_w_alone {
                requeue(&mut self.queue, slot, t as u32);
            }
        }
        Exclusion { revoked }
    }

    /// A result from `w` for `tile` with hash `hash`.
    pub fn submit(&mut self, w: WorkerId, tile: u32, hash: Hash) -> Verdict {
        if self.workers.get(&w).is_none_or(|s| s.excluded) {
            return Verdict::Excluded;
        }
        let Some(slot) = self.slots.get_mut(tile as usize) else {
            return Verdict::UnknownTile;
        };
        // Whatever happens below, this worker's lease on the tile is over.
        slot.leases.retain(|l| l.worker != w);
        if let Some(ws) = self.workers.get_mut(&w) {
            ws.leased.remove(&tile);
        }
        match slot.phase {
            Phase::Committing(h) | Phase::Done(h) => return Verdict::Duplicate { matches: h == hash },
            Phase::Open => {}
        }
        if slot.votes.iter().any(|v| v.0 == w) {
            return Verdict::Repeat;
        }
        slot.votes.push((w, hash));
        let agreeing = slot.votes.iter().filter(|v| v.1 == hash).count();
        let decided = match slot.needed {
            1 | 2 => agreeing == slot.needed,
            _ => agreeing >= 2,
        };
        if decided {
            let faulty: Vec<WorkerId> = slot.votes.iter().filter(|v| v.1 != hash).map(|v| v.0).collect();
            slot.deciders = slot.votes.iter().filter(|v| v.1 == hash).map(|v| v.0).collect();
            slot.phase = Phase::Committing(hash);
            // Other outstanding leases on a decided tile are moot; their results will
            // be duplicates.
            for l in std::mem::take(&mut slot.leases) {
                if let Some(ws) = self.workers.get_mut(&l.worker) {
                    ws.leased.remove(&tile);
                }
            }
            return Verdict::Accept { hash, faulty };
        }
        let all_in = slot.votes.len() >= slot.needed;
        if all_in {
            // The votes so far do not decide the tile: ask for one more render.
            if slot.votes.len() >= MAX_RENDERS_PER_TILE {
                return Verdict::Unresolvable;
            }
            slot.needed = slot.votes.len() + 1;
            requeue(&mut self.queue, slot, tile);
            return Verdict::Dispute;
        }
        Verdict::Recorded
    }

    /// The accepted tile is durable: it counts as done. False if the tile was not
    /// awaiting commit (it was revoked meanwhile, or is already done).
    pub fn committed(&mut self, tile: u32) -> bool {
        if let Some(slot) = self.slots.get_mut(tile as usize) {
            if let Phase::Committing(h) = slot.phase {
                slot.phase = Phase::Done(h);
                self.done += 1;
                return true;
            }
        }
        false
    }

    /// The committed hash of every tile, in order, once all are done.
    pub fn hashes(&self) -> Option<Vec<Hash>> {
        self.slots
            .iter()
            .map(|s| match s.phase {
                Phase::Done(h) => Some(h),
                _ => None,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const POLICY: LeasePolicy = LeasePolicy {
        timeout: 1000,
        max_age: 5000,
    };
    const A: WorkerId = 1;
    const B: WorkerId = 2;
    const C: WorkerId = 3;

    fn h(x: u8) -> Hash {
        [x; 32]
    }

    fn accept_and_commit(s: &mut Scheduler, w: WorkerId, t: u32, hash: Hash) {
        assert!(matches!(s.submit(w, t, hash), Verdict::Accept { .. }));
        assert!(s.committed(t));
        assert!(!s.committed(t), "committing twice counts once");
    }

    #[test]
    fn each_tile_is_leased_once_and_completes() {
        let mut s = Scheduler::new(5, |_| false, POLICY);
        s.connect(A);
        s.connect(B);
        assert_eq!(s.lease(A, 0, 3), vec![0, 1, 2]);
        assert_eq!(s.lease(B, 0, 3), vec![3, 4]);
        assert_eq!(s.lease(B, 0, 3), Vec::<u32>::new());
        for t in 0..5 {
            accept_and_commit(&mut s, if t < 3 { A } else { B }, t, h(t as u8));
        }
        assert!(s.is_complete());
        assert_eq!(s.hashes().unwrap()[4], h(4));
    }

    #[test]
    fn accepted_tiles_are_not_done_until_committed() {
        let mut s = Scheduler::new(1, |_| false, POLICY);
        s.connect(A);
        s.lease(A, 0, 1);
        assert_eq!(
            s.submit(A, 0, h(1)),
            Verdict::Accept {
                hash: h(1),
                faulty: vec![]
            }
        );
        assert!(!s.is_complete());
        s.committed(0);
        assert!(s.is_complete());
    }

    #[test]
    fn expired_leases_are_leased_again_and_heartbeats_renew_until_max_age() {
        let mut s = Scheduler::new(2, |_| false, POLICY);
        s.connect(A);
        s.connect(B);
        assert_eq!(s.lease(A, 0, 2), vec![0, 1]);
        s.renew(A, 900);
        assert_eq!(s.expire(1500), Vec::<u32>::new(), "renewed at 900, lapses at 1900");
        for t in (1900..=4900).step_by(900) {
            s.renew(A, t);
        }
        assert_eq!(s.expire(4999), Vec::<u32>::new());
        // A hung worker keeps heartbeating, but the hard deadline is 5000.
        s.renew(A, 5000);
        assert_eq!(s.expire(5000), vec![0, 1]);
        assert_eq!(s.lease(B, 5000, 5), vec![0, 1]);
        // The late result from A is still welcome (the first to arrive decides).
        assert!(matches!(s.submit(A, 0, h(9)), Verdict::Accept { .. }));
        assert_eq!(s.submit(B, 0, h(9)), Verdict::Duplicate { matches: true });
    }

    #[test]
    fn disconnect_releases_leases_at_once() {
        let mut s = Scheduler::new(3, |_| false, POLICY);
        s.connect(A);
        s.connect(B);
        s.lease(A, 0, 3);
        assert!(s.lease(B, 0, 3).is_empty());
        s.disconnect(A);
        assert_eq!(s.lease(B, 1, 3), vec![0, 1, 2]);
        assert!(s.lease(A, 1, 3).is_empty(), "a disconnected worker gets nothing");
    }

    #[test]
    fn sampled_tiles_go_to_two_different_workers() {
        let mut s = Scheduler::new(2, |t| t == 1, POLICY);
        s.connect(A);
        s.connect(B);
        assert_eq!(s.lease(A, 0, 5), vec![0, 1]);
        assert_eq!(s.lease(A, 0, 5), Vec::<u32>::new(), "A may not verify itself");
        assert_eq!(s.lease(B, 0, 5), vec![1]);
        assert_eq!(s.submit(A, 1, h(1)), Verdict::Recorded);
        assert_eq!(s.submit(A, 1, h(1)), Verdict::Repeat);
        assert_eq!(
            s.submit(B, 1, h(1)),
            Verdict::Accept {
                hash: h(1),
                faulty: vec![]
            }
        );
    }

    #[test]
    fn disagreement_calls_a_third_worker_and_the_majority_wins() {
        let mut s = Scheduler::new(1, |_| true, POLICY);
        for w in [A, B, C] {
            s.connect(w);
        }
        s.lease(A, 0, 1);
        s.lease(B, 0, 1);
        assert_eq!(s.submit(A, 0, h(1)), Verdict::Recorded);
        assert_eq!(s.submit(B, 0, h(2)), Verdict::Dispute);
        assert!(s.lease(A, 0, 1).is_empty() && s.lease(B, 0, 1).is_empty());
        assert_eq!(s.lease(C, 0, 1), vec![0]);
        assert_eq!(
            s.submit(C, 0, h(1)),
            Verdict::Accept {
                hash: h(1),
                faulty: vec![B]
            }
        );
        assert_eq!(s.exclude(B), Exclusion::default());
        assert_eq!(s.submit(B, 0, h(2)), Verdict::Excluded);
    }

    #[test]
    fn excluding_a_worker_reopens_tiles_it_decided_alone() {
        let mut s = Scheduler::new(3, |t| t == 2, POLICY);
        s.connect(A);
        s.connect(B);
        s.lease(A, 0, 3);
        accept_and_commit(&mut s, A, 0, h(0));
        s.lease(B, 0, 3);
        accept_and_commit(&mut s, B, 1, h(1));
        assert_eq!(s.submit(A, 2, h(2)), Verdict::Recorded);
        assert_eq!(s.done_count(), 2);
        let ex = s.exclude(A);
        assert_eq!(ex.revoked, vec![0]);
        assert_eq!(s.done_count(), 1);
        // Tile 0 needs a render; tile 2 lost A's vote and needs one more besides B's lease.
        assert_eq!(s.lease(C, 0, 5), Vec::<u32>::new(), "C is not connected yet");
        s.connect(C);
        let mut got = s.lease(C, 0, 5);
        got.sort();
        assert_eq!(got, vec![0, 2]);
    }

    #[test]
    fn unknown_tiles_and_unknown_workers_are_rejected() {
        let mut s = Scheduler::new(1, |_| false, POLICY);
        s.connect(A);
        assert_eq!(s.submit(A, 7, h(0)), Verdict::UnknownTile);
        assert_eq!(s.submit(99, 0, h(0)), Verdict::Excluded);
    }

    #[test]
    fn restored_tiles_are_never_leased() {
        let mut s = Scheduler::new(3, |_| false, POLICY);
        s.restore(1, h(1));
        s.restore(1, h(1));
        assert_eq!(s.done_count(), 1);
        s.connect(A);
        assert_eq!(s.lease(A, 0, 5), vec![0, 2]);
    }

    #[test]
    fn no_agreement_after_max_renders_is_unresolvable() {
        let mut s = Scheduler::new(1, |_| true, POLICY);
        let mut last = Verdict::Recorded;
        for w in 1..=MAX_RENDERS_PER_TILE as u64 {
            s.connect(w);
            assert_eq!(s.lease(w, 0, 1), vec![0]);
            last = s.submit(w, 0, h(w as u8));
        }
        assert_eq!(last, Verdict::Unresolvable);
    }
}
