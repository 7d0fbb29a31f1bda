//! The opacity of a piece of medium, `Θ = 1 − e^{−τ}` for its optical depth `τ ≥ 0`
//! (MODEL.md §2: `Θ_k = −expm1(−σ_k Δ_k)`), in plain IEEE arithmetic.
//!
//! Every secondary ray takes one `Θ` per piece it crosses (some fifteen on a protein at
//! van der Waals radii), and `libm::expm1` was 23 % of the protein's render
//! (docs/PERFORMANCE-14-OPACITY.md). The sums that use `Θ` need it only to an *absolute*
//! error of a few `u`: the transmittance and the radiance are carried as absolute
//! quantities bounded by 1 and `L_scale` (docs/MODEL.md §9.3), so the relative accuracy
//! `expm1` keeps for tiny `τ` buys nothing there. This is Tang's table-driven
//! exponential (P. T. P. Tang, *Table-driven implementation of the exponential function
//! in IEEE floating-point arithmetic*, ACM TOMS 15(2), 1989) for `e^{−τ}`, then `1 − e`:
//!
//! - `τ = (n/256)·ln 2 + r` with `n = round(256 τ / ln 2)` and `|r| ≤ ln 2 / 512`, the
//!   product `n·(ln 2/256)` split Cody–Waite style into `HI` (32 significant bits, so
//!   `n·HI` is exact for `n < 2^21`) and `LO`; `τ − n·HI` is exact (Sterbenz);
//! - `e^{−τ} = 2^{−⌊n/256⌋} · 2^{−(n mod 256)/256} · e^{−r}`, the middle factor from a
//!   table of 256 correctly rounded values (2 KiB), `e^{−r} = 1 + s` by its Taylor
//!   polynomial to `r⁴`, in Estrin's form (a shorter chain of dependent operations);
//! - `Θ = 1 − e`.
//!
//! **Error** (absolute, `u = 2⁻⁵³`): the table entry is within `u` (relative), the
//! truncated series within `r⁵/120 ≤ 0.35u`, the rounding of `s` (`|s| ≤ 0.0014`) and of
//! `r` within `0.01u`, the final `t + t·s` within `u`: `e` is within `2.36u` relative, so
//! within `2.36u` absolute (`e ≤ 1`), and `1 − e` adds at most `u·Θ`. With `Θ + e = 1`:
//! `|Θ̃ − Θ| ≤ 2.4u`. Measured against `libm::expm1` over some 6·10⁶ points of
//! `[0, 720]` (every table entry, both sides of every step of the reduction): at most
//! `1.25u` apart (the test below). `libm`'s `−expm1(−τ)` is within one ulp, `2u·Θ`;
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

