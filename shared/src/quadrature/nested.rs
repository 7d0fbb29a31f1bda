//! The nested rules of the lit integral: G3 ⊂ K7 (the Kronrod extension of G3) ⊂ P15 ⊂
//! P31, the Gauss–Patterson extensions of K7 (T. N. L. Patterson, "The optimum addition
//! of points to quadrature formulae", Math. Comp. 22 (1968) 847–856). Each keeps every
//! node of the one below: K7 adds 4 nodes to G3's 3, P15 8 and P31 16. They are exact for
//! polynomials of degree 5, 11, 23 and 47, and all their weights are positive (MODEL.md
//! §5's convexity holds at every level). G3 is never applied alone: it is the rule K7's
//! estimate compares against.
//!
//! The lit integral's driver (`quadrature::weighted`) climbs this ladder on one interval,
//! reusing every value computed there, before it bisects: a level costs only its added
//! nodes (P15 8 evaluations more where a bisection with G7/K15 costs 30), and its estimate
//! is `KRONROD_SAFETY · |R_l − R_{l−1}|` of two embedded rules, as for G3/K7
//! (docs/MODEL.md §9.6).
//!
//! On a sub-interval whose both ends are smoothed (`Substitution::map` with `left` and
//! `right`: the lit integral smooths every end, tangencies and piece ends alike, where the
//! list holds no opaque sphere, MODEL.md §6) the integrand `L_j(w(u))·w'(u)` vanishes at
//! both ends of `[0, 1]`, because `w'(0) = w'(1) = 0`. There the driver uses a second
//! ladder ([`Ladder::free_ends`]): Simpson's rule S3 ⊂ L4' ⊂ KL7 ⊂ KL13 ⊂ KL25. L4, KL7
//! and KL13 are the Gauss–Kronrod–Lobatto rules of W. Gander and W. Gautschi ("Adaptive
//! quadrature — revisited", BIT 40 (2000) 84–101), KL25 the Kronrod extension of KL13
//! (computed for this file); L4' is L4 with the centre node that S3 and KL7 share, at
//! weight 0. They are exact for polynomials of degree 3, 5, 9, 19 and 37, no weight
//! negative. Their end nodes carry a zero value, so they are left out, and the rules cost
//! 1, 3, 5, 11 and 23 evaluations where G3, K7, P15 and P31 cost 3, 7, 15 and 31
//! (docs/PERFORMANCE-14-ENDS.md). Rung `K7` is the first rule on both ladders: on this one
//! L4', its estimate `KRONROD_SAFETY · |L4 − S3|`, and a climb to KL7 costs the 2 nodes L4'
//! lacks, so an interval that needs KL7 pays its 5 evaluations, as it did when KL7 was the
//! first rule. (Simpson's rule is exact for `L_j` linear in `u`, the integrand `L_j·w'`
//! then a cubic: it is no crude partner, as the midpoint rule G1 was for G3.) An interval
//! heavy enough that L4 would hardly ever settle it starts at KL7 (`quadrature::weighted`).
//!
//! The Patterson tables below are the non-negative halves on `[-1, 1]`, computed for this
//! file with 80-digit arithmetic (the Stieltjes polynomial of each level as the
//! polynomial of degree `n + 1` orthogonal to every lower one under the weight of the
//! level's node polynomial; the weights as the interpolatory rule on all nodes) and
//! checked against Patterson's published nodes. The unit tests check every level's
//! exactness in f64.

// The tables are quoted to more digits than f64 holds.
#![allow(clippy::excessive_precision)]

use super::KronrodPair;
/// P15 on `[-1, 1]`, `x > 0` descending, then 0: node and weight.
const P15_HALF: [(f64, f64); 8] = [
    (0.993_831_963_212_755_022_208_5, 0.017_001_719_629_940_260_339_03),
    (0.960_491_268_708_020_3, 0.051_603_282_997_079_739_696_92),
    (0.888_459_232_872_256_998_890_4, 0.092_927_195_315_124_537_685_89),
    (0.774_596_669_241_483_4, 0.134_415_255_243_784_220_36),
    (0.621_102_946_737_226_402_940_7, 0.171_511_909_136_391_380_787_4),
    (0.434_243_749_346_802_6, 0.200_628_529_376_989_021_033_9),
    (0.223_386_686_428_966_881_628_2, 0.219_156_858_401_587_496_403_7),
    (0.0, 0.225_510_499_798_206_687_386_4),
];

