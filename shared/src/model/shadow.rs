//! The sweep of a secondary ray (MODEL.md §1, §2; docs/MODEL.md §9.2, §9.8): the simple
//! model `L(x, l, D; E)` over the pieces of a secondary ray's chords, each piece's `σ_k`
//! and `ε_k = Σ σ_i C_i` summed afresh from the chords that cover it, and the stop where
//! the transmittance has fallen to the caller's threshold.
//!
//! A secondary ray needs only `σ_k` and `ε_k / σ_k` per piece (no front-k split), and it
//! crosses few chords at once (about nine on a protein at van der Waals radii, two or three
//! per piece), so a fresh sum per piece costs no more than running sums and their error
//! bookkeeping, and its rounding is that of one short sum of non-negative terms:
//!
//! `σ̃_k = σ_k (1 + θ)`, `|θ| ≤ γ_{k−1}`, `ε̃_k` within `γ_k`, the colour `ε̃_k / σ̃_k`
//! within `γ_{k−1} + γ_k + u`, all below `rel_err = 2(k + 2)u` for `k` members
//! (`γ_n = nu/(1 − nu)`, Higham, *Accuracy and Stability of Numerical Algorithms*, §3.1).
//! Because every piece is summed from its members in the order of the chords
//! (`(t_in, index)`), the result does not depend on the order of events at a shared
//! end point.

use super::medium::{Chord, Radiance};
use super::opacity::opacity;
use crate::geometry::{Sphere, U};

/// Reusable scratch space of [`SecondarySweep::run`].
#[derive(Default)]
pub struct SecondarySweep {
    /// The chords covering the current point, in the chords' order.
    active: Vec<Member>,
}

/// A chord covering the current point of the sweep, with what its pieces sum: `σ_i` and
/// `σ_i C_i` (the products once per chord, the same bits as per piece).
#[derive(Clone, Copy)]
struct Member {
    t_out: f64,
    /// `[σ_i, σ_i C_i,r, σ_i C_i,g, σ_i C_i,b]`.
    w: [f64; 4],
    /// Its position in `chords`.
    pos: u32,
}

/// How a [`SecondarySweep::run`] ended.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SweepEnd {
    /// The transmittance fell to the threshold: the pieces after the last one added
    /// were left out.
    pub stopped: bool,
    /// `Σ_k (rel_err_k + 2u)·σ_k Δ_k` over the pieces added: how far the sums' and the
    /// lengths' rounding may have moved the optical depth (docs/MODEL.md §9.8).
    pub depth_err: f64,
    /// Where the last piece added ends (meaningful where `stopped`).
    pub at: f64,
}

/// The relative error bound of a piece summed afresh from `k ≥ 2` members (module docs).
#[inline]
pub fn fresh_rel_err(k: usize) -> f64 {
    2.0 * (k as f64 + 2.0) * U
}

/// The weight on `range` of what a stopped secondary ray left out (docs/MODEL.md §9.8).
///
/// The rest of the ray weighs `T(x, s*)` of the real ray at the stop `s*`, and its value
/// and the background that replaces it both lie within the inputs, so the change is at
/// most `T(x, s*)·range`. The computed `T̃ = acc.t` is off by at most `(7n + 8)u`
/// absolutely from the arithmetic (`n` pieces, docs/MODEL.md §9.3), and by the factor
/// `e^{δτ} ≤ 1 + 2δτ` (for `δτ ≤ 1`) from an optical depth off by `δτ`: the chords'
/// errors (§9.2) plus the sums' and lengths' rounding ([`SweepEnd::depth_err`]), which
/// the caller adds up as `d_tau`. Where `δτ > 1`, the whole range (weight 1).
pub fn stop_weight(acc: &Radiance, d_tau: f64) -> f64 {
    if d_tau > 1.0 {
        return 1.0;
    }
    let t = acc.t + (7.0 * acc.n as f64 + 8.0) * U;
    (t * (1.0 + 2.0 * d_tau) * (1.0 + 4.0 * U)).min(1.0)
}

