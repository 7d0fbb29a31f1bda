//! Where a primary ray may stop (MODEL.md §5, docs/MODEL.md §9.7): at the first opaque
//! chord, behind which nothing is visible, or once the optical depth in front is so
//! large that whatever lies behind cannot matter within the pixel's budget.
//!
//! The stop point `L` is a function of the ray's chords alone, never of the order in
//! which the tree hands them over (MODEL.md §8):
//!
//! - `t_o`: the first opaque entry, clipped to the ray's start (`max(t_in, 0)`);
//! - `t_τ`: the least chord end `t_hi = t_out + err` at which the optical depth of the
//!   chords lying wholly in `[0, t_hi]` (each counted by the lower bound
//!   `σ·(ℓ − 2·err)`, chords behind the camera not at all) reaches `τ*`: the real
//!   medium's `T(0, t_τ)` is then at most `e^{−τ*}`;
//! - `L = min(t_o, t_τ)`.
//!
//! Adding chords can only lower `L`, and `L` depends only on chords that start before
//! it. The traversal (`Bvh::ray_ordered`) skips boxes entered beyond the cull limit
//! `L + 3E`, where `E` bounds any chord end point's error that far out
//! ([`end_point_error`]), so every chord whose computed entry is at most the keep limit
//! `L + 2E` is found, whatever the tree; chords beyond the keep limit are dropped
//! (their real entry is past `L + E`, past the real stop point). The result is the same
//! set for every tree, tile and thread: the fixpoint of `L` over all the ray's chords.

use crate::geometry::{Hit, U};

/// A bound on the end-point error `err` of [`crate::geometry::chord_hit`] for any
/// sphere of radius at most `r_max` hit at `|t| ≤ t_abs` by a ray whose origin is
/// uncertain by `lam0` (docs/MODEL.md §9.1): the near-miss/grazing case
/// `√(λ(2r + λ) + 4u r²)` plus the end points' own rounding, with `λ` at its largest.
pub fn end_point_error(t_abs: f64, r_max: f64, lam0: f64) -> f64 {
    let t = t_abs + 4.0 * r_max;
    let lam = lam0 + 8.0 * U * (t + 2.0 * r_max);
    let ddisc = lam * (2.0 * r_max + lam) + 4.0 * U * r_max * r_max;
    // Every term rounded up by far more than its own rounding.
    1.01 * (ddisc.sqrt() + 4.0 * U * (3.0 * t + 3.0 * r_max))
}

/// The running stop point of one primary ray while its chords arrive.
pub struct FrontStop {
    /// `τ*`: the optical depth at which the ray may stop (`∞`: never).
    tau_stop: f64,
    r_max: f64,
    lam0: f64,
    /// The first opaque entry, clipped to 0.
    t_opaque: f64,
    /// `t_τ` as last computed.
    t_tau: f64,
    /// The lower bounds `(t_hi, σ·(ℓ − 2·err))` of translucent chords in front of the
    /// camera that may still count (those with `t_hi ≤ L`), and their sum.
    depth: Vec<(f64, f64)>,
    depth_sum: f64,
    /// `depth_sum` when `t_tau` was last computed.
    depth_done: f64,
}

impl FrontStop {
    pub fn new(tau_stop: f64, r_max: f64, lam0: f64, depth: Vec<(f64, f64)>) -> FrontStop {
        let mut depth = depth;
        depth.clear();
        FrontStop {
            tau_stop,
            r_max,
            lam0,
            t_opaque: f64::INFINITY,
            t_tau: f64::INFINITY,
            depth,
            depth_sum: 0.0,
            depth_done: 0.0,
        }
    }

    /// The scratch vector back, for reuse.
    pub fn into_scratch(self) -> Vec<(f64, f64)> {
        self.depth
    }

    /// `L`.
    #[inline]
    pub fn stop(&self) -> f64 {
        self.t_opaque.min(self.t_tau)
    }

    /// Did the optical depth (not an opaque particle) set the stop point?
    pub fn stopped_by_depth(&self) -> bool {
        self.t_tau < self.t_opaque
    }

    /// Chords whose computed entry is at most this are kept: `L + 2E`.
    #[inline]
    pub fn keep_limit(&self) -> f64 {
        let l = self.stop();
        if l.is_finite() {
            l + 2.0 * end_point_error(l.abs(), self.r_max, self.lam0)
        } else {
            f64::INFINITY
        }
    }

    /// Boxes entered beyond this are skipped: `L + 3E`.
    #[inline]
    pub fn cull_limit(&self) -> f64 {
        let l = self.stop();
        if l.is_finite() {
            l + 3.0 * end_point_error(l.abs(), self.r_max, self.lam0)
        } else {
            f64::INFINITY
        }
    }