/// `2^{−j/256}`, `j = 0, …, 255`, each correctly rounded (computed with 200-bit arithmetic).
const TWO_POW_NEG: [f64; 256] = [
    1.0,
    0.9972960560854701,
    0.9945994234836332,
    0.9919100824251097,
    0.9892280131939755,
    0.9865531961276172,
    0.9838856116165879,
    0.9812252401044637,
    0.9785720620877001,
    0.9759260581154892,
    0.9732872087896166,
    0.9706554947643202,
    0.9680308967461472,
    0.9654133954938136,
    0.9628029718180625,
    0.9601996065815237,
    0.9576032806985737,
    0.9550139751351949,
    0.9524316709088371,
    0.9498563490882777,
    0.9472879907934828,
    0.9447265771954696,
    0.9421720895161673,
    0.9396245090282801,
    0.93708381705515,
    0.9345499949706193,
    0.9320230241988945,
    0.9295028862144102,
    0.9269895625416927,
    0.9244830347552254,
    0.921983284479313,
    0.9194902933879469,
    0.9170040432046712,
    0.9145245157024486,
    0.9120516927035267,
    0.9095855560793042,
    0.9071260877501994,
    0.904673269685516,
    0.902227083903312,
    0.8997875124702676,
    0.8973545375015536,
    0.8949281411607005,
    0.8925083056594675,
    0.8900950132577122,
    0.8876882462632606,
    0.8852879870317774,
    0.8828942179666364,
    0.880506921518792,
    0.8781260801866497,
    0.8757516765159391,
    0.8733836930995845,
    0.8710221125775782,
    0.8686669176368531,
    0.8663180910111555,
    0.8639756154809188,
    0.861639473873137,
    0.859309649061239,
    0.856986123964963,
    0.8546688815502315,
    0.8523579048290256,
    0.8500531768592617,
    0.8477546807446663,
    0.8454623996346526,
    0.8431763167241967,
    0.8408964152537145,
    0.8386226785089392,
    0.8363550898207983,
    0.8340936325652912,
    0.8318382901633682,
    0.8295890460808081,
    0.8273458838280972,
    0.8251087869603089,
    0.8228777390769825,
    0.8206527238220032,
    0.8184337248834822,
    0.8162207259936375,
    0.8140137109286739,
    0.8118126635086644,
    0.8096175675974319,
    0.8074284071024304,
    0.8052451659746271,
    0.8030678282083855,
    0.8008963778413467,
    0.7987307989543135,
    0.7965710756711335,
    0.794417192158582,
    0.7922691326262469,
    0.7901268813264123,
    0.7879904225539432,
    0.7858597406461707,
    0.7837348199827765,
    0.7816156449856788,
    0.7795022001189185,
    0.7773944698885443,
    0.7752924388425,
    0.7731960915705107,
    0.7711054127039704,
    0.7690203869158284,
    0.766940998920478,
    0.7648672334736435,
    0.7627990753722692,
    0.7607365094544073,
    0.7586795205991074,
    0.7566280937263049,
    0.7545822137967114,
    0.7525418658117032,
    0.7505070348132128,
    0.7484777058836177,
    0.7464538641456324,
    0.7444354947621985,
    0.7424225829363762,
    0.7404151139112359,
    0.7384130729697497,
    0.7364164454346838,
    0.7344252166684909,
    0.7324393720732029,
    0.7304588970903235,
    0.7284837772007219,
    0.7265139979245263,
    0.7245495448210175,
    0.7225904034885233,
    0.7206365595643128,
    0.7186879987244912,
    0.7167447066838945,
    0.714806669195985,
    0.7128738720527471,
    0.7109463010845828,
    0.7090239421602076,
    std::f64::consts::FRAC_1_SQRT_2, // 2^{−1/2}, the same bits
    0.7051948041086353,
    0.7032879969095077,
    0.7013863456101024,
    0.6994898362691556,
    0.6975984549831001,
    0.6957121878859631,
    0.6938310211492645,
    0.691954940981916,
    0.690083933630119,
    0.6882179853772651,
    0.6863570825438342,
    0.6845012114872953,
    0.682650358602006,
    0.6808045103191124,
    0.6789636531064506,
    0.6771277734684463,
    0.6752968579460172,
    0.6734708931164729,
    0.6716498655934177,
    0.6698337620266515,
    0.6680225691020729,
    0.6662162735415808,
    0.6644148621029772,
    0.6626183215798707,
    0.6608266388015788,
    0.659039800633032,
    0.6572577939746773,
    0.6554806057623822,
    0.6537082229673387,
    0.6519406325959679,
    0.6501778216898253,
    0.6484197773255048,
    0.6466664866145447,
    0.6449179367033329,
    0.6431741147730128,
    0.6414350080393891,
    0.6397006037528347,
    0.637970889198196,
    0.6362458516947014,
    0.6345254785958666,
    0.6328097572894031,
    0.6310986751971254,
    0.6293922197748583,
    0.6276903785123455,
    0.6259931389331581,
    0.6243004885946024,
    0.622612415087629,
    0.620928906036742,
    0.6192499490999083,
    0.6175755319684667,
    0.6159056423670379,
    0.614240268053435,
    0.6125793968185728,
    0.6109230164863788,
    0.6092711149137042,
    0.6076236799902345,
    0.6059806996384006,
    0.6043421618132908,
    0.6027080545025619,
    0.6010783657263515,
    0.5994530835371903,
    0.5978321960199137,
    0.5962156912915756,
    0.5946035575013605,
    0.5929957828304969,
    0.5913923554921705,
    0.5897932637314379,
    0.5881984958251406,
    0.5866080400818187,
    0.5850218848416251,
    0.5834400184762408,
    0.5818624293887887,
    0.5802891060137494,
    0.5787200368168756,
    0.577155210295108,
    0.5755946149764913,
    0.5740382394200895,
    0.5724860722159021,
    0.5709381019847808,
    0.5693943173783458,
    0.5678547070789027,
    0.5663192597993596,
    0.564787964283144,
    0.5632608093041209,
    0.56173778366651,
    0.5602188762048034,
    0.5587040757836846,
    0.5571933712979462,
    0.5556867516724088,
    0.5541842058618394,
    0.5526857228508706,
    0.5511912916539204,
    0.549700901315111,
    0.5482145409081884,
    0.5467321995364429,
    0.5452538663326288,
    0.5437795304588848,
    0.5423091811066546,
    0.5408428074966076,
    0.5393803988785599,
    0.5379219445313955,
    0.5364674337629878,
    0.5350168559101209,
    0.5335702003384118,
    0.5321274564422322,
    0.530688613644631,
    0.5292536613972564,
    0.5278225891802786,
    0.5263953865023132,
    0.5249720429003436,
    0.5235525479396449,
    0.5221368912137069,
    0.520725062344158,
    0.5193170509806894,
    0.5179128468009786,
    0.5165124395106142,
    0.5151158188430205,
    0.5137229745593819,
    0.5123338964485679,
    0.5109485743270583,
    0.509566998038869,
    0.5081891574554765,
    0.5068150424757447,
    0.5054446430258502,
    0.5040779490592088,
    0.5027149505564014,
    0.5013556375251013,
];

