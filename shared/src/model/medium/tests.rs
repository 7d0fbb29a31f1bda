//! Tests of the medium along one ray: chords, the sweep, opaque clipping, the closed form.

use super::*;
use glam::DVec3;

/// A chord of exact end points (no error), for tests.
pub(crate) fn ch(t_in: f64, t_out: f64, index: u32, ext: bool) -> Chord {
    Chord {
        t_in,
        t_out,
        len: t_out - t_in,
        err: 0.0,
        index,
        ext,
    }
}

fn sphere(c: [f64; 3], r: f64, sigma: f64, color: [f64; 3]) -> Sphere {
    Sphere {
        center: DVec3::from(c),
        radius: r,
        sigma,
        color,
    }
}

#[test]
fn overlapping_chords_split_into_pieces() {
    let spheres = [
        sphere([0.0; 3], 1.0, 1.0, [1.0, 0.0, 0.0]),
        sphere([0.0; 3], 1.0, 3.0, [0.0, 1.0, 0.0]),
    ];
    let chords = [ch(0.0, 2.0, 0, true), ch(1.0, 3.0, 1, true)];
    let mut out = Vec::new();
    Sweep::default().pieces(&chords, &spheres, &mut out);
    assert_eq!(out.len(), 3);
    assert_eq!((out[0].t0, out[0].t1, out[0].sigma), (0.0, 1.0, 1.0));
    assert_eq!((out[1].t0, out[1].t1, out[1].sigma), (1.0, 2.0, 4.0));
    assert_eq!(out[1].color, [0.25, 0.75, 0.0]);
    assert_eq!(
        (out[2].t0, out[2].t1, out[2].sigma, out[2].color),
        (2.0, 3.0, 3.0, [0.0, 1.0, 0.0])
    );
}

#[test]
fn separate_chords_give_the_same_pieces_as_the_general_sweep() {
    let spheres = [
        sphere([0.0; 3], 1.0, 0.7, [0.1, 0.2, 0.3]),
        sphere([0.0; 3], 1.0, 2.5, [0.9, 0.8, 0.7]),
    ];
    let sep = [ch(0.0, 1.0, 0, true), ch(1.5, 2.0, 1, false)];
    let mut fast = Vec::new();
    Sweep::default().pieces(&sep, &spheres, &mut fast);
    // The same chords plus a third that overlaps nothing of theirs but forces the
    // general sweep; its pieces must come out unchanged.
    let spheres3 = [spheres[0], spheres[1], sphere([0.0; 3], 1.0, 1.0, [0.5; 3])];
    let mut all = sep.to_vec();
    all.push(ch(3.0, 5.0, 2, true));
    all.push(ch(4.0, 6.0, 2, true));
    let mut general = Vec::new();
    Sweep::default().pieces(&all, &spheres3, &mut general);
    assert_eq!(&general[..2], &fast[..]);
}

/// The sweep as it was before issue 14 (a priority queue of the entered chords'
/// exits), kept here as the reference the sorted-exit sweep must match bit for bit.
fn heap_sweep(chords: &[Chord], spheres: &[Sphere]) -> Vec<Piece> {
    use std::cmp::Reverse;
    use std::collections::BinaryHeap;
    let mut out = Vec::new();
    let mut sums = ActiveSums::default();
    sums.reset(chords.len());
    // Every t here is ≥ 0, where the bits order as the values.
    let key = |t: f64| t.to_bits();
    let mut exits: BinaryHeap<Reverse<(u64, u32, usize)>> = BinaryHeap::new();
    let mut next = 0;
    let Some(first) = chords.first() else {
        return out;
    };
    let mut t_cur = first.t_in;
    loop {
        let t_entry = chords.get(next).map(|c| c.t_in);
        let t_exit = exits.peek().map(|e| chords[e.0 .2].t_out);
        let t_next = match (t_entry, t_exit) {
            (None, None) => break,
            (Some(a), None) => a,
            (None, Some(b)) => b,
            (Some(a), Some(b)) => a.min(b),
        };
        if t_next > t_cur && sums.alive_count > 0 {
            let p = sums.piece(t_cur, t_next, chords, spheres);
            if p.sigma > 0.0 {
                out.push(p);
            }
        }
        t_cur = t_next;
        while let Some(Reverse((_, _, pos))) = exits.peek().copied() {
            if chords[pos].t_out > t_cur {
                break;
            }
            exits.pop();
            sums.leave(pos, &spheres[chords[pos].index as usize], chords[pos].ext);
        }
        while let Some(c) = chords.get(next) {
            if c.t_in > t_cur {
                break;
            }
            sums.enter(next, &spheres[c.index as usize], c.ext);
            exits.push(Reverse((key(c.t_out), c.index, next)));
            next += 1;
        }
    }
    out
}

