//! Tests of the lit integral's split of a piece into sub-intervals.

use super::*;

/// A piece of σ = 0.5 over `t ∈ [1, 3]`, entered at optical depth 0.2.
fn piece() -> Piece {
    Piece {
        t0: 1.0,
        t1: 3.0,
        sigma: 0.5,
        sigma_ext: 0.5,
        emit_simple: [0.0; 3],
        color: [0.5; 3],
        len: 2.0,
        rel_err: 0.0,
    }
}

#[test]
fn sub_intervals_cover_the_piece_and_smooth_its_own_ends_only_when_asked() {
    let p = piece();
    let map = PieceMap {
        piece: &p,
        tau0: 0.2,
        tau1: 0.2 + p.sigma * p.len,
        lam0: 0.0,
    };
    let (w_start, w_end) = (-libm::expm1(-map.tau0), -libm::expm1(-map.tau1));
    // Break points before, inside and after the piece (sorted, in t).
    let breaks = [0.5, 1.4, 2.2, 2.9, 3.5];
    for smooth_ends in [false, true] {
        let mut subs = Vec::new();
        sub_intervals(&map, &breaks, smooth_ends, &mut subs);
        // The three breaks inside make four sub-intervals, end to end over [w(t0), w(t1)].
        assert_eq!(subs.len(), 4);
        assert_eq!((subs[0].wa, subs[3].wb), (w_start, w_end));
        for (a, b) in subs.iter().zip(&subs[1..]) {
            assert_eq!(a.wb, b.wa);
            assert!(a.wa < a.wb);
            // Every break inside is smoothed on both of its sides.
            assert!(a.right && b.left);
        }
        // The piece's own ends, as asked: the weighted rule smooths them, so that every
        // sub-interval vanishes at both ends and takes the Lobatto rules.
        assert_eq!((subs[0].left, subs[3].right), (smooth_ends, smooth_ends));
        // Smoothed or not, an end maps to itself, and w'(u) = 0 exactly where smoothed.
        for s in &subs {
            assert_eq!((s.map(0.0).0, s.map(1.0).0), (s.wa, s.wb));
            assert_eq!(s.map(0.0).1 == 0.0, s.left);
            assert_eq!(s.map(1.0).1 == 0.0, s.right);
        }
    }
}
