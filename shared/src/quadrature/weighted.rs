//! The weight-driven global quadrature of the lit integral (MODEL.md §6, docs/MODEL.md
//! §9.6): one budget for the whole primary ray, spent where the weight is.
//!
//! The integral is a sum of *items* (one per piece and light), each `∫_{wa}^{wb} f dw`
//! times a scale (`σ_ext/(σ m)`), with `f` within `[lo, hi]` per channel (MODEL.md §5).
//! An item's width `wb − wa = T(0, t_k)·Θ_k` is its weight in the pixel: whatever a rule
//! does on it, the error is at most the width times `hi − lo`. So every interval starts
//! *unevaluated*: its value is the width times the range's midpoint `(lo + hi)/2` per
//! channel, with the proven error `width·range/2` and no evaluation at all. The driver
//! keeps every interval of every item in one priority queue by scaled error and, until
//! the sum of the errors is within the allowance, takes the worst one and
//!
//! 1. an item not yet split: splits it at its break points (the caller's
//!    [`LazyIntegrand::expand`]: candidate lists and tangencies, no evaluation), each
//!    sub-interval unevaluated;
//! 2. an unevaluated interval: applies the `first` Gauss–Kronrod pair (G3/K7: a piece of
//!    moderate weight rarely needs more), or `pair` (the accuracy's) at once where its
//!    proven error is at least [`DIRECT_SHARE`] times the whole allowance (G3/K7 would
//!    rarely do there, and its 7 evaluations would be spent before a bisection anyway),
//!    and keeps whichever of the rule's value (error `KRONROD_SAFETY·|K − G|`, capped by
//!    the proven `width·range`, plus the evaluations' own error bounds) and the midpoint
//!    has the smaller bound;
//! 3. an evaluated interval: bisects it and applies `pair` to both halves.
//!
//! Pieces of low weight thus take no evaluation (a piece whose worst case fits takes
//! none), pieces of moderate weight one pass over the sub-intervals that matter, heavy
//! ones the adaptive refinement; the budget cheap pieces leave is spent on the others.
//! Every decision depends on computed values only (ties: the interval created first),
//! so the result is deterministic (MODEL.md §8). The midpoint keeps MODEL.md §5's bounds
//! (it lies in `[lo, hi]`) and gives `c` exactly where every input is `c`.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::{KronrodPair, Substitution, KRONROD_SAFETY};

/// One term of the sum: `scale · ∫_{wa}^{wb} f_item(w) dw`.
#[derive(Clone, Copy, Debug)]
pub struct Item {
    pub scale: f64,
    pub wa: f64,
    pub wb: f64,
}

/// The integrand, split into items, evaluated lazily.
pub trait LazyIntegrand {
    /// The sub-intervals of `item` between its break points (into `maps`, which is
    /// empty on entry), covering `[wa, wb]` in order.
    fn expand(&mut self, item: usize, maps: &mut Vec<Substitution>);
    /// `f_item(w)` and a bound on that value's own error (largest channel).
    fn eval(&mut self, item: usize, w: f64) -> ([f64; 3], f64);
}

/// The result: the scaled sum of the values, of the quadrature error bounds, of the
/// evaluations' error bounds (each interval's width times the largest bound of a value
/// its rule used), whether any quadrature term is an estimate, and the intervals used.
#[derive(Clone, Copy, Debug, Default)]
pub struct Outcome {
    pub value: [f64; 3],
    pub err: f64,
    pub eval_err: f64,
    pub estimated: bool,
    pub intervals: u32,
}

/// The most intervals one ray may use; past it the bound is what it is (still a bound).
pub const MAX_INTERVALS: usize = 20_000;

