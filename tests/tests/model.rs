//! The optical model against hand-computed closed forms and a brute-force integration.

use kugel_shared::settings::{FrontK, QuadratureMethod, RenderSettings};

use crate::common::*;

/// One sphere, no lights: `L = B·T + C·Θ(ℓ)` with `Θ(ℓ) = 1 − exp(−σℓ)` (seed eq. 7).
#[test]
fn one_sphere_closed_form_eq7() {
    let (c, b) = ([0.9, 0.3, 0.1], [0.1, 0.2, 0.4]);
    let p = prepare(scene(
        9,
        9,
        orthographic(10.0, 2.4),
        b,
        vec![],
        vec![particle([0.0; 3], 1.0, c, 0.5)],
    ));
    let sigma = -(-0.5f64).ln_1p() / 2.0;
    for j in 0..9 {
        for i in 0..9 {
            let ray = p.world_ray(i, j, 0, 0);
            let off2 = ray.origin.x * ray.origin.x + ray.origin.y * ray.origin.y;
            let ell = if off2 < 1.0 { 2.0 * (1.0 - off2).sqrt() } else { 0.0 };
            let theta = 1.0 - (-sigma * ell).exp();
            let want = [0, 1, 2].map(|k| b[k] * (1.0 - theta) + c[k] * theta);
            let got = pixel(&p, &RenderSettings::default(), i, j);
            assert!(
                max_abs_diff(got.rgb, want) < 1e-14,
                "pixel ({i}, {j}): {:?} vs {want:?}",
                got.rgb
            );
            assert!((1.0 - got.transmittance - theta).abs() < 1e-14);
            // No quadrature, but rounding: a bound that is never a bare 0, proven, tiny.
            let err = max_abs_diff(got.rgb, want);
            assert!(
                got.error > 0.0 && got.error < 1e-13,
                "closed-form bound {:e}",
                got.error
            );
            assert!(
                err <= got.error,
                "pixel ({i}, {j}): error {err:e} above the bound {:e}",
                got.error
            );
            assert!(!got.estimated, "the closed form's bound is proven");
        }
    }
    // The centre ray sees Θ_max exactly.
    let centre = pixel(&p, &RenderSettings::default(), 4, 4);
    assert!((1.0 - centre.transmittance - 0.5).abs() < 1e-15);
}

/// Light travelling along the view direction: the secondary ray from depth `z` runs
/// back to the entry point, so `S = E e^{−σz} + C (1 − e^{−σz})` and
/// `I = B e^{−σℓ} + E (1 − e^{−2σℓ})/2 + C [(1 − e^{−σℓ}) − (1 − e^{−2σℓ})/2]`.
pub fn backlit_closed_form(sigma: f64, ell: f64, b: f64, e: f64, c: f64) -> f64 {
    let t1 = -(-sigma * ell).exp_m1();
    let t2 = -(-2.0 * sigma * ell).exp_m1();
    b * (1.0 - t1) + e * t2 / 2.0 + c * (t1 - t2 / 2.0)
}

/// Checks every pixel of a one-sphere scene lit from behind the camera against the
/// closed form; `radius`, `offset` and `opacity` vary.
pub fn check_backlit(radius: f64, offset: f64, opacity: f64, tol: f64) {
    let (b, e, c) = ([0.05, 0.1, 0.2], [1.0, 0.9, 0.8], [0.2, 0.6, 0.9]);
    let mut cam = orthographic(offset + 10.0 * radius, 2.4 * radius);
    cam.eye = [offset, offset, offset + 10.0 * radius];
    cam.look_at = [offset, offset, offset];
    let p = prepare(scene(
        7,
        5,
        cam,
        b,
        vec![directional([0.0, 0.0, -1.0], e)],
        vec![particle([offset; 3], radius, c, opacity)],
    ));
    let sigma = -(-opacity).ln_1p() / (2.0 * radius);
    let s = reference();
    for j in 0..5 {
        for i in 0..7 {
            let ray = p.world_ray(i, j, 0, 0);
            let (dx, dy) = ((ray.origin.x - offset) / radius, (ray.origin.y - offset) / radius);
            let off2 = dx * dx + dy * dy;
            let ell = if off2 < 1.0 {
                2.0 * radius * (1.0 - off2).sqrt()
            } else {
                0.0
            };
            let want: [f64; 3] = if opacity == 1.0 && ell > 0.0 {
                [0, 1, 2].map(|k| (e[k] + c[k]) / 2.0)
            } else {
                [0, 1, 2].map(|k| backlit_closed_form(sigma, ell, b[k], e[k], c[k]))
            };
            let got = pixel(&p, &s, i, j);
            let err = max_abs_diff(got.rgb, want);
            assert!(
                err <= tol,
                "r {radius} offset {offset} Θ {opacity}, pixel ({i}, {j}): {:?} vs {want:?} (err {err:e})",
                got.rgb
            );
            assert!(
                got.error <= 1e-6,
                "reported bound {:e} above the reference target",
                got.error
            );
            assert!(
                // The closed form here is itself computed in f64: a few 1e-16.
                err <= got.error + 1e-15,
                "pixel ({i}, {j}): true error {err:e} above the reported bound {:e}",
                got.error
            );
        }
    }
}