/// P31 on `[-1, 1]`, `x > 0` descending, then 0: node and weight.
const P31_HALF: [(f64, f64); 16] = [
    (0.999_098_124_967_667_597_662_2, 0.002_544_780_791_561_874_415_403),
    (0.993_831_963_212_755_022_208_5, 0.008_434_565_739_321_106_246_315),
    (0.981_531_149_553_740_106_867_4, 0.016_446_049_854_387_810_933_79),
    (0.960_491_268_708_020_3, 0.025_807_598_096_176_653_564_65),
    (0.929_654_857_429_740_056_670_1, 0.035_957_103_307_129_322_096_78),
    (0.888_459_232_872_256_998_890_4, 0.046_462_893_261_757_986_541_4),
    (0.836_725_938_168_868_735_502_8, 0.056_979_509_494_123_357_412_2),
    (0.774_596_669_241_483_4, 0.067_207_754_295_990_703_540_4),
    (0.702_496_206_491_527_078_609_8, 0.076_879_620_499_003_531_042_71),
    (0.621_102_946_737_226_402_940_7, 0.085_755_920_049_990_351_154_19),
    (0.531_319_743_644_375_623_972_1, 0.093_627_109_981_264_473_616_66),
    (0.434_243_749_346_802_6, 0.100_314_278_611_795_578_771_3),
    (0.331_135_393_257_976_833_092_6, 0.105_669_893_580_234_809_743_8),
    (0.223_386_686_428_966_881_628_2, 0.109_578_421_055_924_638_236_7),
    (0.112_488_943_133_186_625_745_8, 0.111_956_873_020_953_456_880_1),
    (0.0, 0.112_755_256_720_768_691_607_1),
];

/// The Gauss–Kronrod–Lobatto rules of [`Ladder::free_ends`] on `[-1, 1]` without their end
/// nodes `±1` (module docs): the interior nodes `x ≥ 0` descending and their weights, as
/// Gander and Gautschi give them up to KL13, computed with 60-digit arithmetic (each
/// Kronrod extension as the roots of its Stieltjes polynomial, the polynomial of degree
/// `n + 1` orthogonal to every lower one under the weight of the level's node polynomial,
/// the ends included; the weights as the interpolatory rule on all nodes) and checked by
/// the unit tests. KL25's 12 added nodes are real, inside `(−1, 1)`, and all its weights
/// positive. The end weights left out are 1/6, 11/210, 0.015827191973480183 (KL13) and
/// 0.004787006574912509 (KL25).
const L4_HALF: [(f64, f64); 1] = [(0.447_213_595_499_957_939_281_834_7, 0.833_333_333_333_333_333_333_333_3)];
const KL7_HALF: [(f64, f64); 3] = [
    (0.816_496_580_927_726_032_732_428, 0.293_877_551_020_408_163_265_306_1),
    (0.447_213_595_499_957_939_281_834_7, 0.425_170_068_027_210_884_353_741_5),
    (0.0, 0.457_142_857_142_857_142_857_142_9),
];
const KL13_HALF: [(f64, f64); 6] = [
    (
        0.942_882_415_695_479_719_056_351_8,
        0.094_273_840_218_850_045_531_282_51,
    ),
    (0.816_496_580_927_726_032_732_428, 0.155_071_987_336_585_396_253_636),
    (0.641_853_342_345_781_305_781_235_5, 0.188_821_573_960_182_454_420_005_3),
    (0.447_213_595_499_957_939_281_834_7, 0.199_773_405_226_858_526_792_068),
    (0.236_383_199_662_149_880_282_223_8, 0.224_926_465_333_339_527_016_017_7),
    (0.0, 0.242_611_071_901_407_733_799_641),
];

