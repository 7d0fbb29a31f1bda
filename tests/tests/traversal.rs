//! Primary rays that stop early (render/primary.rs, docs/MODEL.md §9.7): at the first
//! opaque chord and behind an optical depth that cannot matter. Every pixel stays
//! within its bound of the exhaustive walk and of the brute force; the opaque limits
//! of MODEL.md §5 (ties, a camera inside) hold; front-k ranks the right particles; and
//! the images are the same bits for every tile size and thread count.

use kugel_shared::image::Tile;
use kugel_shared::render::{render_block, render_pixel, render_tiles, Rules, Sample, Scratch};
use kugel_shared::scene::{Particle, Scene};
use kugel_shared::settings::{FrontK, RenderSettings};
use kugel_shared::PreparedScene;

use crate::common::*;

/// Every pixel with and without early exit.
fn both(p: &PreparedScene, s: &RenderSettings) -> Vec<(Sample, Sample)> {
    let on = Rules::new(s);
    let mut off = Rules::new(s);
    off.early_exit = false;
    let mut sc = Scratch::default();
    let mut out = Vec::new();
    for j in 0..p.height {
        for i in 0..p.width {
            let a = render_pixel(p, s, &on, i, j, &mut sc);
            let b = render_pixel(p, s, &off, i, j, &mut sc);
            out.push((a, b));
        }
    }
    out
}

/// A cube of translucent (Θ = 0.9) and some opaque spheres, dense enough that most rays
/// pass an optical depth of 14 long before they leave it.
fn thick_scene(w: u32, h: u32, opaque_every: usize, lights: bool) -> Scene {
    let mut next = lcg(0x9e37_79b9_7f4a_7c15u64);
    let ps: Vec<Particle> = (0..1500)
        .map(|k| {
            let c = [next() * 4.0 - 2.0, next() * 4.0 - 2.0, next() * 4.0 - 2.0];
            let o = if opaque_every > 0 && k % opaque_every == 0 {
                1.0
            } else {
                0.9
            };
            particle(c, 0.3 + 0.2 * next(), [next(), next(), next()], o)
        })
        .collect();
    let lights = if lights {
        vec![directional([-0.3, -1.0, -0.4], [1.0, 0.9, 0.8])]
    } else {
        Vec::new()
    };
    scene(w, h, perspective([0.4, 0.7, 7.0], 40.0), [0.9, 0.95, 1.0], lights, ps)
}

/// Early exit against the exhaustive walk: the two agree within the sum of their
/// bounds in radiance and (in units of L_scale) in alpha, and the exit really happened
/// on some pixels (they differ).
fn agree_within_bounds(p: &PreparedScene, s: &RenderSettings) -> usize {
    let mut differ = 0;
    for (k, (a, b)) in both(p, s).iter().enumerate() {
        let bound = a.error + b.error;
        let d = max_abs_diff(a.rgb, b.rgb);
        assert!(
            d <= bound,
            "pixel {k}: early exit {:?} vs exhaustive {:?}: {d:e} > bound {bound:e}",
            a.rgb,
            b.rgb
        );
        let da = (a.transmittance - b.transmittance).abs() * p.l_scale;
        assert!(
            da <= bound,
            "pixel {k}: alpha differs by {da:e} (× L_scale) > bound {bound:e}"
        );
        if a.rgb != b.rgb {
            differ += 1;
        }
    }
    differ
}

#[test]
fn depth_stop_stays_within_the_bound_of_the_exhaustive_walk() {
    let p = prepare(thick_scene(24, 18, 0, false));
    let differ = agree_within_bounds(&p, &RenderSettings::default());
    assert!(
        differ > 50,
        "the depth stop should change some pixels' bits, changed {differ}"
    );
    let p = prepare(thick_scene(12, 9, 0, true));
    let differ = agree_within_bounds(&p, &RenderSettings::default());
    assert!(
        differ > 10,
        "the depth stop should change some lit pixels, changed {differ}"
    );
}

#[test]
fn depth_stop_is_within_the_bound_of_the_brute_force() {
    let sc = thick_scene(10, 8, 0, false);
    let p = prepare(sc.clone());
    let s = RenderSettings::default();
    for j in 0..p.height {
        for i in 0..p.width {
            let ray = p.world_ray(i, j, 0, 0);
            let brute = brute_pixel_checked(
                &sc.particles,
                &sc.lights,
                ray.origin.to_array(),
                ray.dir.to_array(),
                sc.image.background,
                4,
                None,
            );
            let got = pixel(&p, &s, i, j);
            let err = max_abs_diff(got.rgb, brute.rgb);
            assert!(
                err <= got.error + brute.accuracy,
                "pixel ({i}, {j}): {:?} vs brute force {:?}: {err:e} above the bound {:e}",
                got.rgb,
                brute.rgb,
                got.error
            );
        }
    }
}

