//! The error bound of docs/MODEL.md §9 against the independent brute force: every pixel
//! of every scene here has its true error within its bound. Also the checks the bound
//! rests on: supersampling, opaque occluders and `S_opaque` under shadow, candidate
//! lists that overflow, the convexity bounds of MODEL.md §5 for every rule but Riemann,
//! and a golden image hash.

use kugel_shared::render::render_image;
use kugel_shared::scene::{Particle, Scene};
use kugel_shared::settings::{Accuracy, QuadratureMethod, RenderSettings};
use kugel_shared::PreparedScene;

use crate::common::*;

/// Every pixel of `p` (built from `sc`, possibly altered) against the brute force:
/// `|I − I_brute| ≤ bound + accuracy of the brute force`, and that accuracy ≤ 1e-8.
fn check_every_pixel(sc: &Scene, p: &PreparedScene, s: &RenderSettings, n: usize) {
    let (ps, lights, bg) = (&sc.particles, &sc.lights, sc.image.background);
    for j in 0..p.height {
        for i in 0..p.width {
            let ray = p.world_ray(i, j, 0, 0);
            let brute = brute_pixel_checked(ps, lights, ray.origin.to_array(), ray.dir.to_array(), bg, n, None);
            assert!(
                brute.accuracy < 1e-8,
                "pixel ({i}, {j}): brute force only good to {:e}",
                brute.accuracy
            );
            let got = pixel(p, s, i, j);
            let err = max_abs_diff(got.rgb, brute.rgb);
            assert!(
                err <= got.error + brute.accuracy,
                "pixel ({i}, {j}): {:?} vs brute force {:?}: error {err:e} above the bound {:e}",
                got.rgb,
                brute.rgb,
                got.error
            );
        }
    }
}

/// Shadows cast by an opaque occluder, and an opaque particle in the shadow of a
/// semi-transparent one (its `S_opaque` sees the light through it), lit by a point and
/// a directional light.
fn opaque_scene() -> Scene {
    scene(
        8,
        6,
        perspective([0.5, 0.8, 7.0], 40.0),
        [0.02, 0.04, 0.08],
        vec![
            directional([-0.4, -1.0, -0.3], [1.0, 0.9, 0.7]),
            point([2.5, 2.0, 2.0], [0.5, 0.7, 1.0]),
        ],
        vec![
            // Opaque ball, partly shadowed by the semi-transparent ball above it.
            particle([0.0, -0.3, 0.0], 0.9, [0.8, 0.3, 0.2], 1.0),
            particle([0.3, 1.1, 0.2], 0.5, [0.2, 0.7, 0.9], 0.8),
            // Opaque occluder casting a full shadow onto the gas below it.
            particle([-1.4, 1.2, 0.5], 0.35, [0.9, 0.9, 0.2], 1.0),
            particle([-1.6, -0.2, 0.8], 0.6, [0.3, 0.9, 0.4], 0.5),
        ],
    )
}

#[test]
fn every_pixel_of_the_general_scene_is_within_its_bound() {
    let sc = general_scene();
    let p = prepare(sc.clone());
    for s in [
        reference(),
        RenderSettings::default(),
        RenderSettings::default().with_accuracy(Accuracy::Preview),
    ] {
        check_every_pixel(&sc, &p, &s, 200);
    }
}

#[test]
fn opaque_occluders_and_s_opaque_under_shadow_match_the_brute_force() {
    let sc = opaque_scene();
    let p = prepare(sc.clone());
    check_every_pixel(&sc, &p, &reference(), 200);
    // With the grids off too: the tree's region queries and walks.
    let mut q = prepare(sc.clone());
    q.drop_light_grids();
    check_every_pixel(&sc, &q, &reference(), 200);
    // The closed form (no lights) with opaque particles: T(0, t_e)·C.
    let mut dark = sc;
    dark.lights.clear();
    check_every_pixel(&dark, &prepare(dark.clone()), &RenderSettings::default(), 4);
}

/// More spheres near the ray than a candidate list may hold, with the light grids off:
/// every secondary ray walks the tree, the tangencies are not break points, and the
/// bound rests on the Kronrod estimate and its safety factor.
#[test]
fn overflowing_candidate_lists_with_grids_off_stay_within_the_bound() {
    let mut next = lcg(0x9e37_79b9_7f4a_7c15u64);
    let ps: Vec<Particle> = (0..120)
        .map(|_| {
            let c = [next() * 2.4 - 1.2, next() * 2.4 - 1.2, next() * 2.4 - 1.2];
            particle(c, 0.12 + 0.15 * next(), [next(), next(), next()], 0.1 + 0.6 * next())
        })
        .collect();
    let sc = scene(
        3,
        2,
        perspective([0.2, 0.3, 6.0], 25.0),
        [0.0, 0.02, 0.05],
        vec![directional([-0.3, -1.0, -0.2], [1.0, 0.95, 0.9])],
        ps,
    );
    let mut p = prepare(sc.clone());
    p.drop_light_grids();
    let s = RenderSettings::default();
    let estimated = (0..2)
        .flat_map(|j| (0..3).map(move |i| (i, j)))
        .filter(|&(i, j)| pixel(&p, &s, i, j).estimated)
        .count();
    assert!(estimated > 0, "lit pixels' bounds rest on the estimate");
    check_every_pixel(&sc, &p, &s, 100);
}