    /// A chord of positive length of a sphere with extinction `sigma`.
    #[inline]
    pub fn add(&mut self, h: &Hit, sigma: f64) {
        if sigma == f64::INFINITY {
            self.t_opaque = self.t_opaque.min(h.t_in.max(0.0));
            return;
        }
        if self.tau_stop == f64::INFINITY || h.t_in - h.err < 0.0 {
            return;
        }
        let t_hi = h.t_out + h.err;
        if t_hi > self.stop() {
            // It ends past the stop point: it can never count.
            return;
        }
        // σ·(ℓ − 2 err) rounded down: a lower bound on the real chord's optical depth.
        let od = sigma * (2.0 * h.half - 2.0 * h.err) * (1.0 - 4.0 * U);
        if od > 0.0 {
            self.depth.push((t_hi, od));
            self.depth_sum += od;
        }
    }

    /// Bring `t_τ` up to date after a batch of chords (a leaf of the tree).
    pub fn settle(&mut self) {
        // The sum in arrival order only decides whether to look: with a margin far above
        // its rounding, so the sorted sum below, which decides, is never skipped.
        if self.depth_sum < self.tau_stop * (1.0 - 1e-9) || self.depth_sum == self.depth_done {
            return;
        }
        // The least t_hi at which the chords ending by it reach τ*; ties in t_hi all
        // count at once. Sorted by (t_hi, od) so the sum's order is the chords' own.
        self.depth
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
        let mut sum = 0.0;
        let mut t_tau = f64::INFINITY;
        let mut k = 0;
        while k < self.depth.len() {
            let t = self.depth[k].0;
            while k < self.depth.len() && self.depth[k].0 == t {
                sum += self.depth[k].1;
                k += 1;
            }
            if sum >= self.tau_stop {
                t_tau = t;
                break;
            }
        }
        self.t_tau = self.t_tau.min(t_tau);
        // Chords ending past the stop point never count again.
        let l = self.stop();
        self.depth.retain(|d| d.0 <= l);
        self.depth_sum = self.depth.iter().map(|d| d.1).sum();
        self.depth_done = self.depth_sum;
    }
}

/// `τ*` for a render at normalised tolerance `tol`: the optical depth past which the
/// rest of the ray changes a pixel by at most `share · tol · L_scale`, since it changes
/// it by at most `T · L_scale` (docs/MODEL.md §9.7); `∞` (never stop) for `tol ≤ 0`.
pub fn stop_depth(tol: f64, share: f64) -> f64 {
    let budget = tol * share;
    if budget > 0.0 && budget < 1.0 {
        -libm::log(budget)
    } else if budget >= 1.0 {
        0.0
    } else {
        f64::INFINITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hit(t_in: f64, t_out: f64) -> Hit {
        Hit {
            t_in,
            t_out,
            half: 0.5 * (t_out - t_in),
            err: 1e-14,
        }
    }

    #[test]
    fn opaque_chords_stop_at_their_clipped_entry() {
        let mut f = FrontStop::new(f64::INFINITY, 1.0, 0.0, Vec::new());
        assert_eq!(f.stop(), f64::INFINITY);
        f.add(&hit(5.0, 6.0), f64::INFINITY);
        f.add(&hit(7.0, 8.0), f64::INFINITY);
        assert_eq!(f.stop(), 5.0);
        f.add(&hit(-1.0, 2.0), f64::INFINITY);
        assert_eq!(f.stop(), 0.0);
        assert!(f.keep_limit() > 0.0 && f.keep_limit() < 1e-12);
    }

    #[test]
    fn depth_stop_is_independent_of_arrival_order() {
        let chords: Vec<Hit> = (0..40).map(|k| hit(k as f64, k as f64 + 0.8)).collect();
        let run = |order: &[usize]| {
            let mut f = FrontStop::new(stop_depth(1e-4, 0.01), 1.0, 0.0, Vec::new());
            for &k in order {
                f.add(&chords[k], 1.0);
                f.settle();
            }
            f.stop()
        };
        let fwd: Vec<usize> = (0..40).collect();
        let rev: Vec<usize> = (0..40).rev().collect();
        let mixed: Vec<usize> = (0..40).map(|k| (k * 17) % 40).collect();
        let a = run(&fwd);
        assert!(a.is_finite());
        assert_eq!(a, run(&rev));
        assert_eq!(a, run(&mixed));
        // τ* = ln(1e6) ≈ 13.8 at about 0.8 per chord: the 18th chord's end.
        assert!((a - (17.8 + 1e-14)).abs() < 1e-9, "{a}");
    }
}
