//! Leasing: who may render which work unit, for how long, and what happens when a
//! lease lapses or its worker leaves (the rules are in the doc of [`super`]).

use super::*;

impl Scheduler {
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

    pub(super) fn release_leases(&mut self, w: WorkerId) {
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
}