#[test]
fn backlit_sphere_matches_closed_form_at_reference() {
    for opacity in [0.01, 0.5, 0.9, 0.999] {
        check_backlit(1.0, 0.0, opacity, 1e-6);
    }
}

/// `Θ = 1`: the limit of MODEL.md §5. Light along the view ray: `μ_j = μ_v`, so every
/// lit pixel is `(E + C)/2`; no lights: `T·C`.
#[test]
fn opaque_limit_hand_values() {
    check_backlit(1.0, 0.0, 1.0, 1e-15);
    let c = [0.3, 0.5, 0.7];
    let p = prepare(scene(
        3,
        3,
        orthographic(5.0, 2.4),
        [1.0; 3],
        vec![],
        vec![particle([0.0; 3], 1.0, c, 1.0)],
    ));
    let px = pixel(&p, &RenderSettings::default(), 1, 1);
    assert_eq!(px.rgb, c);
    assert_eq!(px.transmittance, 0.0);
}

/// Light from the side of an opaque ball: at the centre pixel `μ_v = 1` and for a light
/// travelling along −x, `μ_j = ℓ·n = 0` (grazing), so `S = C`; light at 60° gives
/// `μ_j = cos 30°`... here the exact weights are checked against MODEL.md §5's formula.
#[test]
fn opaque_limit_weights() {
    let (c, e) = ([0.2, 0.4, 0.6], [1.0, 1.0, 1.0]);
    // Light travelling in direction ω = (−sin a, 0, −cos a): towards the light is
    // ℓ = (sin a, 0, cos a), the normal at the centre entry is n = +z: μ_j = cos a.
    for a in [0.0f64, 0.3, 1.0, 1.5] {
        let dir = [-a.sin(), 0.0, -a.cos()];
        let p = prepare(scene(
            1,
            1,
            orthographic(5.0, 0.01),
            [0.0; 3],
            vec![directional(dir, e)],
            vec![particle([0.0; 3], 1.0, c, 1.0)],
        ));
        let (mu_j, mu_v) = (a.cos(), 1.0);
        let want = [0, 1, 2].map(|k| mu_j / (mu_j + mu_v) * e[k] + mu_v / (mu_j + mu_v) * c[k]);
        let got = pixel(&p, &RenderSettings::default(), 0, 0);
        assert!(
            max_abs_diff(got.rgb, want) < 1e-12,
            "a = {a}: {:?} vs {want:?}",
            got.rgb
        );
    }
}

#[test]
fn reference_agrees_with_brute_force_and_bounds_its_error() {
    check_general_scene_against_brute_force(prepare(general_scene()));
}

/// The same without the light grids: every secondary ray walks the tree or uses the
/// tree's region query (what scenes too large for a grid do, `lightgrid.rs`).
#[test]
fn tree_fallback_agrees_with_brute_force_and_bounds_its_error() {
    let mut p = prepare(general_scene());
    assert!(
        p.light_grids().iter().all(|g| g.is_some()),
        "the small scene has its grids"
    );
    p.drop_light_grids();
    check_general_scene_against_brute_force(p);
}

