//! The hard cases: extreme opacities and sizes, far-away coordinates, tangent rays,
//! many coincident particles, cameras and lights inside particles, many lights.

use glam::DVec3;
use kugel_shared::model::LightCandidates;
use kugel_shared::render::render_image;
use kugel_shared::settings::RenderSettings;

use crate::common::*;
use crate::model::{backlit_closed_form, check_backlit};

#[test]
fn nearly_opaque_is_stable_and_not_the_limit() {
    // Θ = 1 − 1e-12: σr ≈ 13.8, the exact model is still visibly different from the
    // limit (MODEL.md §5), and the quadrature must stay accurate.
    check_backlit(1.0, 0.0, 1.0 - 1e-12, 1e-6);
    // The renderer's image at Θ = 1 − 1e-12 against its image of the limit Θ = 1: near
    // the rim the layer is thin and the two differ visibly; through the centre they agree.
    let img = |opacity: f64, x: f64| {
        let mut cam = orthographic(10.0, 0.001);
        cam.eye[0] = x;
        cam.look_at[0] = x;
        let p = prepare(scene(
            1,
            1,
            cam,
            [0.05; 3],
            vec![directional([0.0, 0.0, -1.0], [1.0, 0.9, 0.8])],
            vec![particle([0.0; 3], 1.0, [0.2, 0.6, 0.9], opacity)],
        ));
        pixel(&p, &reference(), 0, 0).rgb
    };
    // At x = 0.999 the chord is 0.089 long: σℓ ≈ 1.2, a thin layer.
    let rim = max_abs_diff(img(1.0 - 1e-12, 0.999), img(1.0, 0.999));
    assert!(rim > 1e-3, "the exact model near the rim is not the limit: {rim:e}");
    let centre = max_abs_diff(img(1.0 - 1e-12, 0.0), img(1.0, 0.0));
    assert!(
        centre < rim,
        "through the centre the layer is thick: {centre:e} vs {rim:e}"
    );
}

#[test]
fn nearly_transparent_changes_almost_nothing() {
    check_backlit(1.0, 0.0, 1e-300, 1e-6);
}

#[test]
fn tiny_and_huge_radii() {
    check_backlit(1e-6, 0.0, 0.5, 1e-6);
    check_backlit(1e6, 0.0, 0.5, 1e-6);
}

#[test]
fn coordinates_far_from_the_origin() {
    check_backlit(1.0, 1e6, 0.5, 1e-6);
    check_backlit(1.0, 1e6, 1.0, 1e-12);
}

#[test]
fn tangent_ray_sees_nothing() {
    // The 1×1 orthographic image's only ray runs along x = 0, y = 0: tangent to the
    // sphere of radius 1 at (1, 0, 0).
    let bg = [0.25, 0.5, 0.75];
    let p = prepare(scene(
        1,
        1,
        orthographic(5.0, 1.0),
        bg,
        vec![directional([0.0, -1.0, 0.0], [1.0; 3])],
        vec![particle([1.0, 0.0, 0.0], 1.0, [1.0, 0.0, 0.0], 0.9)],
    ));
    let px = pixel(&p, &RenderSettings::default(), 0, 0);
    assert_eq!(px.rgb, bg);
    assert_eq!(px.transmittance, 1.0);
}

#[test]
fn ten_thousand_particles_at_one_centre() {
    // 10,000 equal spheres at one centre are one sphere with σ = 10,000 σ_1.
    let (n, o1, c) = (10_000, 0.001, [0.8, 0.4, 0.2]);
    let ps = vec![particle([0.0; 3], 1.0, c, o1); n];
    let sigma = n as f64 * -(-o1).ln_1p() / 2.0;
    let (b, e) = ([0.1; 3], [1.0, 0.9, 0.8]);
    let p = prepare(scene(
        1,
        1,
        orthographic(10.0, 0.01),
        b,
        vec![directional([0.0, 0.0, -1.0], e)],
        ps,
    ));
    let got = pixel(&p, &reference(), 0, 0);
    let want = [0, 1, 2].map(|k| backlit_closed_form(sigma, 2.0, b[k], e[k], c[k]));
    assert!(max_abs_diff(got.rgb, want) < 1e-6, "{:?} vs {want:?}", got.rgb);
}