#[test]
fn opaque_and_translucent_mixture_within_bounds() {
    let p = prepare(thick_scene(20, 15, 3, false));
    agree_within_bounds(&p, &RenderSettings::default());
    let p = prepare(thick_scene(10, 8, 3, true));
    agree_within_bounds(&p, &RenderSettings::default());
}

/// Everything behind an opaque particle is invisible (MODEL.md §5), to the bit: a
/// translucent sphere wholly behind it, which the ray never reaches now, changes no
/// pixel's radiance, alpha or bound.
#[test]
fn nothing_behind_an_opaque_particle_changes_a_bit() {
    let front = vec![
        particle([0.0, 0.0, 0.0], 1.5, [0.8, 0.3, 0.2], 1.0),
        particle([0.3, 0.2, 1.8], 0.4, [0.2, 0.7, 0.9], 0.6),
    ];
    let mut behind = front.clone();
    behind.push(particle([0.1, -0.1, -4.0], 0.8, [0.1, 0.9, 0.1], 0.7));
    behind.push(particle([-0.2, 0.1, -2.0], 0.3, [0.9, 0.9, 0.1], 1.0));
    let cam = perspective([0.0, 0.0, 8.0], 12.0);
    for lights in [vec![], vec![directional([-0.3, -1.0, -0.4], [1.0, 0.9, 0.8])]] {
        let a = prepare(scene(12, 12, cam.clone(), [0.1; 3], lights.clone(), front.clone()));
        let b = prepare(scene(12, 12, cam.clone(), [0.1; 3], lights.clone(), behind.clone()));
        let s = RenderSettings::default();
        // The centre pixels look through the opaque ball's middle, far inside its disc.
        for j in 4..8 {
            for i in 4..8 {
                assert_eq!(pixel(&a, &s, i, j), pixel(&b, &s, i, j), "pixel ({i}, {j})");
            }
        }
    }
}

/// Two opaque particles entered at the same `t` give the mean of their two results
/// (MODEL.md §5), with early exit as without.
#[test]
fn two_opaque_entries_at_one_t_give_their_mean() {
    let ps = vec![
        particle([0.0, 0.0, 0.0], 1.0, [1.0, 0.0, 0.0], 1.0),
        particle([0.0, 0.0, 0.0], 1.0, [0.0, 0.0, 1.0], 1.0),
        particle([0.0, 0.0, -3.0], 1.0, [0.0, 1.0, 0.0], 1.0),
    ];
    let p = prepare(scene(1, 1, orthographic(5.0, 0.01), [1.0; 3], vec![], ps));
    let s = RenderSettings::default();
    for (a, b) in both(&p, &s) {
        assert_eq!(a.rgb, b.rgb);
        assert!(max_abs_diff(a.rgb, [0.5, 0.0, 0.5]) <= a.error, "{:?}", a.rgb);
        assert_eq!(a.transmittance, 0.0);
    }
}

/// A camera inside opaque particles sees the mean colour of those it is inside
/// (MODEL.md §5), not the one whose surface it would reach first, nor any other.
#[test]
fn a_camera_inside_opaque_particles_sees_their_colour() {
    let ps = vec![
        particle([0.0, 0.0, 5.2], 1.0, [1.0, 0.0, 0.0], 1.0),
        particle([0.0, 0.0, 4.5], 1.0, [0.0, 0.0, 1.0], 1.0),
        particle([0.0, 0.0, 3.0], 0.5, [0.0, 1.0, 0.0], 1.0),
        particle([0.0, 0.0, 4.8], 0.5, [0.3, 0.3, 0.3], 0.5),
    ];
    let p = prepare(scene(3, 3, perspective([0.0, 0.0, 5.0], 30.0), [1.0; 3], vec![], ps));
    let s = RenderSettings::default();
    for (a, b) in both(&p, &s) {
        assert_eq!(a.rgb, b.rgb);
        assert!(max_abs_diff(a.rgb, [0.5, 0.0, 0.5]) <= a.error, "{:?}", a.rgb);
    }
}

