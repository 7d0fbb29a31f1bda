//! Scale and translation (MODEL.md §5, docs/MODEL.md §9.5): scaling every length by a
//! power of two gives the bit-identical image; a translation changes rounding only,
//! within the reported bound, checked against a brute force that works on the exactly
//! recentred scene; lengths outside the representable range are refused at load.

use std::path::Path;

use kugel_shared::camera::Camera;
use kugel_shared::render::render_image;
use kugel_shared::scene::{Light, Scene};
use kugel_shared::settings::RenderSettings;
use proptest::prelude::*;

use crate::common::*;
use crate::invariants::arb_scene;

/// Apply `f` to every position of the scene and `g` to every other length.
fn map_lengths(sc: &Scene, f: &dyn Fn(f64) -> f64, g: &dyn Fn(f64) -> f64) -> Scene {
    let mut t = sc.clone();
    t.camera.eye = t.camera.eye.map(f);
    t.camera.look_at = t.camera.look_at.map(f);
    t.camera.view_height = t.camera.view_height.map(g);
    for p in &mut t.particles {
        p.center = p.center.map(f);
        p.radius = g(p.radius);
    }
    for l in &mut t.lights {
        if let Light::Point { position, .. } = l {
            *position = position.map(f);
        }
    }
    t
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, .. ProptestConfig::default() })]

    /// Scaling every length by 2^k is exact in floating point, and the renderer keeps no
    /// absolute length anywhere: the image is the same bits for every k that keeps the
    /// squared lengths normal (−200 ≤ k ≤ 200 for a scene of unit size).
    #[test]
    fn power_of_two_scaling_is_bit_identical(sc in arb_scene(), k in -200i32..=200) {
        let s = RenderSettings::default();
        let base = render_image(&prepare(sc.clone()), &s, 4);
        let m = 2f64.powi(k);
        let scaled = map_lengths(&sc, &|x| x * m, &|x| x * m);
        prop_assert_eq!(render_image(&prepare(scaled), &s, 4).hash(), base.hash(), "k = {}", k);
    }

    /// Translating scene and camera by up to 1e12 changes the rounding only: every pixel
    /// stays within its bound of the real-number model. The brute force works on the
    /// translated scene's own f64 values recentred exactly (each `x + T` is within a
    /// factor 2 of `T`, so `(x + T) − T` is exact), where it keeps its full precision.
    #[test]
    fn large_translations_stay_within_the_bound(sc in arb_scene(), e in 3i32..=12) {
        let shift = 10f64.powi(e);
        let moved = map_lengths(&sc, &|x| x + shift, &|x| x);
        let back = map_lengths(&moved, &|x| x - shift, &|x| x);
        let p = prepare(moved);
        let cam = Camera::new(&back.camera, &back.image);
        let s = reference();
        for (i, j) in [(1, 1), (3, 2), (4, 4)] {
            let ray = cam.sample_ray(i, j, 0, 0);
            let brute = brute_pixel_checked(&back.particles, &back.lights, ray.origin.to_array(), ray.dir.to_array(), back.image.background, 100, None);
            prop_assert!(brute.accuracy < 1e-7, "brute force only good to {:e}", brute.accuracy);
            let got = pixel(&p, &s, i, j);
            let err = max_abs_diff(got.rgb, brute.rgb);
            prop_assert!(err <= got.error + brute.accuracy,
                "shift 1e{}: pixel ({}, {}): {:?} vs {:?}, error {:e} above the bound {:e}", e, i, j, got.rgb, brute.rgb, err, got.error);
        }
    }
}

fn load(text: &str) -> Result<Scene, String> {
    Scene::from_toml_str(text, Path::new("test.toml"), Path::new(".")).map_err(|e| e.to_string())
}

fn one_particle(camera: &str, particle: &str) -> String {
    format!("[image]\nwidth = 2\nheight = 2\n[camera]\n{camera}\n[[particle]]\n{particle}\ncolor = [1.0, 1.0, 1.0]\nopacity = 0.5\n")
}

/// Lengths whose squares would leave the normal f64 range are refused at load, and the
/// error names the field; so is a scene whose lengths lie too far apart.
#[test]
fn out_of_range_lengths_are_refused_naming_the_field() {
    let cam = "eye = [0.0, 0.0, 10.0]\nlook_at = [0.0, 0.0, 0.0]";
    let ok = load(&one_particle(cam, "center = [0.0, 0.0, 0.0]\nradius = 1.0"));
    assert!(ok.is_ok(), "{ok:?}");
    for (particle, field) in [
        ("center = [0.0, 0.0, 0.0]\nradius = 1e-160", "radius"),
        ("center = [0.0, 0.0, 0.0]\nradius = 1e160", "radius"),
        ("center = [1e200, 0.0, 0.0]\nradius = 1.0", "center"),
        ("center = [1e150, 0.0, 0.0]\nradius = 1e-5", "radius"),
    ] {
        let err = load(&one_particle(cam, particle)).unwrap_err();
        assert!(err.contains("particle 0") && err.contains(field), "{particle}: {err}");
    }
    // At 1e-170 the squares underflow: refused as out of range, not as look_at == eye.
    let tiny = "eye = [0.0, 0.0, 1e-170]\nlook_at = [0.0, 0.0, 0.0]";
    let err = load(&one_particle(tiny, "center = [0.0, 0.0, 0.0]\nradius = 1e-150")).unwrap_err();
    assert!(err.contains("look_at - eye") && err.contains("range"), "{err}");
    // Small but in range: accepted, and the camera frame is right.
    let small = "eye = [0.0, 0.0, 1e-140]\nlook_at = [0.0, 0.0, 0.0]";
    let sc = load(&one_particle(small, "center = [0.0, 0.0, 0.0]\nradius = 5e-141")).unwrap();
    let p = prepare(sc);
    let px = pixel(&p, &RenderSettings::default(), 1, 1);
    assert!(px.transmittance < 1.0, "the particle is seen at 1e-141");
}

/// A radius above 1.3e154 used to vanish silently (`r·r` overflowed); now such a scene
/// is refused, and one just inside the range renders like the unit scene.
#[test]
fn huge_radius_renders_like_the_unit_scene() {
    let unit = scene(
        3,
        3,
        orthographic(10.0, 4.0),
        [0.1; 3],
        vec![],
        vec![particle([0.0; 3], 1.0, [0.9; 3], 0.5)],
    );
    let m = 2f64.powi(500);
    let big = map_lengths(&unit, &|x| x * m, &|x| x * m);
    let s = RenderSettings::default();
    assert_eq!(
        render_image(&prepare(big), &s, 2).hash(),
        render_image(&prepare(unit), &s, 2).hash()
    );
}