const KL25_HALF: [(f64, f64); 12] = [
    (0.982_576_740_939_282_418_878_422, 0.029_007_536_218_645_716_703_866_79),
    (
        0.942_882_415_695_479_719_056_351_8,
        0.049_751_240_693_306_354_641_663_44,
    ),
    (
        0.885_025_020_653_933_766_762_513_3,
        0.064_591_711_064_571_719_187_952_27,
    ),
    (0.816_496_580_927_726_032_732_428, 0.071_855_106_984_634_290_574_120_23),
    (
        0.738_820_717_199_852_032_899_083_6,
        0.085_939_570_859_330_608_673_301_56,
    ),
    (0.641_853_342_345_781_305_781_235_5, 0.107_711_539_812_263_061_096_968_9),
    (0.526_963_739_081_422_176_922_691_5, 0.117_417_286_661_415_999_639_743_7),
    (
        0.447_213_595_499_957_939_281_834_7,
        0.034_869_544_438_240_289_504_078_76,
    ),
    (0.375_318_629_819_538_568_216_308_2, 0.125_454_397_308_670_289_179_412_1),
    (0.236_383_199_662_149_880_282_223_8, 0.145_233_249_055_623_009_530_551_7),
    (
        0.093_241_827_196_352_612_831_864_11,
        0.133_710_122_119_337_814_787_165_4,
    ),
    (0.0, 0.059_343_376_418_096_674_142_321_05),
];

/// One rung on `[0, 1]`: all its nodes (in the order its sum runs), its weights, and for
/// each node of the rung below where it sits among these.
#[derive(Clone, Debug)]
pub struct Level {
    pub nodes: Vec<f64>,
    pub weights: Vec<f64>,
    /// `below[j]`: the position here of node `j` of the level below (empty for G3).
    pub below: Vec<usize>,
}

/// The ladder: `levels[G3]`, then K7, P15 and `levels[P31]`.
#[derive(Clone, Debug)]
pub struct Ladder {
    pub levels: Vec<Level>,
}

/// The rungs of [`Ladder::levels`].
pub const G3: usize = 0;
/// The rung every interval starts with (G3/K7 is its estimate).
pub const K7: usize = 1;
pub const P15: usize = 2;
pub const P31: usize = 3;
/// The rungs of [`Ladder::free_ends`]: S3 is the estimate's partner of L4 (rung `K7`, the
/// first rule of an interval of moderate weight), then KL7, KL13 and KL25, the top.
pub const S3: usize = 0;
pub const L4: usize = 1;
pub const KL7: usize = 2;
pub const KL13: usize = 3;
pub const KL25: usize = 4;
// A fresh interval takes rung `K7` of its ladder: L4 on this one.
const _: () = assert!(L4 == K7);

impl Ladder {
    /// Built once for the whole process: the lit integral asks for it on every primary
    /// ray.
    pub fn shared() -> &'static Ladder {
        static RULES: std::sync::OnceLock<Ladder> = std::sync::OnceLock::new();
        RULES.get_or_init(Ladder::new)
    }

    fn new() -> Ladder {
        // K7 and G3 as `KronrodPair::gk7` has them (the same node bits, sums in the same
        // order: K7's value and estimate are those of the pair).
        let k7 = KronrodPair::gk7();
        let g3_at: Vec<usize> = (0..7).filter(|&i| k7.gauss[i] > 0.0).collect();
        let g3 = Level {
            nodes: g3_at.iter().map(|&i| k7.nodes[i]).collect(),
            weights: g3_at.iter().map(|&i| k7.gauss[i]).collect(),
            below: vec![],
        };
        let k7 = Level {
            nodes: k7.nodes.clone(),
            weights: k7.kronrod.clone(),
            below: g3_at,
        };
        let p15 = patterson(&k7, &P15_HALF);
        let p31 = patterson(&p15, &P31_HALF);
        let levels = vec![g3, k7, p15, p31];
        debug_assert_eq!(levels[P31].nodes.len(), 31);
        Ladder { levels }
    }

    /// The Lobatto ladder for intervals whose integrand vanishes at both ends (their end
    /// nodes left out): `levels[S3]` Simpson's rule, then L4 (with S3's node), KL7, KL13
    /// and KL25.
    pub fn free_ends() -> &'static Ladder {
        static RULES: std::sync::OnceLock<Ladder> = std::sync::OnceLock::new();
        RULES.get_or_init(|| {
            // Simpson's rule, its ends left out: 1/6, 4/6, 1/6 on [0, 1].
            let s3 = Level {
                nodes: vec![0.5],
                weights: vec![4.0 / 6.0],
                below: vec![],
            };
            // L4 with S3's node kept, at weight 0 (L4 is the interpolatory rule on these
            // nodes and the ends: its weight there vanishes), so that KL7, which holds both,
            // is one climb above.
            let l4 = symmetric(&L4_HALF, None);
            let l4 = Level {
                nodes: [&s3.nodes[..], &l4.nodes].concat(),
                weights: [&[0.0][..], &l4.weights].concat(),
                below: vec![0],
            };
            let k7 = symmetric(&KL7_HALF, Some(&l4));
            let k13 = symmetric(&KL13_HALF, Some(&k7));
            let k25 = symmetric(&KL25_HALF, Some(&k13));
            Ladder {
                levels: vec![s3, l4, k7, k13, k25],
            }
        })
    }

    /// The highest level.
    pub fn top(&self) -> usize {
        self.levels.len() - 1
    }
}