/// `samples_per_axis = s`: sample `(a, b)` of pixel `(i, j)` at `x = i + (a + 0.5)/s`,
/// `y = j + (b + 0.5)/s` (MODEL.md §7), the pixel their mean. One sphere, no lights,
/// an orthographic camera on +z: the sample's chord is `2√(r² − x² − y²)`, by hand.
#[test]
fn samples_per_axis_places_samples_and_averages_them() {
    let (c, bg, r, theta) = ([0.9, 0.5, 0.2], [0.1, 0.2, 0.3], 1.0, 0.7);
    let (w, h, view) = (5u32, 3u32, 2.0);
    let mut sc = scene(
        w,
        h,
        orthographic(10.0, view),
        bg,
        vec![],
        vec![particle([0.0; 3], r, c, theta)],
    );
    let sigma = -(-theta).ln_1p() / (2.0 * r);
    for s in [1u32, 2, 3, 4] {
        sc.image.samples_per_axis = s;
        let p = prepare(sc.clone());
        let (hh, ww) = (view / 2.0, view / 2.0 * w as f64 / h as f64);
        for j in 0..h {
            for i in 0..w {
                let mut want = [0.0; 3];
                for b in 0..s {
                    for a in 0..s {
                        let x = i as f64 + (a as f64 + 0.5) / s as f64;
                        let y = j as f64 + (b as f64 + 0.5) / s as f64;
                        let (px, py) = ((2.0 * x / w as f64 - 1.0) * ww, (1.0 - 2.0 * y / h as f64) * hh);
                        let off2 = px * px + py * py;
                        let ell = if off2 < r * r { 2.0 * (r * r - off2).sqrt() } else { 0.0 };
                        let t = (-sigma * ell).exp();
                        for k in 0..3 {
                            want[k] += (bg[k] * t + c[k] * (1.0 - t)) / (s * s) as f64;
                        }
                    }
                }
                let got = pixel(&p, &RenderSettings::default(), i, j);
                let err = max_abs_diff(got.rgb, want);
                assert!(err < 1e-13, "s = {s}, pixel ({i}, {j}): {:?} vs {want:?}", got.rgb);
                assert!(
                    err <= got.error + 1e-15,
                    "s = {s}, pixel ({i}, {j}): {err:e} above {:e}",
                    got.error
                );
            }
        }
    }
}

fn lcg_scene(seed: u64, lights: usize) -> Scene {
    let mut next = lcg(seed);
    let ps = (0..6)
        .map(|_| {
            let o = match (next() * 4.0) as u32 {
                0 => 1.0,
                1 => 0.999_999,
                _ => 0.05 + 0.9 * next(),
            };
            particle(
                [next() * 3.0 - 1.5, next() * 3.0 - 1.5, next() * 3.0 - 1.5],
                0.2 + next(),
                [next(), next(), next()],
                o,
            )
        })
        .collect();
    let ls = (0..lights)
        .map(|k| {
            if k % 2 == 0 {
                directional([next() - 0.5, -1.0, next() - 0.5], [next(), next(), next()])
            } else {
                point(
                    [next() * 6.0 - 3.0, next() * 6.0 - 3.0, next() * 6.0 - 3.0],
                    [next(), next(), next()],
                )
            }
        })
        .collect();
    scene(
        6,
        5,
        perspective([0.2, -0.3, 7.0], 45.0),
        [next(), next(), next()],
        ls,
        ps,
    )
}

/// MODEL.md §5: every channel lies between the smallest and largest input, up to the
/// rounding its bound covers, for every rule with positive weights: auto, adaptive at
/// several tolerances, Gauss with 1 to 16 nodes.
#[test]
fn outputs_stay_within_the_input_bounds_for_every_rule_but_riemann() {
    let mut rules = vec![RenderSettings::default(), reference()];
    for tol in [1e-1, 1e-3] {
        rules.push(RenderSettings {
            quadrature: QuadratureMethod::Adaptive,
            tolerance: tol,
            ..RenderSettings::default()
        });
    }
    for n in [1, 2, 5, 16] {
        rules.push(with_method(QuadratureMethod::Gauss, n));
    }
    for seed in 1..6u64 {
        let sc = lcg_scene(seed, 1 + (seed % 3) as usize);
        let p = prepare(sc.clone());
        let (lo, hi) = (p.lo, p.hi);
        for s in &rules {
            for j in 0..5 {
                for i in 0..6 {
                    let px = pixel(&p, s, i, j);
                    for k in 0..3 {
                        assert!(
                            px.rgb[k] >= lo[k] - px.error && px.rgb[k] <= hi[k] + px.error,
                            "seed {seed}, {:?} {}: pixel ({i}, {j}) channel {k}: {} outside [{}, {}] ± {:e}",
                            s.quadrature,
                            s.quadrature_nodes,
                            px.rgb[k],
                            lo[k],
                            hi[k],
                            px.error
                        );
                    }
                }
            }
        }
    }
}