fn check_general_scene_against_brute_force(p: kugel_shared::PreparedScene) {
    let sc = general_scene();
    let (ps, lights, bg) = (sc.particles.clone(), sc.lights.clone(), sc.image.background);
    let s = reference();
    for (i, j) in [(2, 2), (3, 3), (4, 2), (5, 3), (3, 1), (4, 4), (1, 3)] {
        let ray = p.world_ray(i, j, 0, 0);
        let brute = brute_pixel_checked(&ps, &lights, ray.origin.to_array(), ray.dir.to_array(), bg, 50, None);
        assert!(
            brute.accuracy < 1e-8,
            "pixel ({i}, {j}): the brute force is only good to {:e}",
            brute.accuracy
        );
        let got = pixel(&p, &s, i, j);
        let err = max_abs_diff(got.rgb, brute.rgb);
        assert!(
            err < 1e-6,
            "pixel ({i}, {j}): {:?} vs brute force {:?}: {err:e}",
            got.rgb,
            brute.rgb
        );
        assert!(
            err <= got.error + brute.accuracy,
            "pixel ({i}, {j}): error {err:e} above the reported bound {:e}",
            got.error
        );
    }
}

/// Gauss and Riemann errors fall as the nodes grow, measured against the independent
/// brute force (not against the renderer itself); adaptive meets each tolerance.
#[test]
fn quadrature_error_falls_as_nodes_grow() {
    let sc = general_scene();
    let (ps, lights, bg) = (sc.particles.clone(), sc.lights.clone(), sc.image.background);
    let p = prepare(sc);
    let (i, j) = (3, 3);
    let ray = p.world_ray(i, j, 0, 0);
    let brute = brute_pixel_checked(&ps, &lights, ray.origin.to_array(), ray.dir.to_array(), bg, 50, None);
    assert!(brute.accuracy < 1e-8, "brute force accuracy {:e}", brute.accuracy);
    let exact = brute.rgb;
    let errs = |m: QuadratureMethod, ns: &[u32]| -> Vec<f64> {
        ns.iter()
            .map(|&n| {
                let px = pixel(&p, &with_method(m, n), i, j);
                let e = max_abs_diff(px.rgb, exact);
                assert!(
                    e <= px.error + brute.accuracy,
                    "{m:?} {n}: error {e:e} above bound {:e}",
                    px.error
                );
                e
            })
            .collect()
    };
    let g = errs(QuadratureMethod::Gauss, &[1, 2, 4, 8, 16]);
    let r = errs(QuadratureMethod::Riemann, &[4, 16, 64, 256]);
    assert!(g[4] < g[0] / 100.0 && g[3] < g[1], "Gauss errors {g:?}");
    assert!(g[4] < 1e-5, "16-node Gauss should be close: {g:?}");
    for w in r.windows(2) {
        assert!(w[1] < w[0], "Riemann errors must fall: {r:?}");
    }
    let adaptive: Vec<f64> = [1e-2, 1e-4, 1e-6]
        .iter()
        .map(|&tol| {
            let s = RenderSettings {
                quadrature: QuadratureMethod::Adaptive,
                tolerance: tol,
                ..RenderSettings::default()
            };
            let px = pixel(&p, &s, i, j);
            let e = max_abs_diff(px.rgb, exact);
            assert!(
                e <= px.error + brute.accuracy,
                "tolerance {tol}: error {e:e} above bound {:e}",
                px.error
            );
            assert!(e <= tol, "tolerance {tol}: error {e:e}");
            e
        })
        .collect();
    assert!(adaptive[2] <= adaptive[0], "{adaptive:?}");
    assert!(
        adaptive[2] > 0.0 && adaptive[2] < 1e-6,
        "reference is within 1e-6: {adaptive:?}"
    );
}

/// `front_k = 0` is the simple model everywhere: the same as rendering without lights.
#[test]
fn front_k_zero_is_the_simple_model() {
    let sc = general_scene();
    let mut dark = sc.clone();
    dark.lights.clear();
    let (lit, dark) = (prepare(sc), prepare(dark));
    let k0 = RenderSettings {
        front_k: FrontK::First(0),
        ..RenderSettings::default()
    };
    for (i, j) in [(2, 2), (4, 3), (0, 0)] {
        assert_eq!(
            pixel(&lit, &k0, i, j).rgb,
            pixel(&dark, &RenderSettings::default(), i, j).rgb
        );
    }
}

