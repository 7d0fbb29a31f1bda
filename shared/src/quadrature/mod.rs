//! Quadrature on `[0, 1]` and its drivers: Gauss–Legendre of any order, the embedded
//! Gauss–Kronrod pair G3/K7 and its Gauss–Patterson extensions ([`nested`]), and the
//! seed's left Riemann sum (MODEL.md §6).
//!
//! Every rule here has positive weights that sum to 1 (up to rounding), so a quadrature
//! of a function bounded by `[lo, hi]` stays in `[lo, hi]`: the convexity that MODEL.md
//! §5's bounds rest on. Nodes are computed with pure-Rust arithmetic only, so they are
//! the same bits on every machine.

// The tables are quoted as published, to more digits than f64 holds.
#![allow(clippy::excessive_precision)]

pub mod nested;
pub mod weighted;

pub use nested::Ladder;
pub use weighted::{weighted, Item, LazyIntegrand, Outcome, WeightedScratch};

/// A rule on `[0, 1]`: `∫_0^1 f ≈ Σ weights[i] · f(nodes[i])`.
#[derive(Clone, Debug, PartialEq)]
pub struct Rule {
    pub nodes: Vec<f64>,
    pub weights: Vec<f64>,
}

/// The `n`-point Gauss–Legendre rule on `[0, 1]`, exact for polynomials of degree
/// `2n − 1`. Nodes by Newton's iteration on `P_n` from Tricomi's initial guess; the
/// iteration runs a fixed number of steps, so the result is reproducible.
pub fn gauss_legendre(n: usize) -> Rule {
    assert!(n >= 1, "a Gauss rule needs at least one node");
    let mut nodes = vec![0.0; n];
    let mut weights = vec![0.0; n];
    let nf = n as f64;
    for i in 0..n.div_ceil(2) {
        // Initial guess for the i-th root of P_n on [-1, 1], in decreasing order.
        let mut x = libm::cos(std::f64::consts::PI * (i as f64 + 0.75) / (nf + 0.5));
        let mut dp = 1.0;
        for _ in 0..100 {
            let (p, d) = legendre(n, x);
            dp = d;
            let dx = p / d;
            x -= dx;
            if dx.abs() <= 1e-16 * x.abs().max(1.0) {
                break;
            }
        }
        let (_, d) = legendre(n, x);
        dp = if d.is_finite() { d } else { dp };
        let w = 2.0 / ((1.0 - x * x) * dp * dp);
        // Map [-1, 1] to [0, 1]; the weights halve.
        nodes[i] = 0.5 * (1.0 - x);
        nodes[n - 1 - i] = 0.5 * (1.0 + x);
        weights[i] = 0.5 * w;
        weights[n - 1 - i] = 0.5 * w;
    }
    if n % 2 == 1 {
        nodes[n / 2] = 0.5;
    }
    Rule { nodes, weights }
}

/// `P_n(x)` and `P_n'(x)` by the three-term recurrence.
fn legendre(n: usize, x: f64) -> (f64, f64) {
    let (mut p0, mut p1) = (1.0, x);
    for k in 2..=n {
        let kf = k as f64;
        let p2 = ((2.0 * kf - 1.0) * x * p1 - (kf - 1.0) * p0) / kf;
        p0 = p1;
        p1 = p2;
    }
    if n == 0 {
        return (1.0, 0.0);
    }
    let nf = n as f64;
    let d = nf * (x * p1 - p0) / (x * x - 1.0);
    (p1, d)
}

/// An embedded Gauss–Kronrod pair on `[0, 1]`: the Kronrod rule uses all nodes, the
/// Gauss rule the odd-numbered ones (index 1, 3, …). `|K − G|` is the error estimate;
/// it overestimates the Kronrod rule's error for smooth integrands by orders of
/// magnitude, which is what a bound needs.
#[derive(Clone, Debug)]
pub struct KronrodPair {
    pub nodes: Vec<f64>,
    pub kronrod: Vec<f64>,
    /// Gauss weights at the odd-numbered nodes; 0 at the others.
    pub gauss: Vec<f64>,
}