impl SecondarySweep {
    /// Add the pieces of `chords` to `acc` in order, front to back (MODEL.md §2:
    /// `L += T(0, t_k)·(ε_k/σ_k)·Θ_k`, `T ← T·(1 − Θ_k)`, `Θ_k = 1 − e^{−σ_k Δ_k}` by [`opacity`]),
    /// and stop after the first piece that leaves `acc.t < stop` (`stop = 0`: never).
    ///
    /// `chords` as [`super::clip_and_cut_between`] leaves them: sorted by `(t_in, index)`,
    /// each of positive length, none opaque. A piece of one particle has its `σ` and
    /// colour exactly, and the chord's own `len` (its half-length from the discriminant,
    /// docs/MODEL.md §9.1) where the piece is the whole chord; a piece of `k ≥ 2`
    /// particles carries `rel_err = 2(k + 2)u` on `σ_k` and the colour, which adds
    /// `T_k·min(1, rel_err·σ_k Δ_k)` to `acc.g` and `T_k·Θ_k·2 rel_err` to `acc.c`
    /// (docs/MODEL.md §9.2).
    pub fn run(&mut self, chords: &[Chord], spheres: &[Sphere], stop: f64, acc: &mut Radiance) -> SweepEnd {
        let mut end = SweepEnd::default();
        // Chords that do not overlap are their own pieces: each one particle's σ and
        // colour and the chord's own length.
        if chords.windows(2).all(|w| w[1].t_in >= w[0].t_out) {
            for c in chords {
                let sp = &spheres[c.index as usize];
                if sp.sigma > 0.0 {
                    let od = sp.sigma * c.len;
                    acc.add(od, sp.color);
                    end.depth_err += 2.0 * U * od;
                    if acc.t < stop {
                        end.stopped = true;
                        end.at = c.t_out;
                        return end;
                    }
                }
            }
            return end;
        }
        // The next event is the nearer of the next entry and the nearest exit among the
        // few chords that cover the current point (two or three on a protein), so the
        // exits need no sort of their own: the chords' sort by entry is the only one.
        let active = &mut self.active;
        active.clear();
        let mut next = 0;
        let mut t_cur = chords[0].t_in;
        loop {
            // Leave the chords that end here, enter those that start here (every chord
            // that starts here ends later: each has positive length), in one pass that
            // also finds the nearest exit and sums σ_k and ε_k afresh from the members in
            // the chords' order (those that stay, then those that enter).
            let mut exit = f64::INFINITY;
            let mut sum = [0.0; 4];
            let mut stays = |m: &Member| {
                exit = exit.min(m.t_out);
                for (s, w) in sum.iter_mut().zip(m.w) {
                    *s += w;
                }
            };
            // The members before the first that leaves stay where they are; after it,
            // those that stay move up.
            let mut kept = 0;
            while kept < active.len() && active[kept].t_out > t_cur {
                stays(&active[kept]);
                kept += 1;
            }
            for i in kept + 1..active.len() {
                let m = active[i];
                if m.t_out > t_cur {
                    active[kept] = m;
                    kept += 1;
                    stays(&m);
                }
            }
            active.truncate(kept);
            while let Some(c) = chords.get(next) {
                if c.t_in > t_cur {
                    break;
                }
                let sp = &spheres[c.index as usize];
                let m = Member {
                    t_out: c.t_out,
                    w: [
                        sp.sigma,
                        sp.sigma * sp.color[0],
                        sp.sigma * sp.color[1],
                        sp.sigma * sp.color[2],
                    ],
                    pos: next as u32,
                };
                active.push(m);
                exit = exit.min(m.t_out);
                for (s, w) in sum.iter_mut().zip(m.w) {
                    *s += w;
                }
                next += 1;
            }
            let t_next = match chords.get(next) {
                Some(c) => c.t_in.min(exit),
                None if active.is_empty() => break,
                None => exit,
            };
            debug_assert!(t_next > t_cur, "chords of positive length, sorted by entry");
            if let [only] = active[..] {
                let c = &chords[only.pos as usize];
                let sp = &spheres[c.index as usize];
                if sp.sigma > 0.0 {
                    let len = if c.t_in == t_cur && c.t_out == t_next {
                        c.len
                    } else {
                        t_next - t_cur
                    };
                    let od = sp.sigma * len;
                    acc.add(od, sp.color);
                    end.depth_err += 2.0 * U * od;
                }
            } else if !active.is_empty() {
                let sigma = sum[0];
                if sigma > 0.0 {
                    let rel_err = fresh_rel_err(active.len());
                    let od = sigma * (t_next - t_cur);
                    let theta = opacity(od);
                    acc.g += acc.t * (rel_err * od).min(1.0);
                    acc.c += acc.t * theta * 2.0 * rel_err;
                    end.depth_err += (rel_err + 2.0 * U) * od;
                    let inv = 1.0 / sigma;
                    acc.add_theta(theta, [sum[1] * inv, sum[2] * inv, sum[3] * inv]);
                }
            }
            if acc.t < stop {
                end.stopped = true;
                end.at = t_next;
                return end;
            }
            t_cur = t_next;
        }
        end
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    fn sphere(sigma: f64, color: [f64; 3]) -> Sphere {
        Sphere {
            center: DVec3::ZERO,
            radius: 1.0,
            sigma,
            color,
        }
    }

    fn ch(t_in: f64, t_out: f64, index: u32) -> Chord {
        crate::model::medium::tests::ch(t_in, t_out, index, true)
    }

    /// Double-double arithmetic (Dekker/Knuth two-sum and two-product): about 106 bits,
    /// the brute-force reference for the sweep's sums.
    #[derive(Clone, Copy, Debug)]
    struct Dd(f64, f64);

    impl Dd {
        fn from(x: f64) -> Dd {
            Dd(x, 0.0)
        }
        fn add(self, o: Dd) -> Dd {
            let s = self.0 + o.0;
            let bb = s - self.0;
            let e = (self.0 - (s - bb)) + (o.0 - bb);
            let lo = e + self.1 + o.1;
            let hi = s + lo;
            Dd(hi, lo - (hi - s))
        }
        fn mul(self, o: Dd) -> Dd {
            let p = self.0 * o.0;
            let e = self.0.mul_add(o.0, -p);
            let lo = e + self.0 * o.1 + self.1 * o.0;
            let hi = p + lo;
            Dd(hi, lo - (hi - p))
        }
        fn f(self) -> f64 {
            self.0 + self.1
        }
    }

    /// The simple model by brute force: the medium sampled at every elementary interval
    /// between sorted end points, `σ` and `ε` summed in double-double, the transmittance
    /// and radiance accumulated in double-double from f64 `expm1` of the exact depth.
    fn brute(chords: &[Chord], spheres: &[Sphere], background: [f64; 3]) -> [f64; 3] {
        let mut pts: Vec<f64> = chords.iter().flat_map(|c| [c.t_in, c.t_out]).collect();
        pts.sort_by(f64::total_cmp);
        pts.dedup();
        let mut t = Dd::from(1.0);
        let mut l = [Dd::from(0.0); 3];
        for w in pts.windows(2) {
            let (a, b) = (w[0], w[1]);
            let mut sigma = Dd::from(0.0);
            let mut emit = [Dd::from(0.0); 3];
            for c in chords.iter().filter(|c| c.t_in <= a && c.t_out >= b) {
                let sp = &spheres[c.index as usize];
                sigma = sigma.add(Dd::from(sp.sigma));
                for k in 0..3 {
                    emit[k] = emit[k].add(Dd::from(sp.sigma).mul(Dd::from(sp.color[k])));
                }
            }
            if sigma.f() == 0.0 {
                continue;
            }
            let od = sigma.mul(Dd::from(b).add(Dd::from(-a)));
            let theta = -libm::expm1(-od.f());
            for k in 0..3 {
                let col = emit[k].f() / sigma.f();
                l[k] = l[k].add(t.mul(Dd::from(theta * col)));
            }
            t = t.mul(Dd::from(1.0).add(Dd::from(-theta)));
        }
        [0, 1, 2].map(|k| l[k].add(t.mul(Dd::from(background[k]))).f())
    }

    /// A small deterministic generator (an LCG) for the random chord sets.
    struct Lcg(u64);

    impl Lcg {
        fn below(&mut self, n: u64) -> u64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 33) % n
        }
    }

    /// How the chords of a random set lie.
    #[derive(Clone, Copy, PartialEq)]
    enum Layout {
        /// End points on a coarse grid: entries and exits tie with each other.
        Coarse,
        /// End points anywhere.
        Fine,
        /// One after another, touching or with gaps: no overlap.
        Separate,
    }

    /// Up to 40 spheres (σ from 0 to 1e6, colours in [0, 1]) and their chords, sorted as
    /// clipping leaves them.
    fn random_set(r: &mut Lcg, layout: Layout) -> (Vec<Sphere>, Vec<Chord>) {
        let n = 1 + r.below(40) as usize;
        let spheres: Vec<Sphere> = (0..n)
            .map(|_| {
                let sigma = match r.below(12) {
                    0 => 1e6,
                    1 => 0.0,
                    2 => 1e-9,
                    _ => 0.01 + r.below(1000) as f64 / 300.0,
                };
                sphere(sigma, [0, 1, 2].map(|_| r.below(256) as f64 / 255.0))
            })
            .collect();
        let mut at = 0.0;
        let mut chords: Vec<Chord> = (0..n)
            .map(|i| {
                let (a, len) = match layout {
                    Layout::Coarse => (r.below(64) as f64 / 8.0, (1 + r.below(48)) as f64 / 8.0),
                    Layout::Fine => (r.below(1 << 20) as f64 / 1e5, (1 + r.below(1 << 20)) as f64 / 2e5),
                    Layout::Separate => (at + r.below(3) as f64 / 7.0, (1 + r.below(1 << 20)) as f64 / 2e5),
                };
                at = a + len;
                ch(a, a + len, i as u32)
            })
            .collect();
        super::super::sort_chords(&mut chords);
        (spheres, chords)
    }

    const LAYOUTS: [Layout; 3] = [Layout::Coarse, Layout::Fine, Layout::Separate];
    const STOPS: [f64; 4] = [0.0, 0.3, 0.01, 1e-6];

    #[test]
    fn random_sets_match_a_double_double_brute_force_within_the_bound() {
        let mut r = Lcg(0x2545_f491_4f6c_dd1d);
        let mut sweep = SecondarySweep::default();
        let (mut overlapping, mut stopped) = (0, 0);
        for case in 0..4000 {
            let (spheres, chords) = random_set(&mut r, LAYOUTS[case % 3]);
            if chords.windows(2).any(|w| w[1].t_in < w[0].t_out) {
                overlapping += 1;
            }
            let stop = STOPS[(case / 3) % 4];
            let bg = [0.3, 0.9, 0.5];
            let mut acc = Radiance::default();
            let end = sweep.run(&chords, &spheres, stop, &mut acc);
            // What the stop left out (no chord errors here: g = 0).
            let omitted = if end.stopped {
                stopped += 1;
                stop_weight(&acc, end.depth_err)
            } else {
                0.0
            };
            let acc = acc.finish(bg);
            let want = brute(&chords, &spheres, bg);
            // Inputs within [0, 1]: range = L_scale = 1.
            let bound = acc.error(1.0, 1.0) + omitted;
            for k in 0..3 {
                let e = (acc.l[k] - want[k]).abs();
                // The brute force's own f64 expm1 (a few u per piece) is well inside the
                // bound's worst case for the sweep's rounding.
                assert!(e <= bound, "case {case} channel {k}: error {e:e} > bound {bound:e}");
            }
        }
        assert!(overlapping > 2500, "{overlapping} of 4000 cases overlap");
        assert!(stopped > 1000, "{stopped} of 4000 cases stop");
    }

    /// The running-sum sweep of every other ray (`Sweep`, whose pieces `Radiance::add_piece`
    /// adds): what the secondary rays used before issue 14's fresh sums.
    fn running_sums(chords: &[Chord], spheres: &[Sphere]) -> Radiance {
        let mut pieces = Vec::new();
        super::super::Sweep::default().pieces(chords, spheres, &mut pieces);
        let mut acc = Radiance::default();
        for p in &pieces {
            acc.add_piece(p);
        }
        acc
    }

    #[test]
    fn random_sets_agree_with_the_running_sum_sweep() {
        let mut r = Lcg(0x9e37_79b9_7f4a_7c15);
        let mut sweep = SecondarySweep::default();
        let bits = |a: &Radiance| {
            let mut v = vec![a.t, a.g, a.c];
            v.extend(a.l);
            (v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), a.n)
        };
        let (mut separate, mut differ) = (0, 0);
        for case in 0..4000 {
            let (spheres, chords) = random_set(&mut r, LAYOUTS[case % 3]);
            let bg = [0.8, 0.1, 0.6];
            let old = running_sums(&chords, &spheres).finish(bg);
            let within = |new: &Radiance, omitted: f64| {
                // Both within their bounds of the same exact value (range = L_scale = 1).
                let bound = new.error(1.0, 1.0) + omitted + old.error(1.0, 1.0);
                for k in 0..3 {
                    let e = (new.l[k] - old.l[k]).abs();
                    assert!(e <= bound, "case {case} channel {k}: {e:e} > {bound:e}");
                }
            };
            let mut full = Radiance::default();
            sweep.run(&chords, &spheres, 0.0, &mut full);
            let full = full.finish(bg);
            if chords.windows(2).all(|w| w[1].t_in >= w[0].t_out) {
                // No overlap: the same pieces, the same sums, bit for bit.
                separate += 1;
                assert_eq!(bits(&full), bits(&old), "case {case}");
            } else {
                within(&full, 0.0);
                differ += (bits(&full) != bits(&old)) as usize;
            }
            let stop = STOPS[(case / 3) % 4];
            let mut part = Radiance::default();
            let end = sweep.run(&chords, &spheres, stop, &mut part);
            if end.stopped {
                within(&part.finish(bg), stop_weight(&part, end.depth_err));
            }
        }
        assert!(
            separate > 1300 && differ > 2000,
            "{separate} separate, {differ} changed"
        );
    }

    #[test]
    fn a_stop_leaves_out_only_what_lies_behind_it() {
        // Ten unit chords of σ = 1 overlapping by halves: the transmittance falls below
        // 0.05 after optical depth 3.
        let spheres = vec![sphere(1.0, [0.2, 0.4, 0.6]); 10];
        let chords: Vec<Chord> = (0..10).map(|i| ch(i as f64 * 0.5, i as f64 * 0.5 + 1.0, i)).collect();
        let mut full = Radiance::default();
        SecondarySweep::default().run(&chords, &spheres, 0.0, &mut full);
        let mut part = Radiance::default();
        let end = SecondarySweep::default().run(&chords, &spheres, 0.05, &mut part);
        assert!(end.stopped);
        assert!(part.t <= 0.05 && part.n < full.n, "{} pieces of {}", part.n, full.n);
        // What the stop left out weighs at most the transmittance where it stopped.
        let (a, b) = (part.finish([1.0; 3]), full.finish([1.0; 3]));
        for k in 0..3 {
            assert!((a.l[k] - b.l[k]).abs() <= part.t, "{k}: {} vs {}", a.l[k], b.l[k]);
        }
    }

    #[test]
    fn separate_chords_keep_their_own_length_and_colour() {
        let spheres = [sphere(0.7, [0.1, 0.2, 0.3]), sphere(2.5, [0.9, 0.8, 0.7])];
        // len differs from t_out − t_in on purpose: the chord's own length is used.
        let mut c0 = ch(0.0, 1.0, 0);
        c0.len = 0.999;
        let chords = [c0, ch(1.5, 2.0, 1)];
        let mut acc = Radiance::default();
        SecondarySweep::default().run(&chords, &spheres, 0.0, &mut acc);
        let mut want = Radiance::default();
        want.add(0.7 * 0.999, spheres[0].color);
        want.add(2.5 * 0.5, spheres[1].color);
        assert_eq!((acc.l, acc.t, acc.g, acc.c), (want.l, want.t, 0.0, 0.0));
    }

    #[test]
    fn an_overlap_gives_three_pieces_of_the_summed_depth() {
        let spheres = [sphere(1e-3, [0.5; 3]), sphere(1e-3, [0.5; 3])];
        let chords = [ch(0.0, 2.0, 0), ch(1.0, 3.0, 1)];
        let mut acc = Radiance::default();
        SecondarySweep::default().run(&chords, &spheres, 0.0, &mut acc);
        assert_eq!(acc.n, 3);
        let want = (-(1e-3 * 1.0 + 2e-3 * 1.0 + 1e-3 * 1.0f64)).exp();
        assert!((acc.t - want).abs() < 1e-15, "{} vs {want}", acc.t);
    }
}
