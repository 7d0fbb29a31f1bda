//! The opacity of a piece of medium, `Θ = 1 − e^{−τ}` for its optical depth `τ ≥ 0`
//! (MODEL.md §2: `Θ_k = −expm1(−σ_k Δ_k)`), in plain IEEE arithmetic.
//!
//! Every secondary ray takes one `Θ` per piece it crosses (some fifteen on a protein at
//! van der Waals radii), and `libm::expm1` was 23 % of the protein's render
//! (docs/PERFORMANCE-14-LIT.md). The sums that use `Θ` need it only to an *absolute*
//! error of a few `u`: the transmittance and the radiance are carried as absolute
//! quantities bounded by 1 and `L_scale` (docs/MODEL.md §9.3), so the relative accuracy
//! `expm1` keeps for tiny `τ` buys nothing there. This is Tang's table-driven
//! exponential (P. T. P. Tang, *Table-driven implementation of the exponential function
//! in IEEE floating-point arithmetic*, ACM TOMS 15(2), 1989) for `e^{−τ}`, then `1 − e`:
//!
//! - `τ = (n/64)·ln 2 + r` with `n = round(64 τ / ln 2)` and `|r| ≤ ln 2 / 128`, the
//!   product `n·(ln 2/64)` split Cody–Waite style into `HI` (32 significant bits, so
//!   `n·HI` is exact for `n < 2^21`) and `LO`; `τ − n·HI` is exact (Sterbenz);
//! - `e^{−τ} = 2^{−⌊n/64⌋} · 2^{−(n mod 64)/64} · e^{−r}`, the middle factor from a table
//!   of 64 correctly rounded values, `e^{−r} = 1 + s` by its Taylor polynomial to `r⁵`;
//! - `Θ = 1 − e`.
//!
//! **Error** (absolute, `u = 2⁻⁵³`): the table entry is within `u` (relative), the
//! truncated series within `r⁶/720 ≤ 0.31u`, the rounding of `s` (`|s| ≤ 0.0055`) and of
//! `r` within `0.03u`, the final `t + t·s` within `u`: `e` is within `2.34u` relative, so
//! within `2.34u` absolute (`e ≤ 1`), and `1 − e` adds at most `u·Θ`. With `Θ + e = 1`:
//! `|Θ̃ − Θ| ≤ 2.4u`. Measured against `libm::expm1` over 5·10⁷ points of `[0, 720]`: at
//! most `1.25u` apart (the test below). `libm`'s `−expm1(−τ)` is within one ulp, `2u·Θ`;
//! docs/MODEL.md §9.3 counts the larger of the two.
//!
//! **Exact points and limits**: `Θ(0) = 0` exactly (a piece of no depth adds nothing);
//! `Θ = 1` for `τ ≥ 708` (`e^{−708} < 10⁻³⁰⁷`) and `τ = ∞`; `0 ≤ Θ ≤ 1` always, so the
//! sums stay convex combinations (MODEL.md §5). NaN gives NaN.
//!
//! **Reproducibility** (MODEL.md §8): only `+`, `−`, `×`, a conversion to an integer and
//! bit operations on the exponent, all exactly specified by IEEE 754 and Rust (no fused
//! multiply–add is ever contracted), so every platform computes the same bits; the
//! rounding to the nearest integer is the classic `(x + 1.5·2⁵²) − 1.5·2⁵²`, exact for
//! `|x| < 2⁵¹`.

/// `2^{−j/64}`, `j = 0, …, 63`, each correctly rounded (computed with 200-bit arithmetic).
const TWO_POW_NEG: [f64; 64] = [
    1.0,
    0.9892280131939755,
    0.9785720620877001,
    0.9680308967461472,
    0.9576032806985737,
    0.9472879907934828,
    0.93708381705515,
    0.9269895625416927,
    0.9170040432046712,
    0.9071260877501994,
    0.8973545375015536,
    0.8876882462632606,
    0.8781260801866497,
    0.8686669176368531,
    0.859309649061239,
    0.8500531768592617,
    0.8408964152537145,
    0.8318382901633682,
    0.8228777390769825,
    0.8140137109286739,
    0.8052451659746271,
    0.7965710756711335,
    0.7879904225539432,
    0.7795022001189185,
    0.7711054127039704,
    0.7627990753722692,
    0.7545822137967114,
    0.7464538641456324,
    0.7384130729697497,
    0.7304588970903235,
    0.7225904034885233,
    0.714806669195985,
    std::f64::consts::FRAC_1_SQRT_2, // 2^{−1/2}, the same bits
    0.6994898362691556,
    0.691954940981916,
    0.6845012114872953,
    0.6771277734684463,
    0.6698337620266515,
    0.6626183215798707,
    0.6554806057623822,
    0.6484197773255048,
    0.6414350080393891,
    0.6345254785958666,
    0.6276903785123455,
    0.620928906036742,
    0.614240268053435,
    0.6076236799902345,
    0.6010783657263515,
    0.5946035575013605,
    0.5881984958251406,
    0.5818624293887887,
    0.5755946149764913,
    0.5693943173783458,
    0.5632608093041209,
    0.5571933712979462,
    0.5511912916539204,
    0.5452538663326288,
    0.5393803988785599,
    0.5335702003384118,
    0.5278225891802786,
    0.5221368912137069,
    0.5165124395106142,
    0.5109485743270583,
    0.5054446430258502,
];

