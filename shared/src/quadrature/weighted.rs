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
//! 2. an unevaluated interval: applies G3/K7 (a piece of moderate weight rarely needs
//!    more) and keeps whichever of the rule's value (error `KRONROD_SAFETY·|K − G|`,
//!    capped by the proven `width·range`, plus the evaluations' own error bounds) and the
//!    midpoint has the smaller bound;
//! 3. an evaluated interval below the accuracy's top rung of the [`Ladder`] (P31, or K7
//!    at `preview`): climbs one rung on the same interval, K7 to P15 to P31, reusing every
//!    value computed there (8 and 16 evaluations), judged the same way against the rung
//!    below (`KRONROD_SAFETY·|P15 − K7|`, `KRONROD_SAFETY·|P31 − P15|`);
//! 4. an evaluated interval at the top rung: bisects it, and both halves start again
//!    with G3/K7.
//!
//! A sub-interval whose both ends are smoothed (its integrand vanishes there; the lit
//! integral smooths every end where the list holds no opaque sphere) and whose integrand
//! is continuous ([`LazyIntegrand::continuous`]) climbs the Lobatto ladder
//! ([`Ladder::free_ends`]) in steps 2 to 4 instead: S3/L4 (3 evaluations), then KL7 (2
//! more), KL13 (6 more) and KL25 (12 more; KL7 is the top at `preview`), then bisection
//! into halves that take G3/K7 (docs/MODEL.md §9.8). One whose midpoint bound is above
//! [`HEAVY_SHARE`] times the allowance starts at KL7 (5 evaluations).
//!
//! Pieces of low weight thus take no evaluation (a piece whose worst case fits takes
//! none), pieces of moderate weight one pass over the sub-intervals that matter, heavy
//! ones the higher rungs and, rarely, bisection; the budget cheap pieces leave is spent on
//! the others. (Before the ladder, a G3/K7 pass that did not suffice was followed by a
//! bisection with G7/K15 on both halves, 30 evaluations where P15 costs 8; heavy fresh
//! intervals got G7/K15 at once, which K7 followed by P15 matches at 15: docs/MODEL.md
//! §9.8, docs/PERFORMANCE-14-LIT.md.)
//! Every decision depends on computed values only (ties: the interval created first),
//! so the result is deterministic (MODEL.md §8). The midpoint keeps MODEL.md §5's bounds
//! (it lies in `[lo, hi]`) and gives `c` exactly where every input is `c`.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::nested::{Ladder, K7, KL25, KL7};
use super::{Substitution, KRONROD_SAFETY};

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
    /// Whether `f_item` is continuous on each sub-interval of `item` (kinks allowed). Only
    /// then does a sub-interval whose ends are both smoothed take the Lobatto rules: their
    /// outermost nodes keep further from the ends than P15's and P31's, and a jump close to
    /// an end would fall between the nodes of both rules of an estimate.
    fn continuous(&self, _item: usize) -> bool {
        true
    }
    /// `out[n] = self.eval(item, ws[n])` for every `n`, the same values however the
    /// integrand shares work between them (the nodes of one rule application).
    fn eval_batch(&mut self, item: usize, ws: &[f64], out: &mut [([f64; 3], f64)]) {
        for (o, &w) in out.iter_mut().zip(ws) {
            *o = self.eval(item, w);
        }
    }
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
    /// The rung of the [`Ladder`] applied (0: none yet).
    level: u8,
    /// Where the values of that level's nodes start in [`WeightedScratch`]'s `values`.
    vals: u32,
    /// The largest error bound among those values.
    worst: f64,
    /// On the Lobatto ladder ([`Ladder::free_ends`]): a whole sub-interval whose both ends
    /// are smoothed, where the integrand vanishes, and whose integrand is continuous.
    /// Otherwise on the Gauss one.
    free: bool,
}