/// An unevaluated sub-interval whose proven (midpoint) error is at least this many times
/// the whole allowance gets `pair` at once instead of `first`.
///
/// Only the choice of rule depends on it, never whether a bound holds: every rule's
/// result goes through the same estimate, cap and comparison with the midpoint. The
/// value is measured (docs/PERFORMANCE.md, issue 9): on the 1M one-light target, G3/K7
/// left a fresh sub-interval to be bisected (7 + 30 evaluations) for 4 % of those at
/// 16–32 times the allowance, 39 % at 64–128 times, 66 % at 128–256 and 83 % above,
/// while one G7/K15 pass (15) mostly suffices there. Thresholds of 32, 64 and 128 gave
/// 116, 112 and 120 evaluations per pixel on that target (159 without), and 52.0k,
/// 51.5k and 52.5k secondary rays on a grid of the protein's pixels (56.7k without).
pub const DIRECT_SHARE: f64 = 64.0;

#[derive(Clone, Copy, Debug, PartialEq)]
enum State {
    /// A whole item, not yet split at its break points.
    Whole,
    /// A sub-interval with the midpoint value, no rule applied yet.
    Fresh,
    /// A rule has been applied (the better of it and the midpoint is kept).
    Tried,
    /// Replaced by its parts.
    Dead,
}

#[derive(Clone, Copy, Debug)]
struct Interval {
    item: u32,
    map: u32,
    ua: f64,
    ub: f64,
    value: [f64; 3],
    err: f64,
    eval_err: f64,
    estimated: bool,
    state: State,
}

/// A queue entry: the worst error first, among equals the interval created first.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Key {
    err: f64,
    idx: u32,
}

impl Eq for Key {}

impl Ord for Key {
    fn cmp(&self, other: &Self) -> Ordering {
        self.err.total_cmp(&other.err).then(other.idx.cmp(&self.idx))
    }
}