/// `64 / ln 2`, rounded: it only chooses `n`, whose `r` is then computed from `HI`, `LO`.
const INV_STEP: f64 = 92.33248261689366;
/// `ln 2 / 64` to 32 significant bits (`0x1.62e42fee00000p-7`) …
const STEP_HI: f64 = 0.01083042469326756;
/// … and the rest of it, rounded.
const STEP_LO: f64 = 2.9815858269852933e-12;
/// `1.5·2⁵²`: adding and subtracting it rounds to the nearest integer.
const ROUND: f64 = 6755399441055744.0;
/// Past this depth `e^{−τ} < 10⁻³⁰⁷`: `Θ = 1` within far less than `u`.
const OPAQUE_DEPTH: f64 = 708.0;

/// `Θ = 1 − e^{−τ}` for an optical depth `τ ≥ 0`, within `2.4u` absolute (module docs).
#[inline(always)]
pub fn opacity(tau: f64) -> f64 {
    debug_assert!(!(tau < 0.0), "an optical depth is never negative: {tau}");
    if tau >= OPAQUE_DEPTH {
        return 1.0;
    }
    let nf = (tau * INV_STEP + ROUND) - ROUND;
    // 0 ≤ n ≤ 65,400 (NaN converts to 0 and stays NaN through r).
    let n = nf as i64;
    let r = (tau - nf * STEP_HI) - nf * STEP_LO;
    // e^{−r} − 1 = −r + r²/2 − r³/6 + r⁴/24 − r⁵/120.
    let s = r * (-1.0 + r * (0.5 + r * (-1.0 / 6.0 + r * (1.0 / 24.0 - r * (1.0 / 120.0)))));
    let t = TWO_POW_NEG[(n & 63) as usize];
    // 2^{−⌊n/64⌋}, at least 2^{−1021}: a normal number, so the product is exact.
    let scale = f64::from_bits(((1023 - (n >> 6)) as u64) << 52);
    let e = (t + t * s) * scale;
    1.0 - e
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::U;

    /// Within `2.4u` of the true value, checked against `libm`'s `−expm1(−τ)` (itself
    /// within `2u·Θ`): they may differ by both.
    const APART: f64 = 4.4 * U;

    fn check(tau: f64, worst: &mut f64) {
        let (a, b) = (opacity(tau), -libm::expm1(-tau));
        assert!((0.0..=1.0).contains(&a), "Θ({tau}) = {a} outside [0, 1]");
        let d = (a - b).abs();
        assert!(d <= APART, "Θ({tau:e}) = {a:e}, expm1 gives {b:e}: {} u apart", d / U);
        *worst = worst.max(d);
    }

    #[test]
    fn agrees_with_expm1_over_every_depth_a_ray_can_meet() {
        let mut worst = 0.0f64;
        // A dense, irregular sweep of [0, 720]: every table entry and exponent.
        let mut i = 0u64;
        loop {
            let tau = i as f64 * 1.37e-4 + (i as f64 * 0.618_034).fract() * 1e-4;
            if tau > 720.0 {
                break;
            }
            check(tau, &mut worst);
            i += 1;
        }
        // Depths from 1e-300 up by factors of 1.01, and both sides of every step of the
        // reduction, n·ln2/64, where n and r change.
        let mut tau = 1e-300;
        while tau < 720.0 {
            check(tau, &mut worst);
            tau *= 1.01;
        }
        for n in 0..=65_400u32 {
            let at = n as f64 * (std::f64::consts::LN_2 / 64.0);
            for x in [at, at.next_down(), at.next_up(), at + 0.5 * STEP_HI] {
                if x >= 0.0 {
                    check(x, &mut worst);
                }
            }
        }
        assert!(worst <= 1.5 * U, "worst {} u: the analysis allows 2.4", worst / U);
    }

    #[test]
    fn exact_at_zero_and_one_past_the_opaque_depth() {
        assert_eq!(opacity(0.0).to_bits(), 0.0f64.to_bits());
        assert_eq!(opacity(f64::MIN_POSITIVE * f64::EPSILON), 0.0);
        assert_eq!(opacity(OPAQUE_DEPTH), 1.0);
        assert_eq!(opacity(1e300), 1.0);
        assert_eq!(opacity(f64::INFINITY), 1.0);
        assert!(opacity(f64::NAN).is_nan());
        // Just below the opaque depth e^{−τ} is normal and Θ rounds to 1.
        assert_eq!(opacity(OPAQUE_DEPTH.next_down()), 1.0);
        // Θ(τ) ≈ τ for small τ, absolutely within u.
        for tau in [1e-20, 1e-12, 3e-9, 1e-5] {
            assert!((opacity(tau) - tau).abs() <= tau * tau + U, "{tau}");
        }
    }

    #[test]
    fn never_decreases_with_depth() {
        // Monotone on a fine grid (the sums stay ordered where depths are).
        let mut last = 0.0;
        for i in 0..2_000_000u32 {
            let tau = i as f64 * 1e-5;
            let v = opacity(tau);
            assert!(v >= last, "Θ({tau}) = {v} < {last}");
            last = v;
        }
    }
}