impl Interval {
    /// A whole item or an unevaluated sub-interval (all of map `map`'s `u ∈ [0, 1]`)
    /// at its midpoint value.
    fn midpoint(item: u32, map: u32, value: [f64; 3], err: f64, state: State) -> Interval {
        Interval {
            item,
            map,
            ua: 0.0,
            ub: 1.0,
            value,
            err,
            eval_err: 0.0,
            estimated: false,
            state,
            level: 0,
            vals: 0,
            worst: 0.0,
            free: false,
        }
    }
}

/// The integrand at one node: the substitution's derivative and the value.
#[derive(Clone, Copy, Debug)]
struct NodeValue {
    dw: f64,
    v: [f64; 3],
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

/// A fresh sub-interval on the Lobatto ladder whose midpoint bound (scaled) is above this
/// many times the ray's whole allowance starts at KL7 instead of L4: so heavy a piece is
/// hardly ever settled by L4, and KL7 in one batch costs less than L4 and then the climb
/// (the same 5 evaluations in two batches). Measured (docs/PERFORMANCE-14-ENDS.md): 1, 3,
/// 10, 30, 100 and never; 10 took the fewest instructions on the protein and the 100k
/// cloud alike.
const HEAVY_SHARE: f64 = 10.0;

/// The node values kept for climbing are compacted once there are more than this many
/// (2 MiB): a climb leaves the values of the rung below behind, and only intervals that
/// may still climb need theirs. Without it a ray near [`MAX_INTERVALS`] would keep some
/// 64 bytes per evaluation, tens of MiB per thread.
const VALUES_COMPACT_AT: usize = 1 << 16;

/// Reusable storage for [`weighted`].
#[derive(Default)]
pub struct WeightedScratch {
    intervals: Vec<Interval>,
    maps: Vec<Substitution>,
    new_maps: Vec<Substitution>,
    heap: BinaryHeap<Key>,
    values: Vec<NodeValue>,
    spare: Vec<NodeValue>,
    /// One rule application's new nodes and their values ([`Rungs::climb`]).
    nodes: NewNodes,
    /// [`VALUES_COMPACT_AT`] unless a test sets it.
    compact_at: Option<usize>,
}

impl WeightedScratch {
    /// Keep only the values of the intervals that may still climb (below their ladder's top
    /// rung), in their order; the values themselves are moved, not recomputed, so nothing
    /// changes.
    fn compact(&mut self, rungs: &Rungs<'_>) {
        self.spare.clear();
        for iv in &mut self.intervals {
            let level = iv.level as usize;
            let (ladder, top) = rungs.ladder(iv.free);
            if iv.state == State::Tried && level >= K7 && level < top {
                let n = ladder.levels[level].nodes.len();
                let from = iv.vals as usize;
                iv.vals = self.spare.len() as u32;
                self.spare.extend_from_slice(&self.values[from..from + n]);
            }
        }
        std::mem::swap(&mut self.values, &mut self.spare);
        self.spare.clear();
    }
}

/// The new nodes of one rule application: their `w`, their place in the rung's nodes, and
/// the integrand's values there (kept between applications, so that each one fills only
/// as many as it has).
#[derive(Default)]
struct NewNodes {
    ws: Vec<f64>,
    slots: Vec<usize>,
    got: Vec<([f64; 3], f64)>,
}

/// The range's midpoint times the width, and the proven error of that (MODEL.md §5: the
/// exact integral lies in `width·[lo, hi]` per channel).
fn midpoint(width: f64, mid: &[f64; 3], half_range: f64) -> ([f64; 3], f64) {
    (mid.map(|m| width * m), width * half_range)
}

/// `Σ_items scale · ∫ f dw` within `allowed` where the budget reaches (module docs).
/// `lo`/`hi` bound `f` per channel; `range = max_c (hi_c − lo_c)`. `top_rung` is the
/// highest rung of `ladder` an interval climbs before it is bisected (at least K7); on the
/// Lobatto ladder ([`Ladder::free_ends`]) that is KL25, or KL7 where `top_rung` is K7.
#[allow(clippy::too_many_arguments)]
pub fn weighted(
    ladder: &Ladder,
    top_rung: usize,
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
    s.values.clear();
    let top_rung = top_rung.clamp(K7, ladder.top());
    let rungs = Rungs {
        ladder,
        top: top_rung,
        free: Ladder::free_ends(),
        free_top: if top_rung > K7 { KL25 } else { KL7 },
        mid,
        half_range,
        range,
    };
    let mut total = 0.0;
    for (n, it) in items.iter().enumerate() {
        let (value, err) = midpoint(it.wb - it.wa, &mid, half_range);
        let idx = s.intervals.len() as u32;
        s.intervals
            .push(Interval::midpoint(n as u32, u32::MAX, value, err, State::Whole));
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
        // Every interval starts with G3/K7, or between two smoothed ends of a continuous
        // integrand with S3/L4 (rung K7 of either ladder; KL7 where it is heavy); one that
        // did not settle climbs on at the cost of the added nodes alone (K7 then P15 is the
        // 15 evaluations of G7/K15), up to the top rung of its ladder.
        let climb_to = match iv.state {
            State::Fresh => Some((K7, false)),
            State::Tried if (iv.level as usize) < rungs.ladder(iv.free).1 => Some((iv.level as usize + 1, true)),
            _ => None,
        };
        match (iv.state, climb_to) {
            (_, Some((rung, reuse))) => {
                let map = &s.maps[iv.map as usize];
                // A whole sub-interval chooses its ladder once, by its ends, and on the
                // Lobatto one its first rung by its weight.
                let (iv, rung) = match iv.state {
                    State::Fresh => {
                        let free = map.left && map.right && f.continuous(iv.item as usize);
                        let heavy = free && top.err > HEAVY_SHARE * allowed;
                        (Interval { free, ..iv }, if heavy { KL7 } else { rung })
                    }
                    _ => (iv, rung),
                };
                let new = rungs.climb(rung, map, &iv, (iv.ua, iv.ub), reuse, f, &mut s.values, &mut s.nodes);
                s.intervals[top.idx as usize] = new;
                total += scale * new.err - top.err;
                s.heap.push(Key {
                    err: scale * new.err,
                    idx: top.idx,
                });
            }
            (State::Whole, None) => {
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
                    let map = s.maps.len() as u32;
                    s.intervals
                        .push(Interval::midpoint(iv.item, map, value, err, State::Fresh));
                    s.maps.push(m);
                    live += 1;
                    total += scale * err;
                    s.heap.push(Key { err: scale * err, idx });
                }
            }
            (State::Tried, None) => {
                let (ua, ub) = (iv.ua, iv.ub);
                let half = 0.5 * (ua + ub);
                if !(half > ua && half < ub) {
                    // Cannot be split further: it keeps its bound, out of the queue.
                    continue;
                }
                let map = &s.maps[iv.map as usize];
                // The halves start the Gauss ladder again: the middle is no smoothed end,
                // the integrand does not vanish there.
                let iv = Interval { free: false, ..iv };
                let left = rungs.climb(K7, map, &iv, (ua, half), false, f, &mut s.values, &mut s.nodes);
                let right = rungs.climb(K7, map, &iv, (half, ub), false, f, &mut s.values, &mut s.nodes);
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
            (State::Fresh | State::Dead, None) => {}
        }
        if s.values.len() > s.compact_at.unwrap_or(VALUES_COMPACT_AT) {
            s.compact(&rungs);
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

/// What every rule application on one ray shares: the two ladders with their top rungs,
/// and the inputs' range.
struct Rungs<'a> {
    ladder: &'a Ladder,
    top: usize,
    /// [`Ladder::free_ends`], for intervals whose integrand vanishes at both ends.
    free: &'a Ladder,
    free_top: usize,
    mid: [f64; 3],
    half_range: f64,
    range: f64,
}

impl Rungs<'_> {
    /// The ladder of an interval (`free`: the Lobatto one) and its top rung.
    fn ladder(&self, free: bool) -> (&Ladder, usize) {
        if free {
            (self.free, self.free_top)
        } else {
            (self.ladder, self.top)
        }
    }

    /// Rung `l` of the ladder on `[ua, ub]` of `map` (docs/MODEL.md §9.6): with `reuse`,
    /// `parent` holds rung `l − 1` on the same interval and only the added nodes are
    /// evaluated. The estimate is `KRONROD_SAFETY · |R_l − R_{l−1}|`, both from these
    /// values; the midpoint is kept where its bound is smaller. The values stay in
    /// `values` for the next rung.
    #[allow(clippy::too_many_arguments)]
    fn climb(
        &self,
        l: usize,
        map: &Substitution,
        parent: &Interval,
        (ua, ub): (f64, f64),
        reuse: bool,
        f: &mut impl LazyIntegrand,
        values: &mut Vec<NodeValue>,
        nodes: &mut NewNodes,
    ) -> Interval {
        let ladder = self.ladder(parent.free).0;
        let (lv, down) = (&ladder.levels[l], &ladder.levels[l - 1]);
        let h = ub - ua;
        let at = values.len();
        let unset = NodeValue {
            dw: f64::NAN,
            v: [f64::NAN; 3],
        };
        values.resize(at + lv.nodes.len(), unset);
        let mut known = [false; 32];
        let mut worst = 0.0f64;
        if reuse {
            debug_assert_eq!(parent.level as usize, l - 1);
            for (j, &i) in lv.below.iter().enumerate() {
                values[at + i] = values[parent.vals as usize + j];
                known[i] = true;
            }
            worst = parent.worst;
        }
        // The new nodes, evaluated together (one rule application's secondary rays
        // share their light and candidates: `LazyIntegrand::eval_batch`).
        let NewNodes { ws, slots, got } = nodes;
        ws.clear();
        slots.clear();
        for (i, &u) in lv.nodes.iter().enumerate() {
            if !known[i] {
                let (w, dw) = map.map(ua + h * u);
                values[at + i].dw = dw;
                ws.push(w);
                slots.push(i);
            }
        }
        got.clear();
        got.resize(ws.len(), ([0.0; 3], 0.0));
        f.eval_batch(parent.item as usize, ws, got);
        for (&i, &(v, e)) in slots.iter().zip(got.iter()) {
            worst = worst.max(e);
            values[at + i].v = v;
        }
        let block = &values[at..];
        let mut k = [0.0; 3];
        for (n, &wt) in block.iter().zip(&lv.weights) {
            for c in 0..3 {
                k[c] += wt * h * n.dw * n.v[c];
            }
        }
        let mut g = [0.0; 3];
        for (&i, &wt) in lv.below.iter().zip(&down.weights) {
            let n = block[i];
            for c in 0..3 {
                g[c] += wt * h * n.dw * n.v[c];
            }
        }
        let base = Interval {
            ua,
            ub,
            state: State::Tried,
            level: l as u8,
            vals: at as u32,
            worst,
            ..*parent
        };
        self.judge(base, map, k, g)
    }

    /// The interval `base` with the rule's value `k`, judged against the embedded lower
    /// rule's `g`: the estimate `KRONROD_SAFETY · |k − g|` capped by the proven
    /// `width · range`, plus the values' own error (`width · base.worst`); or the
    /// midpoint where its proven bound is smaller (module docs).
    fn judge(&self, base: Interval, map: &Substitution, k: [f64; 3], g: [f64; 3]) -> Interval {
        let width = map.map(base.ub).0 - map.map(base.ua).0;
        let est = KRONROD_SAFETY * (0..3).map(|c| (k[c] - g[c]).abs()).fold(0.0, f64::max);
        let proven = width * self.range;
        let (err, estimated) = if est < proven { (est, true) } else { (proven, false) };
        let eval_err = width * base.worst;
        let (mv, me) = midpoint(width, &self.mid, self.half_range);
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
}

#[cfg(test)]
mod tests;