impl KronrodPair {
    /// G3/K7: 7 evaluations; the lit integral's first rule, whose nodes the Patterson
    /// rungs of [`nested`] extend.
    pub fn gk7() -> KronrodPair {
        // The Kronrod extension of the 3-point Gauss rule on [-1, 1]: nodes ±x0, ±x1,
        // ±x2, 0, of which x1 = sqrt(3/5) and 0 are the Gauss points (Kronrod 1965).
        let xk = [
            0.960_491_268_708_020_3,
            0.774_596_669_241_483_4,
            0.434_243_749_346_802_6,
            0.0,
        ];
        let wk = [
            0.104_656_226_026_467_3,
            0.268_488_089_868_333_4,
            0.401_397_414_775_962_2,
            0.450_916_538_658_474_1,
        ];
        let wg = [0.0, 0.555_555_555_555_555_6, 0.0, 0.888_888_888_888_888_9];
        Self::from_half(&xk, &wk, &wg)
    }

    /// Build from the non-negative half of a symmetric rule on `[-1, 1]` (last entry at 0).
    fn from_half(xk: &[f64], wk: &[f64], wg: &[f64]) -> KronrodPair {
        let h = xk.len();
        let mut nodes = Vec::with_capacity(2 * h - 1);
        let mut kronrod = Vec::with_capacity(2 * h - 1);
        let mut gauss = Vec::with_capacity(2 * h - 1);
        for i in 0..h {
            nodes.push(0.5 * (1.0 - xk[i]));
            kronrod.push(0.5 * wk[i]);
            gauss.push(0.5 * wg[i]);
        }
        for i in (0..h - 1).rev() {
            nodes.push(0.5 * (1.0 + xk[i]));
            kronrod.push(0.5 * wk[i]);
            gauss.push(0.5 * wg[i]);
        }
        KronrodPair { nodes, kronrod, gauss }
    }
}

/// The smoothing substitution `w = 3u² − 2u³` on `[0, 1]` and its derivative.
///
/// At a break point where the integrand behaves like `√(w − w_b)` (a secondary ray
/// tangent to a sphere: MODEL.md §6) it turns the square root into a function analytic
/// in `u`, so Gauss rules converge again geometrically instead of like `n^{-3/2}`.
#[inline]
pub fn smooth_step(u: f64) -> (f64, f64) {
    (u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u))
}

/// Substitution that smooths only the left end (`w = 1 − (1 − u)²` reversed: `w = u²`
/// clusters nodes at 0) or only the right end.
#[inline]
pub fn smooth_left(u: f64) -> (f64, f64) {
    (u * u, 2.0 * u)
}

#[inline]
pub fn smooth_right(u: f64) -> (f64, f64) {
    let v = 1.0 - u;
    (1.0 - v * v, 2.0 * v)
}

/// The map from `u ∈ [0, 1]` to `w ∈ [wa, wb]`, smoothing tangency ends.
pub struct Substitution {
    pub wa: f64,
    pub wb: f64,
    pub left: bool,
    pub right: bool,
}

impl Substitution {
    #[inline]
    pub fn map(&self, u: f64) -> (f64, f64) {
        let (s, ds) = match (self.left, self.right) {
            (true, true) => smooth_step(u),
            (true, false) => smooth_left(u),
            (false, true) => smooth_right(u),
            (false, false) => (u, 1.0),
        };
        let h = self.wb - self.wa;
        (self.wa + h * s, h * ds)
    }
}

