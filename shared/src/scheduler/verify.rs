//! Results: a submitted hash against its tile's check (peer or local), votes per host,
//! the exclusion of hosts that lost, and commitment once a result is durable (the rules
//! are in the doc of [`super`]).

use super::*;

impl Scheduler {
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