/// `256 / ln 2`, rounded: it only chooses `n`, whose `r` is then computed from `HI`, `LO`.
const INV_STEP: f64 = 369.3299304675746;
/// `ln 2 / 256` to 32 significant bits (`0x1.62e42fee00000p-9`) …
const STEP_HI: f64 = 0.00270760617331689;
/// … and the rest of it, rounded.
const STEP_LO: f64 = 7.453964567463233e-13;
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
    let y = tau * INV_STEP + ROUND;
    let nf = y - ROUND;
    // 0 ≤ n ≤ 261,500, read off y's low mantissa bits (y = ROUND + n exactly, in the
    // binade of unit spacing), which is what `nf as i64` gives without its range checks.
    // A NaN makes n meaningless but stays NaN through r.
    let n = (y.to_bits() as i64).wrapping_sub(ROUND.to_bits() as i64);
    let r = (tau - nf * STEP_HI) - nf * STEP_LO;
    // e^{−r} − 1 = −r + r²/2 − r³/6 + r⁴/24, as r·((−1 + r/2) + r²·(−1/6 + r/24)).
    let r2 = r * r;
    let s = r * ((-1.0 + r * 0.5) + r2 * (-1.0 / 6.0 + r * (1.0 / 24.0)));
    let t = TWO_POW_NEG[(n & 255) as usize];
    // 2^{−⌊n/256⌋}, at least 2^{−1021}: a normal number, so the product is exact.
    let scale = f64::from_bits((1023i64.wrapping_sub(n >> 8) as u64) << 52);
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
        // reduction, n·ln2/256, where n and r change.
        let mut tau = 1e-300;
        while tau < 720.0 {
            check(tau, &mut worst);
            tau *= 1.01;
        }
        for n in 0..=261_600u32 {
            let at = n as f64 * (std::f64::consts::LN_2 / 256.0);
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