/// The symmetric rule of `half` on `[0, 1]`, with the nodes of `below` first (in their
/// order), then the added ones.
fn symmetric(half: &[(f64, f64)], below: Option<&Level>) -> Level {
    match below {
        Some(b) => patterson(b, half),
        None => {
            let all = whole_rule(half);
            Level {
                nodes: all.iter().map(|p| p.0).collect(),
                weights: all.iter().map(|p| p.1).collect(),
                below: vec![],
            }
        }
    }
}

/// The whole rule on `[0, 1]` of a symmetric rule's non-negative half on `[-1, 1]` (`x`
/// descending, the centre `x = 0` last where the rule has one), as
/// `KronrodPair::from_half` maps it: node and weight.
fn whole_rule(half: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut all = Vec::with_capacity(2 * half.len());
    for &(x, w) in half {
        all.push((0.5 * (1.0 - x), 0.5 * w));
    }
    for &(x, w) in half.iter().rev() {
        if x > 0.0 {
            all.push((0.5 * (1.0 + x), 0.5 * w));
        }
    }
    all
}

/// The Patterson level of `half` (a symmetric rule's non-negative half on `[-1, 1]`) on
/// `[0, 1]` above `below`, whose nodes it contains: those first, in their order, then the
/// added ones.
fn patterson(below: &Level, half: &[(f64, f64)]) -> Level {
    let all = whole_rule(half);
    let mut nodes = below.nodes.clone();
    nodes.extend(all.iter().map(|p| p.0).filter(|u| !below.nodes.contains(u)));
    assert_eq!(nodes.len(), all.len(), "a Patterson level contains the level below it");
    let weights = nodes
        .iter()
        .map(|&u| all.iter().find(|p| p.0 == u).expect("every node has its weight").1)
        .collect();
    Level {
        nodes,
        weights,
        below: (0..below.nodes.len()).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Σ w_i f(u_i)` for `f(u) = u^p` against `1/(p + 1)`.
    fn error(l: &Level, p: i32) -> f64 {
        let q: f64 = l.nodes.iter().zip(&l.weights).map(|(&u, &w)| w * u.powi(p)).sum();
        (q - 1.0 / (p + 1) as f64).abs()
    }

    #[test]
    fn each_level_keeps_the_nodes_below_and_is_exact_to_its_degree() {
        let r = Ladder::shared();
        let k7 = KronrodPair::gk7();
        assert_eq!(
            r.levels.iter().map(|l| l.nodes.len()).collect::<Vec<_>>(),
            [3, 7, 15, 31]
        );
        assert_eq!(r.levels[K7].nodes, k7.nodes, "K7's nodes, bit for bit");
        assert_eq!(r.levels[K7].weights, k7.kronrod);
        assert_eq!((r.levels[G3].nodes.len(), r.top()), (3, P31));
        assert_eq!(r.levels[P15].nodes.len(), 15);
        for (l, degree) in [5, 11, 23, 47].into_iter().enumerate() {
            let lv = &r.levels[l];
            assert_eq!(lv.nodes.len(), lv.weights.len());
            assert!(lv.weights.iter().all(|&x| x > 0.0), "positive weights (MODEL.md §5)");
            for p in 0..=degree {
                let e = error(lv, p);
                assert!(e < 1e-15, "level {l}: u^{p} off by {e}");
            }
            // One degree more is not exact: the table is this level, not a higher one
            // (P31's error on u^48 is below f64's reach).
            if l < P31 {
                assert!(error(lv, degree + 1) > 1e-17, "level {l}");
            }
            if l > 0 {
                let down = &r.levels[l - 1];
                assert_eq!(lv.below.len(), down.nodes.len());
                for (j, &at) in lv.below.iter().enumerate() {
                    assert_eq!(lv.nodes[at], down.nodes[j], "level {l} keeps node {j} of the one below");
                }
            }
            for (i, &u) in lv.nodes.iter().enumerate() {
                assert!(u > 0.0 && u < 1.0);
                assert!(lv.nodes[i + 1..].iter().all(|&v| v != u), "level {l}: node {u} twice");
            }
        }
    }

    /// `Σ w_i g(u_i)` for `g(u) = u^{p+1}(1 − u)`, which vanishes at both ends, against its
    /// integral `1/(p + 2) − 1/(p + 3)`.
    fn free_error(l: &Level, p: i32) -> f64 {
        let q: f64 = l
            .nodes
            .iter()
            .zip(&l.weights)
            .map(|(&u, &w)| w * u.powi(p + 1) * (1.0 - u))
            .sum();
        (q - (1.0 / (p + 2) as f64 - 1.0 / (p + 3) as f64)).abs()
    }

    #[test]
    fn the_lobatto_ladder_is_exact_to_its_degree_where_the_integrand_vanishes_at_the_ends() {
        let r = Ladder::free_ends();
        assert_eq!(
            r.levels.iter().map(|l| l.nodes.len()).collect::<Vec<_>>(),
            [1, 3, 5, 11, 23]
        );
        assert_eq!((r.top(), r.levels[S3].nodes[0]), (KL25, 0.5));
        // The end weights left out, on [-1, 1]: Simpson's 1/3, 1/6 (L4's, whose centre
        // weight is 0), 11/210, KL13's and KL25's.
        let ends = [
            1.0 / 3.0,
            1.0 / 6.0,
            11.0 / 210.0,
            0.015_827_191_973_480_183,
            0.004_787_006_574_912_509,
        ];
        for (l, end) in ends.into_iter().enumerate() {
            let sum: f64 = r.levels[l].weights.iter().sum();
            assert!((sum + end - 1.0).abs() < 1e-15, "level {l}: weights sum to {sum}");
        }
        assert_eq!(r.levels[L4].weights[0], 0.0, "L4 has no weight at the centre");
        for (l, degree) in [3, 5, 9, 19, 37].into_iter().enumerate() {
            let lv = &r.levels[l];
            // No weight negative (MODEL.md §5); only L4's centre weight is 0.
            assert!(lv.weights.iter().all(|&x| x >= 0.0), "level {l}: a negative weight");
            assert!(lv.weights.iter().filter(|&&x| x == 0.0).count() == (l == L4) as usize);
            // g of degree p + 2 ≤ degree is integrated exactly, one degree more is not.
            for p in 0..=degree - 2 {
                let e = free_error(lv, p);
                assert!(e < 1e-15, "level {l}: degree {} off by {e}", p + 2);
            }
            // (KL25's error one degree up is below f64's reach.)
            let beyond = free_error(lv, degree - 1);
            if l < KL25 {
                assert!(beyond > 1e-17, "level {l}: degree {} off by only {beyond}", degree + 1);
            }
            if l > S3 {
                let down = &r.levels[l - 1];
                assert_eq!(lv.below.len(), down.nodes.len());
                for (j, &at) in lv.below.iter().enumerate() {
                    assert_eq!(lv.nodes[at], down.nodes[j], "level {l} keeps node {j} of the one below");
                }
            }
            for (i, &u) in lv.nodes.iter().enumerate() {
                assert!(u > 0.0 && u < 1.0);
                assert!(lv.nodes[i + 1..].iter().all(|&v| v != u), "level {l}: node {u} twice");
            }
        }
    }
}
