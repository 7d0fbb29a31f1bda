//! Tests of the weight-driven quadrature and its ladder of rules.

use super::*;
use crate::quadrature::nested::{KL13, KL25, KL7, P15, P31};

/// `f = w^p` on items of different scales; no break points, but with `smooth` each item
/// is one sub-interval between two smoothed ones (`Substitution` `left` and `right`).
/// `jumps`: it says it is not continuous (`LazyIntegrand::continuous`). `batches`: the
/// size of every batch of nodes evaluated, in order.
#[derive(Default)]
struct Poly {
    items: Vec<Item>,
    p: i32,
    evals: u32,
    smooth: bool,
    jumps: bool,
    batches: Vec<usize>,
}

impl LazyIntegrand for Poly {
    fn expand(&mut self, item: usize, maps: &mut Vec<Substitution>) {
        let it = self.items[item];
        maps.push(Substitution {
            wa: it.wa,
            wb: it.wb,
            left: self.smooth,
            right: self.smooth,
        });
    }
    fn continuous(&self, _item: usize) -> bool {
        !self.jumps
    }
    fn eval(&mut self, _item: usize, w: f64) -> ([f64; 3], f64) {
        self.evals += 1;
        let v = w.powi(self.p);
        ([v, v, v], 0.0)
    }
    fn eval_batch(&mut self, item: usize, ws: &[f64], out: &mut [([f64; 3], f64)]) {
        self.batches.push(ws.len());
        for (o, &w) in out.iter_mut().zip(ws) {
            *o = self.eval(item, w);
        }
    }
}

/// `Σ scale·∫ w^p` over `items` (values in [0, 1]), climbing up to `top_rung`: the
/// outcome and the evaluations it spent.
fn integrate_poly(top_rung: usize, items: &[Item], p: i32, allowed: f64) -> (Outcome, u32) {
    integrate(top_rung, items, p, allowed, (false, false))
}

/// [`integrate_poly`], with `smooth` items (on the Lobatto ladder unless `jumps`).
fn integrate(top_rung: usize, items: &[Item], p: i32, allowed: f64, kind: (bool, bool)) -> (Outcome, u32) {
    let (out, f) = integrate_batches(top_rung, items, p, allowed, kind);
    (out, f.evals)
}

/// [`integrate`], with the integrand's record of its batches.
fn integrate_batches(
    top_rung: usize,
    items: &[Item],
    p: i32,
    allowed: f64,
    (smooth, jumps): (bool, bool),
) -> (Outcome, Poly) {
    let mut f = Poly {
        items: items.to_vec(),
        p,
        smooth,
        jumps,
        ..Poly::default()
    };
    let out = weighted(
        Ladder::shared(),
        top_rung,
        items,
        allowed,
        [0.0; 3],
        [1.0; 3],
        1.0,
        &mut f,
        &mut WeightedScratch::default(),
    );
    (out, f)
}

/// One item of scale 1 over `[wa, wb]`, and `w^p` over it.
fn single(wa: f64, wb: f64, p: i32) -> (Vec<Item>, Poly) {
    let items = vec![Item { scale: 1.0, wa, wb }];
    let f = Poly {
        items: items.clone(),
        p,
        ..Poly::default()
    };
    (items, f)
}

fn exact(items: &[Item], p: i32) -> f64 {
    let q = (p + 1) as f64;
    items
        .iter()
        .map(|it| it.scale * (it.wb.powf(q) - it.wa.powf(q)) / q)
        .sum()
}

#[test]
fn light_items_take_no_evaluation_and_bounds_hold() {
    let items = vec![
        Item {
            scale: 1.0,
            wa: 0.0,
            wb: 0.5,
        },
        Item {
            scale: 1.0,
            wa: 0.5,
            wb: 0.5 + 1e-9,
        },
        Item {
            scale: 0.5,
            wa: 0.6,
            wb: 0.9,
        },
    ];
    for top in [K7, P31] {
        for allowed in [1e-2, 1e-4, 1e-8] {
            let (out, evals) = integrate_poly(top, &items, 7, allowed);
            let e = (out.value[0] - exact(&items, 7)).abs();
            assert!(e <= out.err, "allowed {allowed}: error {e} > bound {}", out.err);
            assert!(out.err <= allowed, "allowed {allowed}: bound {}", out.err);
            // The 1e-9-wide item's worst case fits every budget here: never evaluated.
            // Climbing to P31, each of the other two stops at P15 at the latest (exact
            // for w^7, so |P15 − K7| is K7's rounding); stopping at K7, each interval
            // costs a G3/K7 pass.
            assert!(evals > 0, "allowed {allowed}");
            if top == P31 {
                assert!(evals <= 2 * 15, "allowed {allowed}: {evals} evaluations");
            } else {
                assert!(evals.is_multiple_of(7), "allowed {allowed}: {evals} evaluations");
            }
        }
    }
}

