//! The invariants of MODEL.md §5 as property tests over random scenes.

use kugel_shared::image::Image;
use kugel_shared::render::render_image;
use kugel_shared::scene::{Light, Particle, Scene};
use kugel_shared::settings::{FrontK, RenderSettings};
use proptest::prelude::*;

use crate::common::*;

fn arb_color() -> impl Strategy<Value = [f64; 3]> {
    [0.0..1.0f64, 0.0..1.0f64, 0.0..1.0f64]
}

fn arb_particle() -> impl Strategy<Value = Particle> {
    (
        [-1.5..1.5f64, -1.5..1.5f64, -1.5..1.5f64],
        0.2..1.2f64,
        arb_color(),
        prop_oneof![3 => 0.05..0.95f64, 1 => Just(1.0), 1 => Just(0.999_999)],
    )
        .prop_map(|(c, r, col, o)| particle(c, r, col, o))
}

fn arb_light() -> impl Strategy<Value = Light> {
    prop_oneof![
        ([-1.0..1.0f64, -1.0..-0.1f64, -1.0..1.0f64], arb_color()).prop_map(|(d, e)| directional(d, e)),
        ([-3.0..3.0f64, -3.0..3.0f64, -3.0..3.0f64], arb_color()).prop_map(|(p, e)| point(p, e)),
    ]
}

/// A random small scene: 1–4 particles (some opaque, some nearly so), 0–2 lights, a
/// random background, a perspective camera. Shared with `scale.rs`.
pub(crate) fn arb_scene() -> impl Strategy<Value = Scene> {
    (
        prop::collection::vec(arb_particle(), 1..5),
        prop::collection::vec(arb_light(), 0..3),
        arb_color(),
        [-1.0..1.0f64, -1.0..1.0f64],
    )
        .prop_map(|(ps, ls, bg, e)| scene(6, 5, perspective([e[0], e[1], 7.0], 45.0), bg, ls, ps))
}

fn render(scene: &Scene, s: &RenderSettings) -> Image {
    render_image(&prepare(scene.clone()), s, 4)
}

fn bounds(scene: &Scene) -> ([f64; 3], [f64; 3]) {
    let mut lo = scene.image.background;
    let mut hi = lo;
    let cols = scene
        .particles
        .iter()
        .map(|p| p.color)
        .chain(scene.lights.iter().map(|l| l.intensity()));
    for c in cols {
        for k in 0..3 {
            lo[k] = lo[k].min(c[k]);
            hi[k] = hi[k].max(c[k]);
        }
    }
    (lo, hi)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    /// Every channel lies between the smallest and largest input value (convexity).
    #[test]
    fn outputs_lie_within_the_input_bounds(sc in arb_scene()) {
        let (lo, hi) = bounds(&sc);
        let p = prepare(sc);
        for j in 0..5 {
            for i in 0..6 {
                let px = pixel(&p, &RenderSettings::default(), i, j);
                for k in 0..3 {
                    let slack = 1e-12 * hi[k].max(1e-300);
                    prop_assert!(px.rgb[k] >= lo[k] - slack && px.rgb[k] <= hi[k] + slack,
                        "pixel ({i}, {j}) channel {k}: {} outside [{}, {}]", px.rgb[k], lo[k], hi[k]);
                }
                prop_assert!((0.0..=1.0).contains(&px.transmittance));
            }
        }
    }

    /// One colour everywhere gives that colour everywhere.
    #[test]
    fn uniform_colour_gives_uniform_image(sc in arb_scene(), c in arb_color()) {
        let mut sc = sc;
        sc.image.background = c;
        for p in &mut sc.particles { p.color = c; }
        for l in &mut sc.lights {
            match l { Light::Directional { intensity, .. } | Light::Point { intensity, .. } => *intensity = c }
        }
        let p = prepare(sc);
        for j in 0..5 {
            for i in 0..6 {
                let px = pixel(&p, &RenderSettings::default(), i, j);
                prop_assert!(max_abs_diff(px.rgb, c) <= 1e-13, "pixel ({i}, {j}): {:?} vs {c:?}", px.rgb);
            }
        }
    }

    /// A particle with Θ = 0 changes nothing: the image is bit-identical without it.
    #[test]
    fn transparent_particles_are_invisible(sc in arb_scene(), extra in arb_particle(), at in 0usize..5) {
        let mut with = sc.clone();
        let mut ghost = extra;
        ghost.opacity = 0.0;
        with.particles.insert(at.min(with.particles.len()), ghost);
        let s = RenderSettings::default();
        prop_assert_eq!(render(&sc, &s).hash(), render(&with, &s).hash());
    }

    /// `front_k` at least the number of particles is the exact model, bit for bit.
    #[test]
    fn front_k_at_least_hits_is_exact(sc in arb_scene(), extra in 0u64..3) {
        let exact = RenderSettings::default();
        let k = RenderSettings { front_k: FrontK::First(sc.particles.len() as u64 + extra), ..exact };
        prop_assert_eq!(render(&sc, &exact).hash(), render(&sc, &k).hash());
    }

    /// Translating, or uniformly scaling, scene and camera together leaves the image
    /// unchanged (σ scales as 1/length), to the reference accuracy.
    #[test]
    fn translation_and_scale_invariance(sc in arb_scene(), shift in [-1e3..1e3f64, -1e3..1e3f64, -1e3..1e3f64], scale in prop_oneof![Just(1e-3), Just(7.5), Just(1e4)]) {
        let s = reference();
        let base = prepare(sc.clone());
        let moved = |f: &dyn Fn([f64; 3]) -> [f64; 3], r: f64| {
            let mut t = sc.clone();
            t.camera.eye = f(t.camera.eye);
            t.camera.look_at = f(t.camera.look_at);
            for p in &mut t.particles { p.center = f(p.center); p.radius *= r; }
            for l in &mut t.lights { if let Light::Point { position, .. } = l { *position = f(*position); } }
            prepare(t)
        };
        let translated = moved(&|v| [v[0] + shift[0], v[1] + shift[1], v[2] + shift[2]], 1.0);
        let scaled = moved(&|v| [v[0] * scale, v[1] * scale, v[2] * scale], scale);
        for (i, j) in [(1, 1), (3, 2), (4, 4), (2, 3)] {
            let a = pixel(&base, &s, i, j);
            for (name, other) in [("translated", &translated), ("scaled", &scaled)] {
                let b = pixel(other, &s, i, j);
                let d = max_abs_diff(a.rgb, b.rgb);
                // Both are within their bounds of the same exact value; the geometry's
                // rounding moves tangency points by ~1e-13 of the scene size.
                prop_assert!(d <= a.error + b.error + 1e-9, "{name}: pixel ({i}, {j}) moved by {d:e} (bounds {:e}, {:e})", a.error, b.error);
            }
        }
    }
}