#[test]
fn sorted_exits_give_the_heap_sweeps_pieces_bit_for_bit() {
    // Random overlapping chords on a coarse grid of end points (so that entries and
    // exits tie, with each other and among themselves), a few with huge σ next to small
    // ones (the sums' recomputation), extended or not.
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = |n: u64| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 33) % n
    };
    for case in 0..2000 {
        let n = 1 + next(40) as usize;
        let spheres: Vec<Sphere> = (0..n)
            .map(|_| {
                let sigma = match next(10) {
                    0 => 1e12,
                    1 => 0.0,
                    _ => 0.1 + next(1000) as f64 / 100.0,
                };
                let col = [
                    next(256) as f64 / 255.0,
                    next(256) as f64 / 255.0,
                    next(256) as f64 / 255.0,
                ];
                sphere([0.0; 3], 1.0, sigma, col)
            })
            .collect();
        let mut chords: Vec<Chord> = (0..n)
            .map(|i| {
                let a = next(64) as f64 / 8.0;
                let len = (1 + next(48)) as f64 / 8.0;
                ch(a, a + len, i as u32, next(3) > 0)
            })
            .collect();
        sort_chords(&mut chords);
        let mut fast = Vec::new();
        Sweep::default().pieces(&chords, &spheres, &mut fast);
        let reference = heap_sweep(&chords, &spheres);
        assert_eq!(fast.len(), reference.len(), "case {case}");
        for (a, b) in fast.iter().zip(&reference) {
            // Bit for bit (PartialEq on f64 would also accept −0 for 0).
            let bits = |p: &Piece| {
                let mut v = vec![p.t0, p.t1, p.sigma, p.sigma_ext, p.len, p.rel_err];
                v.extend(p.emit_simple);
                v.extend(p.color);
                v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            };
            assert_eq!(bits(a), bits(b), "case {case}: {a:?} vs {b:?}");
        }
    }
}

#[test]
fn chords_of_no_length_are_skipped() {
    let spheres = [
        sphere([0.0; 3], 1.0, 1.0, [1.0; 3]),
        sphere([0.0; 3], 1.0, 2.0, [0.5; 3]),
    ];
    let chords = [ch(0.0, 2.0, 0, true), ch(1.0, 1.0, 1, true)];
    let mut out = Vec::new();
    Sweep::default().pieces(&chords, &spheres, &mut out);
    assert_eq!(out.len(), 2);
    assert_eq!((out[0].t0, out[0].t1, out[1].t0, out[1].t1), (0.0, 1.0, 1.0, 2.0));
    assert!(out.iter().all(|p| p.sigma == 1.0));
}

#[test]
fn huge_sigma_leaving_does_not_leave_garbage() {
    let spheres = [
        sphere([0.0; 3], 1.0, 1e300, [1.0; 3]),
        sphere([0.0; 3], 1.0, 1e-3, [0.5; 3]),
    ];
    let chords = [ch(0.0, 1.0, 0, true), ch(0.0, 2.0, 1, true)];
    let mut out = Vec::new();
    Sweep::default().pieces(&chords, &spheres, &mut out);
    assert_eq!(out[1].sigma, 1e-3);
    assert_eq!(out[1].color, [0.5; 3]);
}

