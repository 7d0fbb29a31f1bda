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