/// Front-k with early exit: the first k by unclipped entry among the crossed particles
/// (MODEL.md §4) are still the ones that get the extended source, including one the
/// camera is inside (negative entry), and the result agrees with the brute force given
/// that ranking.
#[test]
fn front_k_ranks_the_first_particles_with_early_exit() {
    let ps = vec![
        // The camera is inside this one: entry t < 0, ranked first.
        particle([0.0, 0.0, 5.5], 1.0, [0.9, 0.2, 0.1], 0.5),
        particle([0.0, 0.1, 2.0], 0.8, [0.1, 0.5, 0.9], 0.7),
        particle([0.1, 0.0, 0.0], 0.9, [0.9, 0.9, 0.2], 0.6),
        particle([0.0, 0.0, -2.0], 1.0, [0.3, 0.9, 0.3], 1.0),
        // Behind the opaque one: invisible.
        particle([0.0, 0.0, -4.0], 0.8, [0.5, 0.5, 0.5], 0.9),
    ];
    let lights = vec![directional([-0.5, -1.0, -0.2], [1.0, 0.9, 0.7])];
    let sc = scene(
        3,
        3,
        perspective([0.0, 0.0, 5.0], 10.0),
        [0.05; 3],
        lights.clone(),
        ps.clone(),
    );
    let p = prepare(sc);
    for k in [1u64, 2, 3] {
        let s = RenderSettings {
            front_k: FrontK::First(k),
            ..reference()
        };
        let ext: Vec<bool> = (0..ps.len()).map(|i| (i as u64) < k).collect();
        for (n, (a, b)) in both(&p, &s).into_iter().enumerate() {
            let (i, j) = (n as u32 % 3, n as u32 / 3);
            let ray = p.world_ray(i, j, 0, 0);
            let brute = brute_pixel_checked(
                &ps,
                &lights,
                ray.origin.to_array(),
                ray.dir.to_array(),
                [0.05; 3],
                40,
                Some(&ext),
            );
            for got in [a, b] {
                let err = max_abs_diff(got.rgb, brute.rgb);
                assert!(
                    err <= got.error + brute.accuracy,
                    "k {k} pixel ({i}, {j}): {:?} vs brute {:?}: {err:e} > {:e}",
                    got.rgb,
                    brute.rgb,
                    got.error
                );
            }
        }
    }
}

/// The mixed cloud of issue 14, small: the same bits for every tile size and thread
/// count, lit and closed-form, at 1 and 4 samples.
#[test]
fn bits_do_not_depend_on_tiles_or_threads() {
    let mut sc = kugel_coordinator::bench::scenes::mixed_scene(20_000, 40, 30);
    for (front_k, spp) in [(FrontK::First(0), 1), (FrontK::All, 2)] {
        sc.image.samples_per_axis = spp;
        let p = prepare(sc.clone());
        let s = RenderSettings {
            front_k,
            ..RenderSettings::default()
        };
        let mut hashes = Vec::new();
        for (threads, tile) in [(1, 40), (2, 7), (2, 1), (1, 16)] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let tiles = Tile::grid(p.width, p.height, tile);
            let out = pool.install(|| render_tiles(&p, &s, &tiles));
            let mut img = kugel_shared::image::Image::new(p.width, p.height);
            for t in &out {
                img.insert(t);
            }
            hashes.push(img.hash());
        }
        assert!(
            hashes.windows(2).all(|w| w[0] == w[1]),
            "front_k {front_k:?}: {hashes:?}"
        );
    }
}

/// Bundles of rays (render/bundle.rs) give every pixel the bits of its rays traced
/// alone: closed form and lit, 1 and 3 samples per axis, perspective and orthographic,
/// the eye outside and inside the particles, with and without early exit, on
/// rectangles that do not divide into whole blocks.
#[test]
fn bundles_give_the_bits_of_single_rays() {
    let mut scenes = vec![
        kugel_coordinator::bench::scenes::mixed_scene(20_000, 23, 17),
        thick_scene(13, 11, 3, true),
    ];
    let mut ortho = thick_scene(9, 7, 4, false);
    ortho.camera = orthographic(6.0, 3.0);
    scenes.push(ortho);
    // The eye inside the cube, within some of its spheres (rays that start inside a
    // chord, and inside an opaque sphere).
    let mut inside = thick_scene(19, 10, 5, true);
    inside.camera = perspective([0.1, 0.2, 0.3], 70.0);
    scenes.push(inside);
    for (n, mut sc) in scenes.into_iter().enumerate() {
        for spp in [1, 3] {
            sc.image.samples_per_axis = spp;
            let p = prepare(sc.clone());
            for front_k in [FrontK::First(0), FrontK::All] {
                let s = RenderSettings {
                    front_k,
                    ..RenderSettings::default()
                };
                for early in [true, false] {
                    let mut rules = Rules::new(&s);
                    rules.early_exit = early;
                    let mut sc = Scratch::default();
                    let (x0, y0, w, h) = (1, 2, p.width - 1, p.height - 3);
                    let mut out = Vec::new();
                    render_block(&p, &s, &rules, (x0, y0, w, h), &mut sc, &mut out);
                    for j in 0..h {
                        for i in 0..w {
                            let single = render_pixel(&p, &s, &rules, x0 + i, y0 + j, &mut sc);
                            assert_eq!(
                                out[(j * w + i) as usize],
                                single,
                                "scene {n} spp {spp} {front_k:?} early {early}: pixel ({}, {})",
                                x0 + i,
                                y0 + j
                            );
                        }
                    }
                }
            }
        }
    }
}