/// Each k of the seed's front-k approximation agrees with the brute force given the ranking of MODEL.md §4 (entry `t`,
/// unclipped, ties by index) computed here independently.
#[test]
fn front_k_ranks_by_entry_and_matches_brute_force() {
    let sc = general_scene();
    let (ps, lights, bg) = (sc.particles.clone(), sc.lights.clone(), sc.image.background);
    let p = prepare(sc);
    let mut tested = 0;
    for (i, j) in [(3, 3), (4, 2), (2, 2)] {
        let ray = p.world_ray(i, j, 0, 0);
        let (o, d) = (ray.origin.to_array(), ray.dir.to_array());
        // The chords this ray crosses, by (entry, index).
        let mut hits: Vec<(f64, usize)> = ps
            .iter()
            .enumerate()
            .filter_map(|(k, q)| {
                let f = [o[0] - q.center[0], o[1] - q.center[1], o[2] - q.center[2]];
                let b = f[0] * d[0] + f[1] * d[1] + f[2] * d[2];
                let disc = b * b - (f[0] * f[0] + f[1] * f[1] + f[2] * f[2] - q.radius * q.radius);
                (disc > 0.0 && -b + disc.sqrt() > 0.0).then(|| (-b - disc.sqrt(), k))
            })
            .collect();
        hits.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let exact = pixel(&p, &reference(), i, j).rgb;
        for k in 0..=hits.len() {
            let mut ext = vec![false; ps.len()];
            for h in hits.iter().take(k) {
                ext[h.1] = true;
            }
            let s = RenderSettings {
                front_k: FrontK::First(k as u64),
                ..reference()
            };
            let got = pixel(&p, &s, i, j);
            let brute = brute_pixel_checked(&ps, &lights, o, d, bg, 50, Some(&ext));
            let err = max_abs_diff(got.rgb, brute.rgb);
            assert!(
                err <= got.error + brute.accuracy && err < 2e-6,
                "pixel ({i}, {j}), k = {k}: {:?} vs brute force {:?} ({err:e}, bound {:e})",
                got.rgb,
                brute.rgb,
                got.error
            );
            let to_exact = max_abs_diff(got.rgb, exact);
            if k == hits.len() {
                assert_eq!(to_exact, 0.0, "k = hits is the exact model, bit for bit");
            }
            tested += (k > 0 && k < hits.len()) as usize;
        }
    }
    assert!(tested > 0, "some ray crosses two or more particles");
}

/// The tie rule of MODEL.md §4: two particles entered at the same `t` (same centre and
/// radius) rank by input index, so `front_k = 1` extends the first of them only.
#[test]
fn front_k_ties_go_to_the_lower_index() {
    let lights = vec![directional([0.3, -1.0, -0.5], [1.0, 1.0, 1.0])];
    let ps = vec![
        particle([0.0; 3], 1.0, [0.9, 0.1, 0.1], 0.6),
        particle([0.0; 3], 1.0, [0.1, 0.1, 0.9], 0.6),
        particle([0.0, 1.6, -0.5], 0.6, [0.5, 0.5, 0.5], 0.9),
    ];
    let sc = scene(1, 1, orthographic(5.0, 0.01), [0.0; 3], lights.clone(), ps.clone());
    let p = prepare(sc);
    let s = RenderSettings {
        front_k: FrontK::First(1),
        ..reference()
    };
    let got = pixel(&p, &s, 0, 0);
    let ray = p.world_ray(0, 0, 0, 0);
    let (o, d) = (ray.origin.to_array(), ray.dir.to_array());
    let first = brute_pixel_checked(&ps, &lights, o, d, [0.0; 3], 50, Some(&[true, false, false]));
    let second = brute_pixel_checked(&ps, &lights, o, d, [0.0; 3], 50, Some(&[false, true, false]));
    let (e1, e2) = (max_abs_diff(got.rgb, first.rgb), max_abs_diff(got.rgb, second.rgb));
    assert!(
        e1 <= got.error + first.accuracy,
        "lower index extended: {e1:e} (bound {:e})",
        got.error
    );
    assert!(e2 > 1e-3, "the two choices differ visibly here: {e2:e}");
}
