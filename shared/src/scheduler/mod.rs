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

mod lease;
mod verify;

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
}

#[cfg(test)]
mod tests;