#[test]
fn camera_inside_a_particle() {
    let (b, c) = ([0.2, 0.3, 0.4], [0.9, 0.1, 0.5]);
    let sigma = -(-0.6f64).ln_1p() / 4.0;
    let mut cam = perspective([0.0, 0.0, 0.0], 120.0);
    cam.look_at = [0.3, -0.2, -1.0];
    let p = prepare(scene(
        5,
        4,
        cam.clone(),
        b,
        vec![],
        vec![particle([0.0; 3], 2.0, c, 0.6)],
    ));
    // Every direction crosses radius 2 from the centre.
    let t = (-sigma * 2.0).exp();
    for (i, j) in [(0, 0), (2, 2), (4, 3)] {
        let px = pixel(&p, &RenderSettings::default(), i, j);
        let want = [0, 1, 2].map(|k| b[k] * t + c[k] * (1.0 - t));
        assert!(max_abs_diff(px.rgb, want) < 1e-14, "{:?} vs {want:?}", px.rgb);
    }
    // Inside an opaque particle the camera sees its colour, with lights or without.
    let q = prepare(scene(
        2,
        2,
        cam,
        b,
        vec![directional([0.0, -1.0, 0.0], [1.0; 3])],
        vec![particle([0.0; 3], 2.0, c, 1.0)],
    ));
    assert_eq!(pixel(&q, &RenderSettings::default(), 1, 1).rgb, c);
}

#[test]
fn point_light_inside_a_particle_and_at_a_sample_point() {
    let sc = scene(
        5,
        5,
        perspective([0.0, 0.0, 6.0], 30.0),
        [0.0; 3],
        vec![point([0.0, 0.0, 0.0], [1.0, 0.8, 0.6])],
        vec![
            particle([0.0; 3], 1.0, [0.2, 0.4, 0.9], 0.7),
            particle([0.5, 0.3, 0.0], 0.6, [0.9, 0.4, 0.1], 0.4),
        ],
    );
    let (ps, lights) = (sc.particles.clone(), sc.lights.clone());
    let p = prepare(sc);
    // The centre pixel's ray passes through the light itself.
    for j in 0..5 {
        for i in 0..5 {
            let ray = p.world_ray(i, j, 0, 0);
            let brute = brute_pixel_checked(
                &ps,
                &lights,
                ray.origin.to_array(),
                ray.dir.to_array(),
                [0.0; 3],
                50,
                None,
            );
            assert!(
                brute.accuracy < 1e-8,
                "pixel ({i}, {j}): brute force good to {:e}",
                brute.accuracy
            );
            let got = pixel(&p, &reference(), i, j);
            let err = max_abs_diff(got.rgb, brute.rgb);
            assert!(
                err <= got.error + brute.accuracy,
                "pixel ({i}, {j}): error {err:e} above the bound {:e}",
                got.error
            );
            assert!(err < 1e-6, "pixel ({i}, {j}): {:?} vs {:?}", got.rgb, brute.rgb);
        }
    }
    // At the light's own position the source is the light's intensity (MODEL.md §3).
    let src = p.source_scene();
    let mut scratch = Default::default();
    let (s, _) = src.source(DVec3::ZERO, 0.0, &[LightCandidates::default()], &mut scratch);
    assert_eq!(s, [1.0, 0.8, 0.6]);
}

