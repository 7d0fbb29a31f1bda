//! The tile scheduler: a pure state machine over tiles (open, leased until a deadline,
//! awaiting a check, committing, done) and workers. Time comes in as an argument
//! (milliseconds on any monotonic clock), so it is tested without sockets or sleeps.
//!
//! The threat model (docs/DISTRIBUTED.md) shapes every rule here:
//!
//! - **Leases are the only way in.** A result counts only if the worker holds a lease on
//!   that tile at that moment; anything else is [`Verdict::NotLeased`].
//! - **No hoarding.** A worker holds at most its cap of leases; the cap starts small and
//!   grows by two with every result delivered (slow start), up to a few tiles per declared
//!   thread. A lease that lapsed goes to a worker on another host first.
//! - **Verification by a render the coordinator trusts more than the submitter.** Workers
//!   share one token, so two connections may be one attacker: votes count per *host*,
//!   never per connection. A tile of the peer sample ([`Check::Peer`]) is confirmed by a
//!   second render that the scheduler leases to a worker on a different host; a tile of
//!   the local sample ([`Check::Local`]) is rendered by the coordinator itself. Any
//!   disagreement is settled by the coordinator's own render ([`Verdict::NeedLocal`]);
//!   the hosts that lost are excluded for the rest of the job, and the job never stops
//!   for it.
//!
//! The scheduler's tiles are *work units*: for an animation (`kugel serve --frames`)
//! unit `u` is tile `u % group` of frame `u / group` ([`Scheduler::with_groups`]). A
//! worker is leased units of the frame it was last leased first (it has that frame's
//! particles loaded), then the lowest units in the queue, so frames finish in order.
//!
//! A tile the scheduler accepts is `Committing` until the caller has made it durable
//! (journalled) and calls [`Scheduler::committed`]; only then does it count as done.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::net::IpAddr;

/// A connection's identity, assigned by the caller.
pub type WorkerId = u64;
/// Milliseconds on the caller's monotonic clock.
pub type Millis = u64;
/// A tile's BLAKE3 hash.
pub type Hash = [u8; 32];
/// Where a worker connects from: votes and exclusions are per host.
pub type Host = IpAddr;

/// Leases a new worker may hold before it has delivered anything.
pub const START_CAP: usize = 4;
/// Leases per declared thread, at most.
pub const LEASES_PER_THREAD: usize = 3;
/// Declared threads beyond this are not believed.
pub const MAX_THREADS: u32 = 1024;

/// How a tile is checked before it is accepted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Check {
    /// One worker's result is accepted as it is (unverified).
    None,
    /// A second worker on another host must render the same bytes.
    Peer,
    /// The coordinator renders the tile itself and compares.
    Local,
}

#[derive(Clone, Debug, PartialEq, Eq)]
enum Phase {
    Open,
    /// Waiting for the coordinator's own render.
    Local,
    Committing(Hash),
    Done(Hash),
}

#[derive(Clone, Debug)]
struct Lease {
    worker: WorkerId,
    granted: Millis,
    deadline: Millis,
    /// A lease is never renewed past this, so a worker that heartbeats but never
    /// finishes (a hung render, a hoarder) loses the tile.
    hard_deadline: Millis,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Vote {
    worker: WorkerId,
    host: Host,
    hash: Hash,
}

#[derive(Clone, Debug)]
struct Slot {
    phase: Phase,
    check: Check,
    /// Results received, first the primary render, then confirmations.
    votes: Vec<Vote>,
    /// The lease, and at most one backup lease given to an idle worker on another host
    /// once the first has been held for a lease timeout (the end of a job must not wait
    /// for a slow or hoarding worker).
    leases: Vec<Lease>,
    /// Workers whose lease ended because another's result decided the tile: their late
    /// results are ignored, not counted as violations.
    superseded: Vec<WorkerId>,
    /// Hosts whose lease on this tile lapsed: other hosts get it first.
    lapsed: Vec<Host>,
    /// The workers whose renders the accepted hash rests on (for revocation).
    deciders: Vec<WorkerId>,
    /// Whether the coordinator's own render confirmed the accepted hash.
    local_confirmed: bool,
    /// When the primary render arrived (a peer-sample tile then waits for confirmation).
    since: Millis,
}

impl Slot {
    fn wants_lease(&self) -> bool {
        if self.phase != Phase::Open || !self.leases.is_empty() {
            return false;
        }
        match self.check {
            Check::None | Check::Local => self.votes.is_empty(),
            Check::Peer => self.votes.len() < 2,
        }
    }