#[test]
fn sort_chords_gives_the_order_of_the_library_sort_at_every_size() {
    // Random, nearly sorted and reversed chords, with ties in t_in (broken by index) and
    // signed zeros, on both sides of INSERTION_SORT_MAX.
    let mut rng = crate::lightgrid::tests::lcg(7);
    for n in 0..=2 * INSERTION_SORT_MAX + 3 {
        for shape in 0..4 {
            let mut chords: Vec<Chord> = (0..n)
                .map(|i| {
                    let t = match shape {
                        0 => (rng() * 8.0).floor(),
                        1 => i as f64 + 3.0 * rng(),
                        2 => -(i as f64),
                        // −0 and 0, which compare equal but are ordered by total_cmp.
                        _ => [-0.0, 0.0, -1.0, 1.0][(rng() * 4.0) as usize],
                    };
                    ch(t, t + 1.0, (n - i) as u32, false)
                })
                .collect();
            let mut want = chords.clone();
            want.sort_by(|a, b| a.t_in.total_cmp(&b.t_in).then(a.index.cmp(&b.index)));
            sort_chords(&mut chords);
            assert_eq!(chords, want, "{n} chords, shape {shape}");
        }
    }
}

#[test]
fn clip_between_gives_the_translucent_chords_of_clip_and_cut_between() {
    // Chords on both sides of both ends, one wholly before, one wholly after, one of
    // zero length after clipping, in no order: the same chords, the same order.
    let spheres: Vec<Sphere> = (0..7)
        .map(|i| sphere([0.0; 3], 1.0, 0.5 + i as f64, [0.2; 3]))
        .collect();
    let chords = vec![
        ch(2.5, 4.0, 3, true),
        ch(-1.0, 0.5, 0, true),
        ch(0.2, 0.9, 1, true),
        ch(-3.0, -2.0, 2, true),
        ch(3.5, 6.0, 4, true),
        ch(5.0, 7.0, 5, true),
        ch(0.2, 1.5, 6, true),
    ];
    for (d_min, d_max) in [(0.0, 5.0), (0.0, f64::INFINITY), (0.5, 3.5), (4.0, 4.5)] {
        let (mut a, mut b) = (chords.clone(), chords.clone());
        let mut opaque = Vec::new();
        assert_eq!(clip_and_cut_between(&mut a, &spheres, d_min, d_max, &mut opaque), None);
        clip_between(&mut b, d_min, d_max);
        assert!(opaque.is_empty());
        assert_eq!(a, b, "[{d_min}, {d_max}]");
        assert!(b
            .iter()
            .all(|c| c.t_in >= d_min && c.t_out <= d_max && c.t_in < c.t_out));
    }
}

#[test]
fn clip_between_keeps_the_order_and_chords_of_clip_and_cut_between_at_every_size() {
    // Random chords, some wholly outside, some cut to nothing, ties in t_in, on both sides
    // of INSERTION_SORT_MAX (clip_between sorts as it clips up to it).
    let mut rng = crate::lightgrid::tests::lcg(11);
    let spheres: Vec<Sphere> = (0..80)
        .map(|i| sphere([0.0; 3], 1.0, 0.5 + i as f64, [0.2; 3]))
        .collect();
    for n in 0..=2 * INSERTION_SORT_MAX + 3 {
        for case in 0..4 {
            let chords: Vec<Chord> = (0..n)
                .map(|i| {
                    let t = (rng() * 16.0).floor() * 0.5 - 2.0;
                    let len = if case == 0 { 0.5 } else { 0.25 + 4.0 * rng() };
                    ch(t, t + len, ((i * 37) % 80) as u32, true)
                })
                .collect();
            let (d_min, d_max) = [(0.0, 4.0), (0.0, f64::INFINITY), (1.0, 2.5), (-0.0, 0.5)][case];
            let (mut a, mut b) = (chords.clone(), chords.clone());
            let mut opaque = Vec::new();
            assert_eq!(clip_and_cut_between(&mut a, &spheres, d_min, d_max, &mut opaque), None);
            clip_between(&mut b, d_min, d_max);
            let bits = |v: &[Chord]| {
                v.iter()
                    .map(|c| (c.t_in.to_bits(), c.t_out.to_bits(), c.len.to_bits(), c.index))
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&a), bits(&b), "{n} chords, [{d_min}, {d_max}]");
        }
    }
}