impl PartialOrd for Key {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Reusable storage for [`weighted`].
#[derive(Default)]
pub struct WeightedScratch {
    intervals: Vec<Interval>,
    maps: Vec<Substitution>,
    new_maps: Vec<Substitution>,
    heap: BinaryHeap<Key>,
}

/// The range's midpoint times the width, and the proven error of that (MODEL.md §5: the
/// exact integral lies in `width·[lo, hi]` per channel).
fn midpoint(width: f64, mid: &[f64; 3], half_range: f64) -> ([f64; 3], f64) {
    (mid.map(|m| width * m), width * half_range)
}

/// `Σ_items scale · ∫ f dw` within `allowed` where the budget reaches (module docs).
/// `lo`/`hi` bound `f` per channel; `range = max_c (hi_c − lo_c)`.
pub fn weighted(
    first: &KronrodPair,
    pair: &KronrodPair,
    items: &[Item],
    allowed: f64,
    lo: [f64; 3],
    hi: [f64; 3],
    range: f64,
    f: &mut impl LazyIntegrand,
    s: &mut WeightedScratch,
) -> Outcome {
    let mid = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])];
    let half_range = 0.5 * range;
    s.intervals.clear();
    s.maps.clear();
    s.heap.clear();
    let mut total = 0.0;
    for (n, it) in items.iter().enumerate() {
        let (value, err) = midpoint(it.wb - it.wa, &mid, half_range);
        let idx = s.intervals.len() as u32;
        s.intervals.push(Interval {
            item: n as u32,
            map: u32::MAX,
            ua: 0.0,
            ub: 1.0,
            value,
            err,
            eval_err: 0.0,
            estimated: false,
            state: State::Whole,
        });
        let key = it.scale * err;
        total += key;
        s.heap.push(Key { err: key, idx });
    }
    let mut live = items.len();
    while total > allowed && live < MAX_INTERVALS {
        let Some(top) = s.heap.pop() else { break };
        if top.err <= 0.0 {
            break;
        }
        let iv = s.intervals[top.idx as usize];
        let scale = items[iv.item as usize].scale;
        match iv.state {
            State::Whole => {
                s.new_maps.clear();
                f.expand(iv.item as usize, &mut s.new_maps);
                s.intervals[top.idx as usize].state = State::Dead;
                total -= top.err;
                live -= 1;
                for m in s.new_maps.drain(..) {
                    if !(m.wb > m.wa) {
                        continue;
                    }
                    let (value, err) = midpoint(m.wb - m.wa, &mid, half_range);
                    let idx = s.intervals.len() as u32;
                    s.intervals.push(Interval {
                        item: iv.item,
                        map: s.maps.len() as u32,
                        ua: 0.0,
                        ub: 1.0,
                        value,
                        err,
                        eval_err: 0.0,
                        estimated: false,
                        state: State::Fresh,
                    });
                    s.maps.push(m);
                    live += 1;
                    total += scale * err;
                    s.heap.push(Key { err: scale * err, idx });
                }
            }
            State::Fresh => {
                let rule = if top.err >= DIRECT_SHARE * allowed { pair } else { first };
                let new = apply_pair(
                    rule,
                    &s.maps[iv.map as usize],
                    &iv,
                    0.0,
                    1.0,
                    &mid,
                    half_range,
                    range,
                    f,
                );
                s.intervals[top.idx as usize] = new;
                total += scale * new.err - top.err;
                s.heap.push(Key {
                    err: scale * new.err,
                    idx: top.idx,
                });
            }
            State::Tried => {
                let (ua, ub) = (iv.ua, iv.ub);
                let half = 0.5 * (ua + ub);
                if !(half > ua && half < ub) {
                    // Cannot be split further: it keeps its bound, out of the queue.
                    continue;
                }
                let map = &s.maps[iv.map as usize];
                let left = apply_pair(pair, map, &iv, ua, half, &mid, half_range, range, f);
                let right = apply_pair(pair, map, &iv, half, ub, &mid, half_range, range, f);
                s.intervals[top.idx as usize].state = State::Dead;
                total -= top.err;
                for new in [left, right] {
                    let idx = s.intervals.len() as u32;
                    s.intervals.push(new);
                    total += scale * new.err;
                    s.heap.push(Key {
                        err: scale * new.err,
                        idx,
                    });
                }
                live += 1;
            }
            State::Dead => {}
        }
    }
    let mut out = Outcome::default();
    for iv in &s.intervals {
        if iv.state == State::Dead {
            continue;
        }
        let scale = items[iv.item as usize].scale;
        for c in 0..3 {
            out.value[c] += scale * iv.value[c];
        }
        out.err += scale * iv.err;
        out.eval_err += scale * iv.eval_err;
        out.estimated |= iv.estimated;
        out.intervals += 1;
    }
    out
}