    fn voted_host(&self, h: Host) -> bool {
        self.votes.iter().any(|v| v.host == h)
    }
}

#[derive(Clone, Debug)]
struct WorkerState {
    host: Host,
    leased: BTreeSet<u32>,
    /// The most leases this worker may ever hold (from its declared threads).
    max_cap: usize,
    /// Results it delivered on a lease (grows its cap).
    delivered: usize,
    connected: bool,
    /// The group (frame) of the units it was last leased.
    last_group: Option<usize>,
}

impl WorkerState {
    fn cap(&self) -> usize {
        (START_CAP + 2 * self.delivered).min(self.max_cap)
    }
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
    /// The tile is decided: make it durable, then call `committed`.
    Accept { hash: Hash },
    /// Recorded; the tile awaits a confirmation by a worker on another host.
    AwaitConfirmation,
    /// Recorded; the coordinator must render the tile itself and call
    /// [`Scheduler::local_result`] (local sample, or two renders disagree).
    NeedLocal,
    /// The worker holds no lease on this tile now: the result does not count.
    NotLeased,
    /// The worker's lease ended when another worker's result for the tile arrived
    /// first (it had been backed up): ignored, not a violation.
    Superseded,
    /// No such tile.
    UnknownTile,
    /// The worker (or its host) is excluded, or unknown: its results no longer count.
    Excluded,
}

/// The coordinator's own render settled a tile.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Settlement {
    /// Workers whose results differed from the coordinator's render, with their hash.
    pub losers: Vec<(WorkerId, Host, Hash)>,
    /// Workers whose results matched.
    pub winners: Vec<WorkerId>,
}

/// What a host's exclusion undid.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Exclusion {
    /// Workers (connections) of the host, now excluded.
    pub workers: Vec<WorkerId>,
    /// Tiles that had been accepted on this host's render alone and must be rendered
    /// again (their journal records should be revoked).
    pub revoked: Vec<u32>,
}

/// Who made and who confirmed an accepted tile.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Provenance {
    pub rendered_by: Option<WorkerId>,
    pub confirmed_by: Vec<WorkerId>,
    pub local: bool,
}

/// The scheduler. See the module documentation.
#[derive(Clone, Debug)]
pub struct Scheduler {
    slots: Vec<Slot>,
    /// Tiles that may want a lease; stale entries are skipped when popped.
    queue: VecDeque<u32>,
    workers: BTreeMap<WorkerId, WorkerState>,
    excluded_hosts: BTreeSet<Host>,
    policy: LeasePolicy,
    done: usize,
    /// Tiles given a backup lease, with the worker that had held them too long, until
    /// the caller takes them ([`Scheduler::take_backed_up`]).
    backed_up: Vec<(u32, WorkerId)>,
    /// Units per group (an animation's tiles per frame); all units are one group by default.
    group: usize,
}

impl Scheduler {
    /// A scheduler over `tiles` tiles; `check(i)` says how tile `i` is verified.
    pub fn new(tiles: usize, check: impl Fn(u32) -> Check, policy: LeasePolicy) -> Scheduler {
        let slots = (0..tiles as u32)
            .map(|i| Slot {
                phase: Phase::Open,
                check: check(i),
                votes: Vec::new(),
                leases: Vec::new(),
                superseded: Vec::new(),
                lapsed: Vec::new(),
                deciders: Vec::new(),
                local_confirmed: false,
                since: 0,
            })
            .collect::<Vec<_>>();
        Scheduler {
            slots,
            queue: (0..tiles as u32).collect(),
            workers: BTreeMap::new(),
            excluded_hosts: BTreeSet::new(),
            policy,
            done: 0,
            backed_up: Vec::new(),
            group: tiles.max(1),
        }
    }