#[test]
fn a_thousand_lights() {
    let lights: Vec<_> = (0..1000)
        .map(|k| {
            let a = k as f64 * 2.399_963; // golden angle
            let z = 1.0 - 2.0 * (k as f64 + 0.5) / 1000.0;
            let r = (1.0 - z * z).sqrt();
            let pos = [4.0 * r * a.cos(), 4.0 * z, 4.0 * r * a.sin()];
            point(pos, [(k % 7) as f64 / 6.0, 0.5, 1.0 - (k % 5) as f64 / 4.0])
        })
        .collect();
    let ps = vec![
        particle([0.0; 3], 1.0, [0.9, 0.3, 0.2], 0.6),
        particle([0.7, 0.5, 0.5], 0.5, [0.2, 0.9, 0.2], 0.8),
    ];
    let sc = scene(
        3,
        3,
        perspective([0.0, 0.0, 6.0], 30.0),
        [0.0; 3],
        lights.clone(),
        ps.clone(),
    );
    let p = prepare(sc);
    let ray = p.world_ray(1, 1, 0, 0);
    let brute = brute_pixel_checked(
        &ps,
        &lights,
        ray.origin.to_array(),
        ray.dir.to_array(),
        [0.0; 3],
        4,
        None,
    );
    assert!(brute.accuracy < 1e-5, "brute force good to {:e}", brute.accuracy);
    let got = pixel(&p, &RenderSettings::default(), 1, 1);
    let err = max_abs_diff(got.rgb, brute.rgb);
    assert!(err < 1e-4, "{:?} vs {:?}", got.rgb, brute.rgb);
    assert!(
        err <= got.error + brute.accuracy,
        "error {err:e} above the bound {:e}",
        got.error
    );
}

#[test]
fn one_by_one_and_non_square_images() {
    let c = [0.5, 0.6, 0.7];
    let one = prepare(scene(
        1,
        1,
        orthographic(5.0, 4.0),
        [0.0; 3],
        vec![],
        vec![particle([0.0; 3], 1.0, c, 0.5)],
    ));
    let img = render_image(&one, &RenderSettings::default(), 32);
    assert_eq!((img.width, img.height, img.pixels.len()), (1, 1, 1));
    assert!(
        (img.pixels[0].rgba[3] - 0.5).abs() < 1e-7,
        "the only ray passes through the centre"
    );
    // 9 × 3 in a view 2 tall and 6 wide: samples 2/3 apart in x and in y. A sphere of
    // radius 0.9 covers the centre and its four neighbours, not the diagonals (0.943).
    let wide = prepare(scene(
        9,
        3,
        orthographic(5.0, 2.0),
        [0.0; 3],
        vec![],
        vec![particle([0.0; 3], 0.9, c, 0.5)],
    ));
    let img = render_image(&wide, &RenderSettings::default(), 4);
    let covered: Vec<usize> = img
        .pixels
        .iter()
        .enumerate()
        .filter(|(_, p)| p.rgba[3] > 0.0)
        .map(|(k, _)| k)
        .collect();
    assert_eq!(
        covered,
        vec![4, 12, 13, 14, 22],
        "alpha row by row: {:?}",
        img.pixels.iter().map(|p| p.rgba[3]).collect::<Vec<_>>()
    );
}