#[test]
fn an_interval_climbs_the_rungs_on_its_own_nodes_before_it_is_bisected() {
    // One item of width 1, range 1: its midpoint error is 0.5.
    let items = [Item {
        scale: 1.0,
        wa: 0.0,
        wb: 1.0,
    }];
    // `kind`: (smooth, jumps) as `integrate` takes them.
    let climb = |p: i32, allowed: f64, kind: (bool, bool)| {
        let (out, evals) = integrate(P31, &items, p, allowed, kind);
        let e = (out.value[0] - exact(&items, p)).abs();
        assert!(e <= out.err + 1e-15, "{kind:?} w^{p}: error {e} > bound {}", out.err);
        assert!(out.err <= allowed, "{kind:?} w^{p}: bound {} above {allowed}", out.err);
        evals
    };
    let run = |p: i32, allowed: f64| climb(p, allowed, (false, false));
    // w^5: G3 is exact, so |K7 − G3| vanishes and K7's 7 evaluations suffice.
    assert_eq!(run(5, 1e-12), 7);
    // w^11: K7 is exact but G3 is not; P15 then agrees with K7 (8 more, 15 in all:
    // the cost of one G7/K15 pass).
    assert_eq!(run(11, 1e-12), 15);
    // w^23: P15 is exact, K7 is not: P31 (16 more) confirms P15; no bisection.
    assert_eq!(run(23, 1e-12), 31);
    // w^60 to 1e-13: past P31 the interval is bisected and the halves start again.
    assert!(run(60, 1e-13) > 31);
    // Between two smoothed ends the Lobatto ladder: `w(u) = 3u² − 2u³` makes w^p times
    // `w'(u)` a polynomial of degree 3p + 2 in u. With so small a budget the interval is
    // heavy (its midpoint bound 0.5 is above HEAVY_SHARE times it) and starts at KL7.
    // w: L4 is exact, KL7's 5 evaluations suffice. w²: KL7 is exact, L4 is not; KL13
    // (6 more) confirms it. w^5: KL13 is exact, KL25 (12 more) confirms it. w^20 to
    // 1e-13: past KL25 the interval is bisected, and the halves take G3/K7 (their middle
    // end is not smoothed).
    let smooth = |p: i32, allowed: f64| climb(p, allowed, (true, false));
    let batches = |p: i32, allowed: f64| integrate_batches(P31, &items, p, allowed, (true, false)).1.batches;
    assert_eq!(batches(1, 1e-12), [5]);
    assert_eq!(smooth(1, 1e-12), 5);
    assert_eq!(smooth(2, 1e-12), 11);
    assert_eq!(smooth(5, 1e-12), 23);
    // With a budget of a tenth the interval is light and starts with S3/L4 (3
    // evaluations). 1 (w' of degree 2 in u): S3 is exact, L4 agrees. w²: S3 is off by a
    // twelfth, so L4 climbs to KL7 on the 2 nodes it lacks, and as above KL13 (6 more)
    // confirms KL7: the 11 evaluations of the heavy start, in three batches.
    assert_eq!(batches(0, 0.1), [3]);
    assert_eq!(batches(2, 0.1), [3, 2, 6]);
    // An integrand that may jump keeps the Gauss ladder between smoothed ends: w (degree 5
    // in u) takes G3/K7's 7 evaluations, where the Lobatto rules took 5.
    assert_eq!(climb(1, 1e-12, (true, true)), 7);
    let (out, past) = integrate(P31, &items, 20, 1e-13, (true, false));
    assert!(out.err <= 1e-13 && (out.value[0] - exact(&items, 20)).abs() <= out.err + 1e-15);
    assert!(
        past > 23 && out.intervals > 1,
        "{past} evaluations, {} intervals",
        out.intervals
    );
    // At `preview` the Lobatto ladder stops at KL7 too: w² is bisected.
    let (out, evals) = integrate(K7, &items, 2, 1e-12, (true, false));
    assert!(out.err <= 1e-12);
    assert!(evals > 5 && (evals - 5) % 7 == 0, "{evals} evaluations");
    // Stopping at K7 (`preview`), w^11 is bisected instead: two G3/K7 halves.
    let (out, evals) = integrate_poly(K7, &items, 11, 1e-12);
    assert!(out.err <= 1e-12);
    assert_eq!(evals % 7, 0);
    assert!(evals > 7);
}