/// `∫_{ua}^{ub} S(w(u)) w'(u) du` by the rule `(nodes, weights)` on `[0, 1]`.
pub fn apply_rule(
    nodes: &[f64],
    weights: &[f64],
    ua: f64,
    ub: f64,
    map: &Substitution,
    f: &mut impl FnMut(f64) -> [f64; 3],
) -> [f64; 3] {
    let h = ub - ua;
    let mut acc = [0.0; 3];
    for (&x, &wt) in nodes.iter().zip(weights) {
        if wt == 0.0 {
            continue;
        }
        let (w, dw) = map.map(ua + h * x);
        let s = f(w);
        for c in 0..3 {
            acc[c] += wt * h * dw * s[c];
        }
    }
    acc
}

/// The factor on `|K − G|` that makes it the interval's error estimate.
///
/// For smooth integrands `|K − G|` alone overestimates the Kronrod rule's error by
/// orders of magnitude; where the source has kinks the driver has not been told about it
/// can underestimate it. Such kinks remain: the mild ones where two secondary-ray chords'
/// end points cross (MODEL.md §6), and the tangencies of lights whose candidate list was
/// too long to keep (`model::SourceScene::candidates`). Before the lists were complete, on
/// the 400-sphere dense scene of `docs/ACCURACY.md` the true error reached 2.3 times
/// `|K − G|` at tolerance 1e-4 and 3.5 times at 1e-6. A factor of 10 keeps the reported
/// estimate above the true error there, and so keeps `reference` within its 1e-6.
pub const KRONROD_SAFETY: f64 = 10.0;

#[cfg(test)]
mod tests {
    use super::*;

    fn integrate(nodes: &[f64], weights: &[f64], f: impl Fn(f64) -> f64) -> f64 {
        nodes.iter().zip(weights).map(|(&x, &w)| w * f(x)).sum()
    }

    #[test]
    fn gauss_is_exact_for_degree_2n_minus_1() {
        for n in [1, 2, 3, 5, 8, 16, 33] {
            let r = gauss_legendre(n);
            let deg = 2 * n - 1;
            let exact = 1.0 / (deg as f64 + 1.0);
            let got = integrate(&r.nodes, &r.weights, |x| x.powi(deg as i32));
            assert!((got - exact).abs() < 1e-14, "n = {n}: {got} vs {exact}");
            assert!(r.weights.iter().all(|&w| w > 0.0));
            assert!((r.weights.iter().sum::<f64>() - 1.0).abs() < 1e-14);
        }
    }

    #[test]
    fn large_gauss_rules_are_accurate() {
        let r = gauss_legendre(1024);
        let got = integrate(&r.nodes, &r.weights, |x| (3.0 * x).cos());
        assert!((got - (3.0f64).sin() / 3.0).abs() < 1e-13);
    }

    #[test]
    fn g3_k7_integrates_polynomials_to_its_degrees() {
        let pair = KronrodPair::gk7();
        let k = integrate(&pair.nodes, &pair.kronrod, |x| x.powi(11));
        let g = integrate(&pair.nodes, &pair.gauss, |x| x.powi(5));
        assert!((k - 1.0 / 12.0).abs() < 1e-14, "kronrod degree 11: {k}");
        assert!((g - 1.0 / 6.0).abs() < 1e-14, "gauss degree 5: {g}");
    }

    #[test]
    fn smoothing_removes_square_root_endpoint() {
        // ∫_0^1 √w dw = 2/3: 8-point Gauss with the substitution beats 64 points without.
        let f = |w: f64| w.sqrt();
        let plain = gauss_legendre(64);
        let p = integrate(&plain.nodes, &plain.weights, f);
        let r = gauss_legendre(8);
        let s: f64 = r
            .nodes
            .iter()
            .zip(&r.weights)
            .map(|(&u, &w)| {
                let (x, dx) = smooth_left(u);
                w * dx * f(x)
            })
            .sum();
        assert!((s - 2.0 / 3.0).abs() < (p - 2.0 / 3.0).abs());
        assert!((s - 2.0 / 3.0).abs() < 1e-12);
    }
}