/// The seed's Riemann sum is not a convex combination (MODEL.md §5 exempts it): with 4
/// nodes and Θ = 0.999999 it leaves the bounds. Its error bound still binds.
#[test]
fn riemann_may_leave_the_bounds_but_its_bound_binds() {
    let lights = vec![directional([0.0, -1.0, 0.0], [1.0, 1.0, 1.0])];
    let ps = vec![particle([0.0; 3], 1.0, [1.0, 1.0, 1.0], 0.999_999)];
    let sc = scene(1, 1, orthographic(5.0, 0.01), [0.0; 3], lights.clone(), ps.clone());
    let p = prepare(sc);
    let got = pixel(&p, &with_method(QuadratureMethod::Riemann, 4), 0, 0);
    assert!(got.rgb[0] > 1.5, "the 4-node Riemann sum overshoots: {:?}", got.rgb);
    let ray = p.world_ray(0, 0, 0, 0);
    let brute = brute_pixel_checked(
        &ps,
        &lights,
        ray.origin.to_array(),
        ray.dir.to_array(),
        [0.0; 3],
        50,
        None,
    );
    let err = max_abs_diff(got.rgb, brute.rgb);
    assert!(
        err <= got.error + brute.accuracy,
        "error {err:e} above the bound {:e}",
        got.error
    );
    assert!(!got.estimated, "Riemann's bound is the proven one");
}

/// The image bits of a fixed scene, checked in: a change of any pixel's bits across
/// versions (a new rounding, a reordered sum) shows here and must be a deliberate one.
/// Update the hash only with a note of what changed and why.
#[test]
fn golden_image_hash() {
    let sc = crate::determinism::cloud_scene(24, 16);
    let img = render_image(&prepare(sc), &RenderSettings::default(), 8);
    assert_eq!(img.hash().to_hex().as_str(), GOLDEN, "the image bits changed");
}

// 2026-12-17, last: geometry::chord_hit takes the end points as −b ∓ h, where the nearer
// one was Haines's c/q (docs/MODEL.md §9.1): end points move by a few u. The batched
// secondary rays of model::batch give each ray's bits and change nothing here.
// 2026-12-17, later still: geometry::chord_hit takes the discriminant as r·r − |l|² and
// the roots' product as |o − M|² − r·r, from squared lengths (docs/MODEL.md §9.1), where
// it took (r − |l|)(r + |l|) and (|o − M| − r)(|o − M| + r) from square roots: every
// chord's end points move by a few u.
// 2026-12-17, later: a piece's Θ from model::opacity (within 2.4u absolute, where expm1
// was within 2u·Θ) and the candidate lists ordered by entry key: the same bits here (the
// radiance moves by a few u, which the f32 output absorbs), though larger images change.
// 2026-12-17: the lit integral climbs G3/K7 → P15 → P31 on an interval before it bisects
// (quadrature::nested, docs/MODEL.md §9.8), where it bisected with G7/K15 after G3/K7.
// 2026-12-17 (fourth session): a sub-interval between two smoothed break points climbs the
// Gauss–Kronrod–Lobatto rules L4/KL7 → KL13 (quadrature::nested::Ladder::free_ends,
// docs/MODEL.md §9.8), whose end nodes need no evaluation, where it climbed G3/K7 → P15 →
// P31: other nodes, other values within the bound.
// 2026-12-17 (fourth session, later): the weighted rule smooths a piece's own ends too, so
// every first pass takes the Lobatto rules, and their ladder goes on to KL25: other nodes.
// Then lists with an opaque sphere were kept to the Gauss rules and unsmoothed piece ends,
// as before this session (L_j jumps where two opaque entries cross; tests/tests/lit.rs).
// 2026-12-17 (fifth session): the Lobatto ladder starts with S3/L4 (3 evaluations) below
// KL7, except where a sub-interval is heavy (quadrature::weighted::HEAVY_SHARE), and KL7's
// sum runs over its nodes in a new order (S3's first): other values within the bound.
const GOLDEN: &str = "d2d01aaed07a8a330fea339d9e1f8047e3ac685be0a5ba10305d22566e171bb5";