/// The Kronrod pair on `[ua, ub]` of `map` (docs/MODEL.md §9.6), or the midpoint where
/// its bound is smaller.
fn apply_pair(
    pair: &KronrodPair,
    map: &Substitution,
    parent: &Interval,
    ua: f64,
    ub: f64,
    mid: &[f64; 3],
    half_range: f64,
    range: f64,
    f: &mut impl LazyIntegrand,
) -> Interval {
    let h = ub - ua;
    let mut k = [0.0; 3];
    let mut g = [0.0; 3];
    let mut worst = 0.0f64;
    for i in 0..pair.nodes.len() {
        let (w, dw) = map.map(ua + h * pair.nodes[i]);
        let (v, e) = f.eval(parent.item as usize, w);
        worst = worst.max(e);
        for c in 0..3 {
            k[c] += pair.kronrod[i] * h * dw * v[c];
            g[c] += pair.gauss[i] * h * dw * v[c];
        }
    }
    let width = map.map(ub).0 - map.map(ua).0;
    let est = KRONROD_SAFETY * (0..3).map(|c| (k[c] - g[c]).abs()).fold(0.0, f64::max);
    let proven = width * range;
    let (err, estimated) = if est < proven { (est, true) } else { (proven, false) };
    let eval_err = width * worst;
    let (mv, me) = midpoint(width, mid, half_range);
    let base = Interval {
        ua,
        ub,
        state: State::Tried,
        ..*parent
    };
    if me < err + eval_err {
        Interval {
            value: mv,
            err: me,
            eval_err: 0.0,
            estimated: false,
            ..base
        }
    } else {
        Interval {
            value: k,
            err,
            eval_err,
            estimated,
            ..base
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `f = w^p` on items of different scales; no break points.
    struct Poly {
        items: Vec<Item>,
        p: i32,
        evals: u32,
    }

    impl LazyIntegrand for Poly {
        fn expand(&mut self, item: usize, maps: &mut Vec<Substitution>) {
            let it = self.items[item];
            maps.push(Substitution {
                wa: it.wa,
                wb: it.wb,
                left: false,
                right: false,
            });
        }
        fn eval(&mut self, _item: usize, w: f64) -> ([f64; 3], f64) {
            self.evals += 1;
            let v = w.powi(self.p);
            ([v, v, v], 0.0)
        }
    }

    /// `Σ scale·∫ w^p` over `items` (values in [0, 1]) with `first` on fresh intervals and
    /// G7/K15 after: the outcome and the evaluations it spent.
    fn integrate_poly(first: &KronrodPair, items: &[Item], p: i32, allowed: f64) -> (Outcome, u32) {
        let mut f = Poly {
            items: items.to_vec(),
            p,
            evals: 0,
        };
        let out = weighted(
            first,
            &KronrodPair::gk15(),
            items,
            allowed,
            [0.0; 3],
            [1.0; 3],
            1.0,
            &mut f,
            &mut WeightedScratch::default(),
        );
        (out, f.evals)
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
        for allowed in [1e-2, 1e-4, 1e-8] {
            let (out, evals) = integrate_poly(&KronrodPair::gk15(), &items, 7, allowed);
            let e = (out.value[0] - exact(&items, 7)).abs();
            assert!(e <= out.err, "allowed {allowed}: error {e} > bound {}", out.err);
            assert!(out.err <= allowed, "allowed {allowed}: bound {}", out.err);
            // The 1e-9-wide item's worst case fits every budget here: never evaluated,
            // so at most the other two items' passes and bisections are spent.
            assert!(evals.is_multiple_of(15) && evals > 0);
        }
    }

    #[test]
    fn a_heavy_fresh_interval_gets_the_full_pair_at_once() {
        // One item of width 1, range 1: its midpoint error is 0.5.
        let items = [Item {
            scale: 1.0,
            wa: 0.0,
            wb: 1.0,
        }];
        let run = |allowed: f64| {
            let (out, evals) = integrate_poly(&KronrodPair::gk7(), &items, 3, allowed);
            let e = (out.value[0] - exact(&items, 3)).abs();
            assert!(e <= out.err + 1e-15, "allowed {allowed}: error {e} > bound {}", out.err);
            evals
        };
        // 0.5 is below DIRECT_SHARE times the allowance: G3/K7 (exact for w³) suffices.
        assert_eq!(run(0.4), 7);
        // 0.5 is above it: one G7/K15 pass, no G3/K7 first.
        assert_eq!(run(0.5 / DIRECT_SHARE), 15);
    }

    #[test]
    fn a_loose_budget_costs_nothing_and_keeps_a_constant_exact() {
        let items = [Item {
            scale: 1.0,
            wa: 0.25,
            wb: 0.75,
        }];
        let mut f = Poly {
            items: items.to_vec(),
            p: 0,
            evals: 0,
        };
        let mut s = WeightedScratch::default();
        let c = [0.3, 0.3, 0.3];
        let out = weighted(
            &KronrodPair::gk15(),
            &KronrodPair::gk15(),
            &items,
            1.0,
            c,
            c,
            0.0,
            &mut f,
            &mut s,
        );
        assert_eq!(f.evals, 0);
        assert_eq!(out.value, [0.5 * 0.3; 3]);
        assert_eq!(out.err, 0.0);
        assert!(!out.estimated);
    }
}
