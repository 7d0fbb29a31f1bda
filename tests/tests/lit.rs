//! The lit integral (issue 14): the weight-driven quadrature, listed secondary rays that
//! stop at the walk threshold, and the secondary-ray rebase path, against the independent
//! brute force of `common.rs` on every pixel; bit-identical images across tiles and
//! threads on a protein-like cluster.

use kugel_shared::image::Tile;
use kugel_shared::render::render_tile;
use kugel_shared::scene::{CameraSpec, Particle, Projection, Scene};
use kugel_shared::settings::{Accuracy, RenderSettings};
use kugel_shared::PreparedScene;

use crate::common::*;

/// `|I − I_brute| ≤ bound + accuracy` on every pixel, the brute force good to `acc`.
fn check_every_pixel(sc: &Scene, p: &PreparedScene, s: &RenderSettings, n: usize, acc: f64) {
    let (ps, lights, bg) = (&sc.particles, &sc.lights, sc.image.background);
    for j in 0..p.height {
        for i in 0..p.width {
            let ray = p.world_ray(i, j, 0, 0);
            let brute = brute_pixel_checked(ps, lights, ray.origin.to_array(), ray.dir.to_array(), bg, n, None);
            assert!(
                brute.accuracy < acc,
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

/// A dense cluster like a protein drawn at van der Waals radii: 60 strongly overlapping
/// spheres (a fixed LCG), Θ = 0.7, white background, a directional and a point light.
/// Primary rays are cut into many short pieces of very different weight, and secondary
/// rays towards the lights cross enough atoms to stop at the walk threshold.
fn cluster() -> Scene {
    let mut next = lcg(0x9e37_79b9_7f4a_7c15u64);
    let palette = [[0.5, 0.5, 0.5], [0.9, 0.1, 0.1], [0.2, 0.3, 0.9], [0.95, 0.95, 0.95]];
    let ps: Vec<Particle> = (0..60)
        .map(|n| {
            let c = [next() * 2.4 - 1.2, next() * 2.4 - 1.2, next() * 2.4 - 1.2];
            particle(c, 0.35 + 0.15 * next(), palette[n % 4], 0.7)
        })
        .collect();
    scene(
        7,
        5,
        perspective([0.4, 0.9, 6.5], 30.0),
        [1.0, 1.0, 1.0],
        vec![
            directional([-0.4, -0.5, -0.75], [1.0, 1.0, 1.0]),
            point([3.0, 3.5, 4.0], [1.0, 0.9, 0.8]),
        ],
        ps,
    )
}

#[test]
fn weighted_quadrature_bounds_every_pixel_of_a_dense_cluster() {
    let sc = cluster();
    let p = prepare(sc.clone());
    for s in [
        RenderSettings::default().with_accuracy(Accuracy::Preview),
        RenderSettings::default(),
        reference(),
    ] {
        check_every_pixel(&sc, &p, &s, 100, 1e-8);
    }
}

#[test]
fn with_every_input_one_colour_the_weighted_rule_gives_that_colour() {
    // Pieces that take no evaluation use the range's midpoint, which is c here.
    let mut sc = cluster();
    let c = [0.3, 0.6, 0.9];
    sc.image.background = c;
    for p in &mut sc.particles {
        p.color = c;
    }
    sc.lights = vec![directional([-0.4, -0.5, -0.75], c), point([3.0, 3.5, 4.0], c)];
    let p = prepare(sc);
    for s in [
        RenderSettings::default().with_accuracy(Accuracy::Preview),
        RenderSettings::default(),
    ] {
        for j in 0..p.height {
            for i in 0..p.width {
                let got = pixel(&p, &s, i, j);
                for k in 0..3 {
                    assert!(
                        (got.rgb[k] - c[k]).abs() <= 1e-14,
                        "pixel ({i}, {j}) channel {k}: {} instead of {}",
                        got.rgb[k],
                        c[k]
                    );
                }
            }
        }
    }
}

#[test]
fn light_pieces_take_fewer_evaluations_than_a_full_pass_each() {
    // The weight-driven rule spends evaluations where the weight is: at `preview` the
    // cluster's centre pixel needs far fewer than one G3/K7 pass per piece and light.
    let p = prepare(cluster());
    let s = RenderSettings::default().with_accuracy(Accuracy::Preview);
    let got = pixel(&p, &s, 3, 2);
    let ray = p.world_ray(3, 2, 0, 0);
    // Pieces along the ray: at least the chords it crosses.
    let crossed = cluster()
        .particles
        .iter()
        .filter(|q| {
            let o = ray.origin.to_array();
            let d = ray.dir.to_array();
            let f = [o[0] - q.center[0], o[1] - q.center[1], o[2] - q.center[2]];
            let b = f[0] * d[0] + f[1] * d[1] + f[2] * d[2];
            f[0] * f[0] + f[1] * f[1] + f[2] * f[2] - b * b < q.radius * q.radius
        })
        .count();
    assert!(crossed >= 4, "the centre ray crosses only {crossed} spheres");
    // A full G3/K7 pass on every piece for each of the two lights, not counting the
    // sub-intervals the break points make, would be 7 · 2 · pieces, with at least
    // 2·crossed − 1 pieces where the chords overlap in a chain, more where they nest.
    assert!(
        (got.evaluations as usize) < 7 * 2 * (2 * crossed - 1),
        "{} evaluations for {crossed} crossed spheres",
        got.evaluations
    );
}

/// Two opaque spheres on the way to the light, one fully crossed by the secondary rays and
/// one just past its tangency, whose entry along the secondary ray sweeps in fast and
/// passes the other's a hair after the tangency. There `L_j` jumps from one opaque
/// colour to the other: no break point, and close to a sub-interval's end, where the
/// Lobatto rules have no node (the outermost nodes of KL13 and KL25 lie 2.4e-3 and 2.3e-4
/// of the sub-interval from the end, after the smoothing; the crossing lies at 3e-4). Found on the 100k mixed cloud of
/// docs/PERFORMANCE.md, where a `reference` pixel was off by 5.8e-6 with a bound of
/// 6.2e-7 before such lists were kept to the Gauss rules (`LazyIntegrand::continuous`,
/// docs/PERFORMANCE-14-ENDS.md). The configuration is that pixel's sample, in the units of
/// the prepared scene: the primary ray starts inside the translucent host.
#[test]
fn opaque_entries_that_cross_near_a_tangency_are_bounded() {
    let o = [0.6593923902497566, 0.22475316139853538, 0.43281282483152156];
    let d = [-0.4372411571557469, 0.7759912835250553, -0.45459619266139994];
    let to_light = [0.39862710068276674, -0.29897032551207503, 0.8670139439850176];
    let r = 3.90625e-3;
    let eye = [o[0] - d[0], o[1] - d[1], o[2] - d[2]];
    let camera = CameraSpec {
        projection: Projection::Orthographic,
        eye,
        look_at: o,
        up: [0.0, 0.0, 1.0],
        fov_y_deg: 30.0,
        view_height: Some(1e-6),
    };
    let sc = scene(
        1,
        1,
        camera,
        [1.0; 3],
        vec![directional(to_light.map(|x| -x), [1.0; 3])],
        vec![
            particle(
                [0.6567363427084494, 0.22734249781742027, 0.4315882688178363],
                r,
                [0.5, 0.6, 0.4],
                0.4,
            ),
            particle(
                [0.668511990131638, 0.22342549964276834, 0.44858936319846615],
                r,
                [0.2, 0.3, 0.2],
                1.0,
            ),
            particle(
                [0.6685787654953526, 0.21800632779937462, 0.4506696278359991],
                r,
                [0.95, 0.9, 0.9],
                1.0,
            ),
        ],
    );
    let p = prepare(sc.clone());
    // The brute force good to 1e-6, far below the 5e-5 that the jump cost a sample.
    for s in [RenderSettings::default(), reference()] {
        check_every_pixel(&sc, &p, &s, 8192, 1e-6);
    }
}

/// An opaque ball lit by a point light 1e4 away, with two overlapping spheres of radius 2
/// just in front of the light. `S_opaque` leaves the host out (MODEL.md §5), so each
/// secondary ray's first chord starts about 1e4 − 12 away, more than 4096 radii: its
/// segment is rebased there (docs/MODEL.md §9.1) and the overlap's length keeps its
/// digits. The brute force's textbook chords lose some at that distance: `r² − |l|²` from
/// `b² − c` with `b² ≈ 1e8` is off by about `u·1e8`, a chord by `u·1e8/(2r) ≈ 3e-9`, times
/// `σ ≈ 0.23`; so the comparison allows the brute force's stated accuracy plus 1e-8.
#[test]
fn secondary_rays_rebased_at_a_far_point_light_match_the_brute_force() {
    let far = 1.0e4;
    let sc = scene(
        5,
        5,
        orthographic(10.0, 2.4),
        [0.1, 0.1, 0.1],
        vec![point([0.0, 0.0, far], [1.0, 0.9, 0.7])],
        vec![
            particle([0.0, 0.0, 0.0], 1.0, [0.2, 0.8, 0.3], 1.0),
            particle([0.0, 0.0, far - 10.0], 2.0, [0.9, 0.2, 0.2], 0.6),
            particle([0.0, 0.0, far - 7.0], 2.0, [0.2, 0.2, 0.9], 0.7),
        ],
    );
    let (ps, lights, bg) = (&sc.particles, &sc.lights, sc.image.background);
    let p = prepare(sc.clone());
    for s in [RenderSettings::default(), reference()] {
        for j in 0..p.height {
            for i in 0..p.width {
                let ray = p.world_ray(i, j, 0, 0);
                let brute = brute_pixel_checked(ps, lights, ray.origin.to_array(), ray.dir.to_array(), bg, 50, None);
                let got = pixel(&p, &s, i, j);
                let err = max_abs_diff(got.rgb, brute.rgb);
                assert!(
                    err <= got.error + brute.accuracy + 1e-8,
                    "pixel ({i}, {j}): {:?} vs brute force {:?}: error {err:e}, bound {:e}",
                    got.rgb,
                    brute.rgb,
                    got.error
                );
            }
        }
    }
    // The far spheres matter: without them the centre pixel is brighter.
    let mut open = sc.clone();
    open.particles.truncate(1);
    let lit = pixel(&prepare(open), &reference(), 2, 2);
    let shadowed = pixel(&p, &reference(), 2, 2);
    assert!(
        lit.rgb[0] > shadowed.rgb[0] + 1e-2,
        "{:?} vs {:?}",
        lit.rgb,
        shadowed.rgb
    );
}

#[test]
fn the_cluster_is_bit_identical_across_tiles_and_threads() {
    let p = prepare(cluster());
    let s = RenderSettings::default();
    let whole = render_tile(&p, &s, Tile::grid(p.width, p.height, 64)[0]);
    for size in [1, 2, 3] {
        for tile in Tile::grid(p.width, p.height, size) {
            let part = render_tile(&p, &s, tile);
            for y in 0..tile.height {
                for x in 0..tile.width {
                    let (i, j) = (tile.x0 + x, tile.y0 + y);
                    let a = part.pixels[(y * tile.width + x) as usize];
                    let b = whole.pixels[(j * p.width + i) as usize];
                    assert_eq!(a, b, "pixel ({i}, {j}) in a tile of {size}");
                }
            }
        }
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let img2 = pool.install(|| kugel_shared::render::render_image(&p, &s, 2));
    let img1 = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| kugel_shared::render::render_image(&p, &s, 3));
    assert_eq!(img1.hash(), img2.hash());
}