    /// Units come in groups of `group` consecutive indices (an animation's frames): a
    /// worker is leased units of the group it was last leased first.
    pub fn with_groups(mut self, group: usize) -> Scheduler {
        self.group = group.max(1);
        self
    }

    /// The group (frame) of unit `u`.
    pub fn group_of(&self, u: u32) -> usize {
        u as usize / self.group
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

    /// How tile `tile` is checked.
    pub fn check(&self, tile: u32) -> Option<Check> {
        self.slots.get(tile as usize).map(|s| s.check)
    }

    /// Tiles currently leased (to any worker).
    pub fn leased_count(&self) -> usize {
        self.slots.iter().filter(|s| !s.leases.is_empty()).count()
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

    /// A worker joined from `host`, declaring `threads` rendering threads. False (and
    /// nothing recorded) if the host is excluded.
    pub fn connect(&mut self, w: WorkerId, host: Host, threads: u32) -> bool {
        if self.excluded_hosts.contains(&host) {
            return false;
        }
        let max_cap = LEASES_PER_THREAD * threads.clamp(1, MAX_THREADS) as usize;
        self.workers.insert(
            w,
            WorkerState {
                host,
                leased: BTreeSet::new(),
                max_cap: max_cap.max(START_CAP),
                delivered: 0,
                connected: true,
                last_group: None,
            },
        );
        true
    }

    pub fn is_excluded(&self, w: WorkerId) -> bool {
        self.workers
            .get(&w)
            .is_none_or(|s| self.excluded_hosts.contains(&s.host))
    }

    pub fn is_host_excluded(&self, host: Host) -> bool {
        self.excluded_hosts.contains(&host)
    }

    /// Hosts excluded so far.
    pub fn excluded_hosts(&self) -> impl Iterator<Item = &Host> {
        self.excluded_hosts.iter()
    }

    /// How many more leases worker `w` may hold now.
    pub fn lease_room(&self, w: WorkerId) -> usize {
        self.workers
            .get(&w)
            .map(|ws| ws.cap().saturating_sub(ws.leased.len()))
            .unwrap_or(0)
    }

    /// Lease up to `max` tiles to worker `w` (within its cap): tiles whose votes so far
    /// come from other hosts, preferring tiles whose lease did not lapse on its host.
    pub fn lease(&mut self, w: WorkerId, now: Millis, max: usize) -> Vec<u32> {
        if self.is_excluded(w) {
            return Vec::new();
        }
        let Some(ws) = self.workers.get(&w) else {
            return Vec::new();
        };
        if !ws.connected {
            return Vec::new();
        }
        let host = ws.host;
        let max = max.min(self.lease_room(w));
        // Hosts that could take a tile this worker's host let lapse.
        let live_hosts: BTreeSet<Host> = self
            .workers
            .values()
            .filter(|s| s.connected && !self.excluded_hosts.contains(&s.host))
            .map(|s| s.host)
            .collect();
        let mut out = Vec::new();
        // First the units of the group (frame) this worker already has.
        let preferred = ws.last_group.filter(|_| self.group < self.slots.len());
        if let Some(g) = preferred {
            let mut taken = BTreeSet::new();
            for &t in self.queue.iter() {
                if out.len() >= max {
                    break;
                }
                if t as usize / self.group != g || taken.contains(&t) {
                    continue;
                }
                let slot = &mut self.slots[t as usize];
                let lapsed_here = slot.lapsed.contains(&host) && live_hosts.iter().any(|h| !slot.lapsed.contains(h));
                if !slot.wants_lease() || slot.voted_host(host) || lapsed_here {
                    continue;
                }
                slot.leases.push(Lease {
                    worker: w,
                    granted: now,
                    deadline: now + self.policy.timeout,
                    hard_deadline: now + self.policy.max_age,
                });
                taken.insert(t);
                out.push(t);
            }
            if !taken.is_empty() {
                self.queue.retain(|t| !taken.contains(t));
            }
        }
        let mut skipped = Vec::new();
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
            let lapsed_here = slot.lapsed.contains(&host) && live_hosts.iter().any(|h| !slot.lapsed.contains(h));
            if slot.voted_host(host) || lapsed_here {
                skipped.push(t);
                continue;
            }
            slot.leases.push(Lease {
                worker: w,
                granted: now,
                deadline: now + self.policy.timeout,
                hard_deadline: now + self.policy.max_age,
            });
            out.push(t);
        }
        // Tiles this worker may not take go back in front, in order, for other workers.
        for t in skipped.into_iter().rev() {
            self.queue.push_front(t);
        }
        if out.is_empty() && max > 0 {
            // Nothing left to lease: back up tiles another host has held for a lease
            // timeout, so a slow or hoarding worker cannot hold up the end of the job.
            let hosts: BTreeMap<WorkerId, Host> = self.workers.iter().map(|(&k, s)| (k, s.host)).collect();
            for (t, slot) in self.slots.iter_mut().enumerate() {
                if out.len() >= max {
                    break;
                }
                let stale = slot.phase == Phase::Open
                    && slot.leases.len() == 1
                    && now >= slot.leases[0].granted + self.policy.timeout
                    && hosts.get(&slot.leases[0].worker) != Some(&host)
                    && !slot.voted_host(host);
                if stale {
                    self.backed_up.push((t as u32, slot.leases[0].worker));
                    slot.leases.push(Lease {
                        worker: w,
                        granted: now,
                        deadline: now + self.policy.timeout,
                        hard_deadline: now + self.policy.max_age,
                    });
                    out.push(t as u32);
                }
            }
        }
        let group = self.group;
        let ws = self.workers.get_mut(&w).expect("checked above");
        ws.leased.extend(out.iter().copied());
        if let Some(&last) = out.last() {
            ws.last_group = Some(last as usize / group);
        }
        out
    }

    /// Tiles given a backup lease since the last call, and who had held each too long.
    pub fn take_backed_up(&mut self) -> Vec<(u32, WorkerId)> {
        std::mem::take(&mut self.backed_up)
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

    /// Drop every lease whose deadline has passed; returns the tiles released and who
    /// held them. Each goes to a worker on another host first.
    pub fn expire(&mut self, now: Millis) -> Vec<(u32, WorkerId)> {
        let mut released = Vec::new();
        let mut requeue = Vec::new();
        for (t, slot) in self.slots.iter_mut().enumerate() {
            if slot.leases.iter().all(|l| l.deadline > now) {
                continue;
            }
            let workers = &mut self.workers;
            slot.leases.retain(|l| {
                if l.deadline > now {
                    return true;
                }
                if let Some(ws) = workers.get_mut(&l.worker) {
                    ws.leased.remove(&(t as u32));
                    if !slot.lapsed.contains(&ws.host) {
                        slot.lapsed.push(ws.host);
                    }
                }
                released.push((t as u32, l.worker));
                false
            });
            if slot.leases.is_empty() {
                requeue.push(t as u32);
            }
        }
        for &t in requeue.iter().rev() {
            self.queue.push_front(t);
        }
        released
    }
    /// Give up `w`'s lease on `tile` (its result was malformed): the tile goes back in
    /// front of the queue.
    pub fn drop_lease(&mut self, w: WorkerId, tile: u32) {
        let Some(slot) = self.slots.get_mut(tile as usize) else {
            return;
        };
        if slot.leases.iter().any(|l| l.worker == w) {
            slot.leases.retain(|l| l.worker != w);
            if let Some(ws) = self.workers.get_mut(&w) {
                ws.leased.remove(&tile);
                if !slot.lapsed.contains(&ws.host) {
                    slot.lapsed.push(ws.host);
                }
            }
            if slot.leases.is_empty() {
                self.queue.push_front(tile);
            }
        }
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
            if slot.leases.iter().any(|l| l.worker == w) {
                slot.leases.retain(|l| l.worker != w);
                if slot.leases.is_empty() {
                    self.queue.push_front(t);
                }
            }
        }
    }

    /// Exclude a host for the rest of the job: every connection from it, its leases and
    /// undecided votes; tiles accepted on its renders alone are reopened.
    pub fn exclude_host(&mut self, host: Host) -> Exclusion {
        self.excluded_hosts.insert(host);
        let workers: Vec<WorkerId> = self
            .workers
            .iter()
            .filter(|(_, s)| s.host == host)
            .map(|(&w, _)| w)
            .collect();
        for &w in &workers {
            self.release_leases(w);
        }
        let mut revoked = Vec::new();
        for (t, slot) in self.slots.iter_mut().enumerate() {
            let t = t as u32;
            match slot.phase {
                Phase::Open => {
                    let before = slot.votes.len();
                    slot.votes.retain(|v| v.host != host);
                    if slot.votes.len() < before {
                        self.queue.push_front(t);
                    }
                }
                // The coordinator's own render decides these; the vote stays, to be
                // reported as a loser or winner.
                Phase::Local => {}
                Phase::Committing(_) | Phase::Done(_) => {
                    let alone = !slot.local_confirmed
                        && !slot.deciders.is_empty()
                        && slot.deciders.iter().all(|d| workers.contains(d));
                    if alone {
                        if matches!(slot.phase, Phase::Done(_)) {
                            self.done -= 1;
                        }
                        slot.phase = Phase::Open;
                        slot.votes.clear();
                        slot.deciders.clear();
                        revoked.push(t);
                        self.queue.push_front(t);
                    }
                }
            }
        }
        Exclusion { workers, revoked }
    }

    /// A result from `w` for `tile` with hash `hash`.
    pub fn submit(&mut self, w: WorkerId, tile: u32, hash: Hash, now: Millis) -> Verdict {
        if self.is_excluded(w) {
            return Verdict::Excluded;
        }
        let Some(slot) = self.slots.get_mut(tile as usize) else {
            return Verdict::UnknownTile;
        };
        if !slot.leases.iter().any(|l| l.worker == w) {
            if slot.superseded.contains(&w) {
                slot.superseded.retain(|&s| s != w);
                return Verdict::Superseded;
            }
            return Verdict::NotLeased;
        }
        // The tile moves on with this result: any other lease on it is over.
        for l in std::mem::take(&mut slot.leases) {
            if l.worker != w {
                if let Some(ws) = self.workers.get_mut(&l.worker) {
                    ws.leased.remove(&tile);
                }
                slot.superseded.push(l.worker);
            }
        }
        let ws = self.workers.get_mut(&w).expect("a leaseholder is a known worker");
        ws.leased.remove(&tile);
        ws.delivered += 1;
        let host = ws.host;
        slot.votes.push(Vote { worker: w, host, hash });
        let first = slot.votes[0].hash;
        let agree = slot.votes.iter().all(|v| v.hash == first);
        match (slot.check, slot.votes.len(), agree) {
            (Check::None, _, true) | (Check::Peer, 2.., true) => {
                slot.deciders = slot.votes.iter().map(|v| v.worker).collect();
                slot.phase = Phase::Committing(hash);
                Verdict::Accept { hash }
            }
            (Check::Peer, 1, _) => {
                slot.since = now;
                // Confirmations go first, so checks keep pace with the render.
                self.queue.push_front(tile);
                Verdict::AwaitConfirmation
            }
            _ => {
                slot.phase = Phase::Local;
                Verdict::NeedLocal
            }
        }
    }

    /// Tiles that have awaited a peer confirmation for `grace` ms that no connected
    /// worker can give (every live worker is on a host that already voted): they go to
    /// the coordinator's own render instead, and are returned for the caller to render.
    pub fn unconfirmable(&mut self, now: Millis, grace: Millis) -> Vec<u32> {
        let live: BTreeSet<Host> = self
            .workers
            .values()
            .filter(|s| s.connected && !self.excluded_hosts.contains(&s.host))
            .map(|s| s.host)
            .collect();
        let mut out = Vec::new();
        for (t, slot) in self.slots.iter_mut().enumerate() {
            if slot.phase == Phase::Open
                && slot.check == Check::Peer
                && slot.votes.len() == 1
                && slot.leases.is_empty()
                && now.saturating_sub(slot.since) >= grace
                && live.iter().all(|h| slot.voted_host(*h))
            {
                slot.phase = Phase::Local;
                out.push(t as u32);
            }
        }
        out
    }

    /// The coordinator's own render of `tile` hashes to `hash`: it is accepted, and the
    /// workers whose votes differ are returned as losers (the caller excludes their
    /// hosts). `None` if the tile was not waiting for it.
    pub fn local_result(&mut self, tile: u32, hash: Hash) -> Option<Settlement> {
        let slot = self.slots.get_mut(tile as usize)?;
        if slot.phase != Phase::Local {
            return None;
        }
        let mut s = Settlement::default();
        for v in &slot.votes {
            if v.hash == hash {
                s.winners.push(v.worker);
            } else {
                s.losers.push((v.worker, v.host, v.hash));
            }
        }
        slot.deciders = s.winners.clone();
        slot.local_confirmed = true;
        slot.phase = Phase::Committing(hash);
        Some(s)
    }

    /// Who rendered and who confirmed the accepted `tile`.
    pub fn provenance(&self, tile: u32) -> Provenance {
        let Some(slot) = self.slots.get(tile as usize) else {
            return Provenance::default();
        };
        let accepted = match slot.phase {
            Phase::Committing(h) | Phase::Done(h) => Some(h),
            _ => None,
        };
        let agreeing: Vec<WorkerId> = slot
            .votes
            .iter()
            .filter(|v| Some(v.hash) == accepted)
            .map(|v| v.worker)
            .collect();
        Provenance {
            rendered_by: agreeing.first().copied(),
            confirmed_by: agreeing.iter().skip(1).copied().collect(),
            local: slot.local_confirmed,
        }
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

    fn host(n: u8) -> Host {
        Host::from([127, 0, 0, n])
    }

    fn h(x: u8) -> Hash {
        [x; 32]
    }

    fn accept_and_commit(s: &mut Scheduler, w: WorkerId, t: u32, hash: Hash) {
        assert_eq!(s.submit(w, t, hash, 0), Verdict::Accept { hash });
        assert!(s.committed(t));
        assert!(!s.committed(t), "committing twice counts once");
    }

    #[test]
    fn each_tile_is_leased_once_and_completes() {
        let mut s = Scheduler::new(5, |_| Check::None, POLICY);
        s.connect(A, host(1), 1);
        s.connect(B, host(2), 1);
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
    fn results_without_a_lease_do_not_count() {
        let mut s = Scheduler::new(3, |_| Check::None, POLICY);
        s.connect(A, host(1), 1);
        s.connect(B, host(2), 1);
        assert_eq!(s.submit(A, 0, h(1), 0), Verdict::NotLeased);
        assert_eq!(s.lease(A, 0, 1), vec![0]);
        assert_eq!(s.submit(B, 0, h(1), 0), Verdict::NotLeased, "leased to A, not B");
        accept_and_commit(&mut s, A, 0, h(1));
        assert_eq!(
            s.submit(A, 0, h(1), 0),
            Verdict::NotLeased,
            "the lease ended with the result"
        );
        assert_eq!(s.submit(A, 9, h(1), 0), Verdict::UnknownTile);
    }

    #[test]
    fn leases_are_capped_and_the_cap_grows_with_delivered_results() {
        let mut s = Scheduler::new(100, |_| Check::None, POLICY);
        s.connect(A, host(1), 1000);
        let first = s.lease(A, 0, 1000);
        assert_eq!(first.len(), START_CAP, "a new worker holds only a few tiles");
        assert!(s.lease(A, 0, 1000).is_empty());
        for &t in &first {
            s.submit(A, t, h(0), 0);
        }
        assert_eq!(s.lease(A, 0, 1000).len(), START_CAP + 2 * START_CAP);
        let mut s = Scheduler::new(100, |_| Check::None, POLICY);
        s.connect(B, host(2), 1);
        for _ in 0..20 {
            for t in s.lease(B, 0, 1000) {
                s.submit(B, t, h(0), 0);
            }
        }
        assert_eq!(
            s.lease(B, 0, 1000).len(),
            START_CAP.max(LEASES_PER_THREAD),
            "one thread's cap"
        );
    }

    #[test]
    fn lapsed_leases_go_to_another_host_first() {
        let mut s = Scheduler::new(2, |_| Check::None, POLICY);
        s.connect(A, host(1), 1);
        assert_eq!(s.lease(A, 0, 2), vec![0, 1]);
        // Heartbeats renew only up to the hard deadline.
        s.renew(A, 900);
        assert!(s.expire(1500).is_empty());
        s.renew(A, 4500);
        assert_eq!(s.expire(5000), vec![(0, A), (1, A)]);
        // With no other host around, A may take them again...
        assert_eq!(s.lease(A, 5000, 1), vec![0]);
        // ...but once B is connected, B gets the rest first.
        s.connect(B, host(2), 1);
        assert!(s.lease(A, 5000, 1).is_empty());
        assert_eq!(s.lease(B, 5000, 1), vec![1]);
        assert_eq!(s.submit(A, 1, h(1), 0), Verdict::NotLeased);
    }

    #[test]
    fn tiles_held_too_long_are_backed_up_by_an_idle_host_and_the_first_result_wins() {
        let mut s = Scheduler::new(2, |_| Check::None, POLICY);
        s.connect(A, host(1), 1);
        s.connect(B, host(2), 1);
        assert_eq!(s.lease(A, 0, 2), vec![0, 1]);
        assert!(s.lease(B, 500, 2).is_empty(), "not before a lease timeout");
        assert_eq!(s.lease(B, 1000, 2), vec![0, 1]);
        assert_eq!(s.take_backed_up(), vec![(0, A), (1, A)]);
        assert_eq!(s.submit(B, 0, h(1), 1000), Verdict::Accept { hash: h(1) });
        assert_eq!(s.submit(A, 0, h(1), 1100), Verdict::Superseded);
        assert_eq!(s.submit(A, 0, h(1), 1100), Verdict::NotLeased, "only once");
        assert_eq!(s.submit(A, 1, h(2), 1100), Verdict::Accept { hash: h(2) });
        assert_eq!(s.submit(B, 1, h(2), 1200), Verdict::Superseded);
    }

    #[test]
    fn disconnect_releases_leases_at_once() {
        let mut s = Scheduler::new(2, |_| Check::None, POLICY);
        s.connect(A, host(1), 1);
        s.connect(B, host(2), 1);
        assert_eq!(s.lease(A, 0, 2), vec![0, 1]);
        s.disconnect(A);
        assert_eq!(s.lease(B, 0, 2), vec![0, 1]);
    }

    #[test]
    fn peer_checks_need_a_second_host() {
        let mut s = Scheduler::new(1, |_| Check::Peer, POLICY);
        s.connect(A, host(1), 1);
        s.connect(A + 10, host(1), 1); // A's second connection, same host
        s.connect(B, host(2), 1);
        assert_eq!(s.lease(A, 0, 1), vec![0]);
        assert_eq!(s.submit(A, 0, h(1), 0), Verdict::AwaitConfirmation);
        assert!(s.lease(A + 10, 0, 1).is_empty(), "the same host cannot confirm itself");
        assert_eq!(s.lease(B, 0, 1), vec![0]);
        assert_eq!(s.submit(B, 0, h(1), 0), Verdict::Accept { hash: h(1) });
        assert_eq!(
            s.provenance(0),
            Provenance {
                rendered_by: Some(A),
                confirmed_by: vec![B],
                local: false
            }
        );
    }

    #[test]
    fn disagreement_is_settled_locally_and_excludes_the_losing_host() {
        let mut s = Scheduler::new(3, |_| Check::Peer, POLICY);
        s.connect(A, host(1), 1);
        s.connect(B, host(2), 1);
        s.connect(C, host(2), 1); // B's colleague on the same host
        assert_eq!(s.lease(B, 0, 1), vec![0]);
        assert_eq!(s.submit(B, 0, h(9), 0), Verdict::AwaitConfirmation);
        assert_eq!(s.lease(A, 0, 1), vec![0]);
        assert_eq!(s.submit(A, 0, h(1), 0), Verdict::NeedLocal);
        assert!(!s.is_excluded(B));
        let st = s.local_result(0, h(1)).unwrap();
        assert_eq!(st.winners, vec![A]);
        assert_eq!(st.losers, vec![(B, host(2), h(9))]);
        let ex = s.exclude_host(host(2));
        assert_eq!(ex.workers, vec![B, C]);
        assert!(s.is_excluded(C), "exclusion is by host");
        assert!(!s.connect(C + 1, host(2), 1), "the host cannot rejoin under a new id");
        assert_eq!(s.submit(C, 1, h(1), 0), Verdict::Excluded);
        assert!(s.committed(0));
        assert!(s.provenance(0).local);
    }

    #[test]
    fn exclusion_reopens_tiles_accepted_on_that_host_alone() {
        let mut s = Scheduler::new(2, |_| Check::None, POLICY);
        s.connect(A, host(1), 1);
        s.connect(B, host(2), 1);
        assert_eq!(s.lease(B, 0, 1), vec![0]);
        accept_and_commit(&mut s, B, 0, h(5));
        let ex = s.exclude_host(host(2));
        assert_eq!(ex.revoked, vec![0]);
        assert_eq!(s.done_count(), 0);
        assert_eq!(s.lease(A, 0, 2), vec![0, 1]);
    }

    #[test]
    fn unconfirmable_tiles_go_to_the_local_render() {
        let mut s = Scheduler::new(1, |_| Check::Peer, POLICY);
        s.connect(A, host(1), 1);
        s.lease(A, 0, 1);
        assert_eq!(s.submit(A, 0, h(1), 0), Verdict::AwaitConfirmation);
        assert!(s.unconfirmable(10, 100).is_empty(), "not before the grace period");
        assert_eq!(s.unconfirmable(100, 100), vec![0]);
        assert!(s.unconfirmable(200, 100).is_empty());
        let st = s.local_result(0, h(1)).unwrap();
        assert_eq!(st.winners, vec![A]);
        assert!(s.committed(0));
    }

    #[test]
    fn local_checks_wait_for_the_coordinator() {
        let mut s = Scheduler::new(1, |_| Check::Local, POLICY);
        s.connect(A, host(1), 1);
        s.lease(A, 0, 1);
        assert_eq!(s.submit(A, 0, h(3), 0), Verdict::NeedLocal);
        assert!(!s.committed(0));
        assert_eq!(s.local_result(0, h(3)).unwrap().losers, vec![]);
        assert!(s.local_result(0, h(3)).is_none(), "settled once");
        assert!(s.committed(0));
    }

    #[test]
    fn workers_keep_to_their_frame_then_take_the_lowest_open_one() {
        // Three frames of four tiles.
        let mut s = Scheduler::new(12, |_| Check::None, POLICY).with_groups(4);
        s.connect(A, host(1), 1);
        s.connect(B, host(2), 1);
        assert_eq!(s.lease(A, 0, 2), vec![0, 1]);
        assert_eq!(s.lease(B, 0, 2), vec![2, 3]);
        assert_eq!(s.group_of(3), 0);
        // A's tile 1 lapses (A went quiet) and comes back to the front of the queue.
        s.drop_lease(A, 1);
        for t in [0, 2, 3] {
            let w = if t == 0 { A } else { B };
            accept_and_commit(&mut s, w, t, h(t as u8));
        }
        // B had frame 0: tile 1 is still its frame's, so B gets it before frame 1.
        assert_eq!(s.lease(B, 0, 1), vec![1]);
        // A's frame 0 has nothing open: it takes the lowest open frame (1)...
        assert_eq!(s.lease(A, 0, 2), vec![4, 5]);
        // ...and keeps to it, even when B moved on to frame 1 as well.
        assert_eq!(s.lease(B, 0, 1), vec![6]);
        accept_and_commit(&mut s, B, 1, h(1));
        s.drop_lease(B, 6);
        // Units of frame 2 are ahead in the queue only after frame 1's: A gets 6 and 7.
        assert_eq!(s.lease(A, 0, 2), vec![6, 7]);
    }

    #[test]
    fn restore_counts_tiles_done_without_votes() {
        let mut s = Scheduler::new(3, |_| Check::Peer, POLICY);
        s.restore(1, h(1));
        s.restore(1, h(1));
        assert_eq!(s.done_count(), 1);
        s.connect(A, host(1), 1);
        assert_eq!(s.lease(A, 0, 3), vec![0, 2]);
    }
}