#[test]
fn compacting_the_kept_values_changes_nothing() {
    // Items that climb and bisect, on either ladder first: the outcome with the values
    // compacted after every step is the outcome without, bit for bit.
    let items: Vec<Item> = (0..2)
        .map(|n| Item {
            scale: 1.0 + n as f64,
            wa: 0.0,
            wb: 1.0,
        })
        .collect();
    let run = |compact_at: Option<usize>, smooth: bool| {
        let mut f = Poly {
            items: items.clone(),
            p: 60,
            smooth,
            ..Poly::default()
        };
        let mut s = WeightedScratch {
            compact_at,
            ..WeightedScratch::default()
        };
        let out = weighted(
            Ladder::shared(),
            P31,
            &items,
            1e-13,
            [0.0; 3],
            [1.0; 3],
            1.0,
            &mut f,
            &mut s,
        );
        (out.value, out.err, out.eval_err, out.intervals, f.evals, s.values.len())
    };
    for smooth in [false, true] {
        let (plain, always) = (run(None, smooth), run(Some(0), smooth));
        assert_eq!(plain.0, always.0);
        assert_eq!(
            (plain.1, plain.2, plain.3, plain.4),
            (always.1, always.2, always.3, always.4)
        );
        assert!(plain.4 > 2 * 31, "the items climbed: {} evaluations", plain.4);
        assert!(plain.3 > 2, "and were bisected: {} intervals", plain.3);
        // Compacted, only intervals below their top rung keep values: at most a P15
        // block each.
        assert!(always.5 <= 15 * plain.3 as usize && always.5 < plain.5);
    }
}

#[test]
fn climbing_gives_the_bits_of_the_rung_applied_at_once() {
    // The values reused from the rungs below are the values the rung itself would
    // compute: the same nodes, the same sums.
    let (_, mut f) = single(0.1, 0.7, 9);
    let ladder = Ladder::shared();
    let map = Substitution {
        wa: 0.1,
        wb: 0.7,
        left: true,
        right: false,
    };
    let rungs = Rungs {
        ladder,
        top: P31,
        free: Ladder::free_ends(),
        free_top: KL25,
        mid: [0.5; 3],
        half_range: 0.5,
        range: 1.0,
    };
    let (mut values, mut nodes) = (Vec::new(), NewNodes::default());
    let span = (0.25, 0.75);
    // Both ladders: the Gauss one, and the Lobatto one of an interval between smoothed ends.
    for (free, rungs_above) in [(false, &[P15, P31][..]), (true, &[KL7, KL13, KL25][..])] {
        let fresh = Interval {
            free,
            ..Interval::midpoint(0, 0, [0.0; 3], 1.0, State::Fresh)
        };
        let map = Substitution { right: free, ..map };
        let mut iv = rungs.climb(K7, &map, &fresh, span, false, &mut f, &mut values, &mut nodes);
        for &rung in rungs_above {
            let up = rungs.climb(rung, &map, &iv, span, true, &mut f, &mut values, &mut nodes);
            let direct = rungs.climb(rung, &map, &fresh, span, false, &mut f, &mut values, &mut nodes);
            assert_eq!((up.value, up.err, up.level), (direct.value, direct.err, direct.level));
            assert!(up.free == free && up.level as usize == rung);
            iv = up;
        }
    }
}

#[test]
fn a_loose_budget_costs_nothing_and_keeps_a_constant_exact() {
    let (items, mut f) = single(0.25, 0.75, 0);
    let mut s = WeightedScratch::default();
    let c = [0.3, 0.3, 0.3];
    let out = weighted(Ladder::shared(), P31, &items, 1.0, c, c, 0.0, &mut f, &mut s);
    assert_eq!(f.evals, 0);
    assert_eq!(out.value, [0.5 * 0.3; 3]);
    assert_eq!(out.err, 0.0);
    assert!(!out.estimated);
}