/// Issue 9's geometry: a sphere of radius 1e-6 seen from an orthographic eye 1e5 and 3e6
/// away, closed form and lit, on the view axis and obliquely. The chord's end points near
/// the eye's distance are known only to about `u·distance` (4.7e-10 at 3e6), a large part
/// of a 2e-6 chord; the half-length from the discriminant and the ray rebased at the
/// sphere keep its digits (docs/MODEL.md §9.1), and every pixel's bound covers what is
/// left, grazing pixels included. On an axis the eye's and the direction's rounding run
/// along the ray and cost nothing: the value is that of a near eye to the last digits and
/// so is the bound. Obliquely the computed ray may really lie `~u·distance` sideways of
/// the real one, and the bound says so.
///
/// The expected value is computed from the real ray, whose offset from the centre is
/// the pixel's image-plane position `(p_x, p_y)` (the eye looks at the centre).
#[test]
fn a_tiny_sphere_far_from_the_eye_keeps_its_chord() {
    let (r, theta) = (1e-6, 0.5_f64);
    let (b, e, c) = ([0.05, 0.1, 0.2], [1.0, 0.9, 0.8], [0.2, 0.6, 0.9]);
    let sigma = -(-theta).ln_1p() / (2.0 * r);
    let (w, h) = (31u32, 23u32);
    let view = 2.4 * r;
    let (half_h, half_w) = (view / 2.0, view / 2.0 * w as f64 / h as f64);
    for (axis, toward) in [(true, [0.0, 0.0, 1.0_f64]), (false, [1.0, 2.0, 2.0])] {
        for distance in [1e5, 3e6] {
            for lit in [false, true] {
                let n = (toward[0] * toward[0] + toward[1] * toward[1] + toward[2] * toward[2]).sqrt();
                let eye = toward.map(|x| x / n * distance);
                let mut cam = orthographic(distance, view);
                cam.eye = eye;
                cam.up = if axis { [0.0, 1.0, 0.0] } else { [0.0, 0.0, 1.0] };
                // Light along the view direction: the backlit closed form.
                let lights = if lit {
                    vec![directional(eye.map(|x| -x), e)]
                } else {
                    vec![]
                };
                let p = prepare(scene(w, h, cam, b, lights, vec![particle([0.0; 3], r, c, theta)]));
                let s = reference();
                for j in 0..h {
                    for i in 0..w {
                        let px = (2.0 * (i as f64 + 0.5) / w as f64 - 1.0) * half_w / r;
                        let py = (1.0 - 2.0 * (j as f64 + 0.5) / h as f64) * half_h / r;
                        let inside = px.mul_add(-px, py.mul_add(-py, 1.0));
                        let ell = if inside > 0.0 { 2.0 * r * inside.sqrt() } else { 0.0 };
                        let t1 = -(-sigma * ell).exp_m1();
                        let want: [f64; 3] = if lit {
                            [0, 1, 2].map(|k| backlit_closed_form(sigma, ell, b[k], e[k], c[k]))
                        } else {
                            [0, 1, 2].map(|k| b[k] * (1.0 - t1) + c[k] * t1)
                        };
                        // The expectation's own error: `inside` is off by a few u
                        // (absolute), which moves `ell` by `r·(few u)/√inside` and the
                        // value by σ times that; plus its f64 arithmetic.
                        let slack = if inside > 0.0 {
                            8.0 * f64::EPSILON / inside.sqrt()
                        } else {
                            0.0
                        } + 1e-15;
                        let got = pixel(&p, &s, i, j);
                        let err = max_abs_diff(got.rgb, want);
                        let at = format!("axis {axis}, distance {distance:e}, lit {lit}, pixel ({i}, {j})");
                        assert!(
                            err <= got.error + slack,
                            "{at}: true error {err:e} above the bound {:e}",
                            got.error
                        );
                        if ell > 0.0 {
                            assert!(got.error > 0.0, "{at}: a bare 0 bound on a covered pixel");
                        }
                        if !lit {
                            assert!(!got.estimated, "{at}: the closed form's bound is proven");
                        }
                        if axis {
                            assert!(err <= 1e-12, "{at}: {:?} vs {want:?} (err {err:e})", got.rgb);
                            assert!(got.error <= 1e-12, "{at}: bound {:e}", got.error);
                        }
                    }
                }
                if axis {
                    let centre = pixel(&p, &s, w / 2, h / 2);
                    let alpha = 1.0 - centre.transmittance;
                    assert!(
                        (alpha - theta).abs() < 1e-14,
                        "distance {distance:e}, lit {lit}: centre alpha {alpha} instead of {theta}"
                    );
                }
            }
        }
    }
}
