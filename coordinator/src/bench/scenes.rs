//! Procedural benchmark scenes, generated from a fixed seed with SplitMix64 (no RNG
//! crate): the dense scene of the accuracy report (`examples/dense.toml`), the uniform
//! clouds of the performance benchmark and the mixed opaque/translucent cloud of issue 14.

use std::fmt::Write as _;

use kugel_shared::scene::{CameraSpec, ImageSpec, Light, Particle, Projection, RenderSpec, Scene};

/// SplitMix64 (Steele, Lea, Flood 2014): a tiny, well-mixed 64-bit generator.
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`, 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

/// Refuse a particle count that a generated scene cannot hold: more than the renderer
/// indexes (32 bits), or more than this machine's memory can generate (the particles,
/// then the scene built from them).
pub fn check_count(count: usize) -> anyhow::Result<()> {
    use kugel_shared::scene_source::{check_particle_count, MAX_PARTICLES};
    check_particle_count(count as u64).map_err(|e| anyhow::anyhow!("--count {count}: {e}"))?;
    let need = (count as u64).saturating_mul(2 * std::mem::size_of::<Particle>() as u64);
    if let Some(avail) = crate::limits::available_memory() {
        if need > avail {
            anyhow::bail!(
                "--count {count}: generating that many particles needs about {:.1} GiB, but only {:.1} GiB of memory is available; choose a smaller count (at most {MAX_PARTICLES} in any case)",
                need as f64 / (1u64 << 30) as f64,
                avail as f64 / (1u64 << 30) as f64
            );
        }
    }
    Ok(())
}

/// Round to 4 decimals, so that the scene written as TOML reads back bit-identical.
fn r4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

/// The seed of `examples/dense.toml`.
pub const DENSE_SEED: u64 = 2015;
/// Particles in `examples/dense.toml`.
pub const DENSE_COUNT: usize = 400;

/// The dense scene: `count` overlapping semi-transparent spheres (radius 0.12–0.32,
/// opacity `Θ` 0.25–0.85, five hues) in a ball of radius 1.4 whose density falls off
/// towards the rim, lit by two directional lights (a white key light from the upper
/// left front, a dimmer bluish one from the right) and one warm point light behind and
/// above the cluster, on a black background: the kind of scene the seed's front-k table
/// was measured on, where most of a primary ray's particles lie in other particles'
/// shadows.
pub fn dense_scene(seed: u64, count: usize, width: u32, height: u32) -> Scene {
    let mut rng = SplitMix64::new(seed);
    let palette = [
        [0.95, 0.55, 0.25],
        [0.3, 0.6, 0.95],
        [0.9, 0.9, 0.85],
        [0.45, 0.85, 0.4],
        [0.85, 0.35, 0.6],
    ];
    let mut particles = Vec::with_capacity(count);
    while particles.len() < count {
        // Rejection-sample the unit ball, then map the radius ρ to 1.4·ρ^1.5: a denser core.
        let p = [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)];
        let d2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
        if d2 > 1.0 {
            continue;
        }
        let s = 1.4 * d2.powf(0.25);
        let c = palette[(rng.next_u64() % palette.len() as u64) as usize];
        let shade = rng.range(0.8, 1.0);
        particles.push(Particle {
            center: [r4(p[0] * s), r4(p[1] * s), r4(p[2] * s)],
            radius: r4(rng.range(0.12, 0.32)),
            color: [r4(c[0] * shade), r4(c[1] * shade), r4(c[2] * shade)],
            opacity: r4(rng.range(0.25, 0.85)),
        });
    }
    Scene {
        image: ImageSpec {
            width,
            height,
            samples_per_axis: 1,
            background: [0.0, 0.0, 0.0],
        },
        camera: CameraSpec {
            projection: Projection::Perspective,
            eye: [0.0, 0.6, 6.0],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov_y_deg: 32.0,
            view_height: None,
        },
        lights: vec![
            Light::Directional {
                direction: [0.5, -0.6, -0.62],
                intensity: [1.0, 1.0, 1.0],
            },
            Light::Directional {
                direction: [-0.8, -0.1, -0.3],
                intensity: [0.35, 0.45, 0.6],
            },
            Light::Point {
                position: [0.4, 2.2, -2.6],
                intensity: [1.0, 0.75, 0.45],
            },
        ],
        particles,
        render: RenderSpec::default(),
    }
}

/// The scene as a TOML scene file (inline `[[particle]]` tables).
pub fn scene_to_toml(scene: &Scene, comment: &str) -> String {
    let mut s = scene_header_toml(scene, comment);
    for p in &scene.particles {
        let _ = writeln!(
            s,
            "\n[[particle]]\ncenter = {}\nradius = {:?}\ncolor = {}\nopacity = {:?}",
            v3(&p.center),
            p.radius,
            v3(&p.color),
            p.opacity
        );
    }
    s
}

/// A TOML array of three reals that reads back bit-identical.
fn v3(a: &[f64; 3]) -> String {
    format!("[{:?}, {:?}, {:?}]", a[0], a[1], a[2])
}

/// The perf cloud of `bench perf` as files a user can render with `kugel render`: the
/// particles as CSV at `particles` (every value written so it reads back bit-identical),
/// and the returned scene file text, which refers to them by absolute path.
pub fn perf_files(
    count: usize,
    lights: usize,
    size: (u32, u32),
    particles: &std::path::Path,
) -> anyhow::Result<String> {
    check_count(count)?;
    let scene = perf_scene(count, lights, size.0, size.1);
    scene_files(
        &scene,
        &format!(
            "The perf cloud of docs/PERFORMANCE.md: {count} particles, {lights} light(s). Generated by\n\
             `kugel bench scene perf --count {count} --lights {lights} --size {}x{} --particles FILE`.",
            size.0, size.1
        ),
        particles,
    )
}

/// The mixed cloud of issue 14 as files, as [`perf_files`] does for the perf cloud.
pub fn mixed_files(count: usize, size: (u32, u32), particles: &std::path::Path) -> anyhow::Result<String> {
    check_count(count)?;
    let scene = mixed_scene(count, size.0, size.1);
    scene_files(
        &scene,
        &format!(
            "The mixed cloud of docs/PERFORMANCE-14.md: {count} particles of radius 0.5, half\n\
             opaque, half at opacity 0.4, one directional light. Generated by\n\
             `kugel bench scene mixed --count {count} --size {}x{} --particles FILE`.",
            size.0, size.1
        ),
        particles,
    )
}

/// Write `scene`'s particles as CSV to `particles` and return the scene file text that
/// refers to them by absolute path.
fn scene_files(scene: &Scene, comment: &str, particles: &std::path::Path) -> anyhow::Result<String> {
    use anyhow::Context as _;
    use std::io::Write as _;
    let file = std::fs::File::create(particles)
        .with_context(|| format!("cannot create the particle file {}", particles.display()))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
    let write = |w: &mut std::io::BufWriter<std::fs::File>| -> std::io::Result<()> {
        writeln!(w, "x,y,z,radius,r,g,b,opacity")?;
        for p in &scene.particles {
            let ([x, y, z], [r, g, b]) = (p.center, p.color);
            writeln!(w, "{x:?},{y:?},{z:?},{:?},{r:?},{g:?},{b:?},{:?}", p.radius, p.opacity)?;
        }
        w.flush()
    };
    write(&mut w).with_context(|| format!("cannot write the particle file {}", particles.display()))?;
    let path = particles
        .canonicalize()
        .with_context(|| format!("cannot resolve {}", particles.display()))?;
    let mut s = scene_header_toml(scene, comment);
    let file = toml::Value::String(path.display().to_string());
    let _ = writeln!(s, "\n[[particles]]\nfile = {file}");
    Ok(s)
}

/// Everything of a scene file but its particles.
fn scene_header_toml(scene: &Scene, comment: &str) -> String {
    let mut s = String::new();
    for line in comment.lines() {
        let _ = writeln!(s, "# {line}");
    }
    let im = &scene.image;
    let _ = writeln!(
        s,
        "\n[image]\nwidth = {}\nheight = {}\nsamples_per_axis = {}\nbackground = {}",
        im.width,
        im.height,
        im.samples_per_axis,
        v3(&im.background)
    );
    let c = &scene.camera;
    let _ = writeln!(
        s,
        "\n[camera]\neye = {}\nlook_at = {}\nup = {}\nfov_y_deg = {:?}",
        v3(&c.eye),
        v3(&c.look_at),
        v3(&c.up),
        c.fov_y_deg
    );
    for l in &scene.lights {
        match l {
            Light::Directional { direction, intensity } => {
                let _ = writeln!(
                    s,
                    "\n[[light]]\nkind = \"directional\"\ndirection = {}\nintensity = {}",
                    v3(direction),
                    v3(intensity)
                );
            }
            Light::Point { position, intensity } => {
                let _ = writeln!(
                    s,
                    "\n[[light]]\nkind = \"point\"\nposition = {}\nintensity = {}",
                    v3(position),
                    v3(intensity)
                );
            }
        }
    }
    s
}

/// The text of `examples/dense.toml`.
pub fn dense_toml() -> String {
    let scene = dense_scene(DENSE_SEED, DENSE_COUNT, 256, 256);
    scene_to_toml(
        &scene,
        &format!(
            "The dense scene of docs/ACCURACY.md: {DENSE_COUNT} overlapping semi-transparent spheres,\n\
             two directional lights and one point light. Generated (seed {DENSE_SEED}) by\n\
             `kugel bench scene dense > examples/dense.toml`; do not edit by hand."
        ),
    )
}

/// A light rig of `m` lights for the performance scenes: directional lights from
/// varied directions, every second one replaced by a point light outside the cloud.
pub fn perf_lights(m: usize) -> Vec<Light> {
    (0..m)
        .map(|j| {
            let a = j as f64 * 2.399_963; // golden angle: spread the lights around
            let dir = [a.cos() * 0.6, -0.7, a.sin() * 0.6 - 0.3];
            if j % 2 == 0 {
                Light::Directional {
                    direction: dir,
                    intensity: [1.0, 1.0, 1.0],
                }
            } else {
                Light::Point {
                    position: [-dir[0] * 3.0, -dir[1] * 3.0, -dir[2] * 3.0],
                    intensity: [1.0, 0.9, 0.8],
                }
            }
        })
        .collect()
}

/// Depth complexity the perf clouds aim at: mean spheres crossed by a ray through the
/// cube's middle.
pub const PERF_DEPTH: f64 = 6.0;

/// A uniform cloud of `count` spheres in the cube `[-1, 1]³` (seed fixed), radius
/// chosen so that a ray along an axis through the cube crosses about [`PERF_DEPTH`]
/// spheres whatever `count` is (`count · π r² · 2 / 8 = PERF_DEPTH`), opacity 0.2–0.6,
/// with `lights` lights from [`perf_lights`].
pub fn perf_scene(count: usize, lights: usize, width: u32, height: u32) -> Scene {
    let mut rng = SplitMix64::new(0x6b75_6765_6c00 ^ count as u64);
    let r = (4.0 * PERF_DEPTH / (count.max(1) as f64 * std::f64::consts::PI)).sqrt();
    let particles = (0..count)
        .map(|_| Particle {
            center: [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)],
            radius: r * rng.range(0.7, 1.3),
            color: [rng.range(0.2, 1.0), rng.range(0.2, 1.0), rng.range(0.2, 1.0)],
            opacity: rng.range(0.2, 0.6),
        })
        .collect();
    Scene {
        image: ImageSpec {
            width,
            height,
            samples_per_axis: 1,
            background: [0.0, 0.0, 0.0],
        },
        camera: CameraSpec {
            projection: Projection::Perspective,
            eye: [0.6, 0.5, 4.5],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov_y_deg: 35.0,
            view_height: None,
        },
        lights: perf_lights(lights),
        particles,
        render: RenderSpec::default(),
    }
}

/// Particles per unit volume of the mixed cloud: 10⁴ in a cube of side 40.
pub const MIXED_DENSITY: f64 = 1e4 / (40.0 * 40.0 * 40.0);

/// The mixed cloud of issue 14, the scene its surface-renderer comparison was measured
/// on: `count` spheres of radius 0.5, uniform in the cube `[0, L]³` with
/// `L = 40·(count/10⁴)^(1/3)` (≈ 185.7 for a million: the density stays that of 10⁴ in
/// a cube of side 40), half of them opaque (`Θ = 1`) and half at `Θ = 0.4` (a fair coin
/// each), random colours in `[0, 1)³`, a white background, the camera at
/// `(1.9, −1.3, 1.6)·L` looking at the cube's centre (along `(−1.4, 1.8, −1.1)`), up
/// `+z`, 35° field of view, one white directional light. Seed fixed.
pub fn mixed_scene(count: usize, width: u32, height: u32) -> Scene {
    let mut rng = SplitMix64::new(0x6b75_6765_6c14 ^ count as u64);
    let side = (count.max(1) as f64 / MIXED_DENSITY).cbrt();
    let particles = (0..count)
        .map(|_| {
            let center = [rng.range(0.0, side), rng.range(0.0, side), rng.range(0.0, side)];
            let color = [rng.unit(), rng.unit(), rng.unit()];
            let opacity = if rng.next_u64() >> 63 == 0 { 1.0 } else { 0.4 };
            Particle {
                center,
                radius: 0.5,
                color,
                opacity,
            }
        })
        .collect();
    let lights = vec![Light::Directional {
        direction: [-0.4, 0.3, -0.87],
        intensity: [1.0, 1.0, 1.0],
    }];
    cube_scene(side, width, height, lights, particles)
}

/// The view of issue 14's scenes on particles in the cube `[0, side]³`: a white
/// background, one sample per pixel, the camera at `(1.9, −1.3, 1.6)·side` looking at
/// the cube's centre, up `+z`, 35° field of view.
fn cube_scene(side: f64, width: u32, height: u32, lights: Vec<Light>, particles: Vec<Particle>) -> Scene {
    let half = side / 2.0;
    Scene {
        image: ImageSpec {
            width,
            height,
            samples_per_axis: 1,
            background: [1.0, 1.0, 1.0],
        },
        camera: CameraSpec {
            projection: Projection::Perspective,
            eye: [1.9 * side, -1.3 * side, 1.6 * side],
            look_at: [half, half, half],
            up: [0.0, 0.0, 1.0],
            fov_y_deg: 35.0,
            view_height: None,
        },
        lights,
        particles,
        render: RenderSpec::default(),
    }
}

/// The granular packing of issue 14: `count` opaque spheres of radius 0.5 on a jittered
/// cubic lattice of spacing 1.05 (each centre moved by at most 0.02 per axis, so none
/// overlap; volume fraction ≈ 0.45), filling `n³` sites row by row with
/// `n = ⌈count^(1/3)⌉`, random colours in `[0, 1)³`, the view of [`mixed_scene`] for a
/// cube of side `L = 1.05·n`, a directional and a point light: the
/// case where every secondary ray ends at the first sphere it meets. Seed fixed.
pub fn granular_scene(count: usize, width: u32, height: u32) -> Scene {
    const SPACING: f64 = 1.05;
    let mut rng = SplitMix64::new(0x0067_7261_6e14 ^ count as u64);
    let n = (1..).find(|&n: &usize| n.pow(3) >= count).unwrap_or(1);
    let particles = (0..count)
        .map(|i| {
            let site = [i % n, (i / n) % n, i / (n * n)];
            let center = site.map(|k| (k as f64 + 0.5) * SPACING + rng.range(-0.02, 0.02));
            Particle {
                center,
                radius: 0.5,
                color: [rng.unit(), rng.unit(), rng.unit()],
                opacity: 1.0,
            }
        })
        .collect();
    let side = SPACING * n as f64;
    let lights = vec![
        Light::Directional {
            direction: [-0.4, 0.3, -0.87],
            intensity: [1.0, 1.0, 1.0],
        },
        Light::Point {
            position: [1.5 * side, -0.75 * side, 2.0 * side],
            intensity: [1.0, 0.9, 0.8],
        },
    ];
    cube_scene(side, width, height, lights, particles)
}

/// The granular packing as files, as [`perf_files`] does for the perf cloud.
pub fn granular_files(count: usize, size: (u32, u32), particles: &std::path::Path) -> anyhow::Result<String> {
    check_count(count)?;
    let scene = granular_scene(count, size.0, size.1);
    scene_files(
        &scene,
        &format!(
            "The granular packing of docs/PERFORMANCE-14.md: {count} opaque particles of\n\
             radius 0.5 on a jittered cubic lattice, a directional and a point light. Generated by\n\
             `kugel bench scene granular --count {count} --size {}x{} --particles FILE`.",
            size.0, size.1
        ),
        particles,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn splitmix_is_the_reference_sequence() {
        // First outputs for seed 0 from the reference implementation (Vigna's splitmix64.c).
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn perf_files_read_back_as_the_generated_scene() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("perf.csv");
        let text = perf_files(500, 2, (32, 18), &csv).unwrap();
        let toml = dir.path().join("perf.toml");
        std::fs::write(&toml, &text).unwrap();
        let parsed = Scene::load(&toml).unwrap();
        let made = perf_scene(500, 2, 32, 18);
        assert_eq!(parsed.particles, made.particles, "every value reads back bit-identical");
        assert_eq!(parsed.camera, made.camera);
        assert_eq!((parsed.image.width, parsed.image.height), (32, 18));
        assert_eq!(parsed.lights.len(), 2);
        // An unwritable particle file is an error that names it.
        let err = perf_files(5, 1, (4, 4), &dir.path().join("no/such/dir/p.csv")).unwrap_err();
        assert!(format!("{err:#}").contains("no/such/dir/p.csv"), "{err:#}");
    }

    #[test]
    fn dense_toml_reads_back_as_the_generated_scene() {
        let text = dense_toml();
        let parsed = Scene::from_toml_str(&text, Path::new("dense.toml"), Path::new(".")).unwrap();
        let made = dense_scene(DENSE_SEED, DENSE_COUNT, 256, 256);
        assert_eq!(parsed.particles, made.particles);
        assert_eq!(parsed.camera, made.camera);
        // Loading normalises directional lights, so compare those to rounding.
        assert_eq!(parsed.lights.len(), made.lights.len());
        for (a, b) in parsed.lights.iter().zip(&made.lights) {
            let (pa, pb) = match (a, b) {
                (Light::Directional { direction: x, .. }, Light::Directional { direction: y, .. }) => {
                    let n = (y[0] * y[0] + y[1] * y[1] + y[2] * y[2]).sqrt();
                    (*x, [y[0] / n, y[1] / n, y[2] / n])
                }
                (Light::Point { position: x, .. }, Light::Point { position: y, .. }) => (*x, *y),
                _ => panic!("light kinds differ: {a:?} vs {b:?}"),
            };
            assert!((0..3).all(|k| (pa[k] - pb[k]).abs() < 1e-15), "{a:?} vs {b:?}");
            assert_eq!(a.intensity(), b.intensity());
        }
    }

    #[test]
    fn the_example_file_is_the_generator_output() {
        let file = include_str!("../../../examples/dense.toml");
        assert_eq!(
            file,
            dense_toml(),
            "examples/dense.toml is stale: regenerate with `kugel bench scene dense`"
        );
    }

    #[test]
    fn mixed_scene_is_the_issue_cloud() {
        let s = mixed_scene(10_000, 64, 48);
        assert_eq!(s.particles.len(), 10_000);
        let side = (10_000.0 / MIXED_DENSITY).cbrt();
        assert!((side - 40.0).abs() < 1e-9, "side {side}");
        let opaque = s.particles.iter().filter(|p| p.opacity == 1.0).count();
        assert!((4700..5300).contains(&opaque), "about half opaque: {opaque}");
        for p in &s.particles {
            kugel_shared::scene::validate_particle(p).unwrap();
            assert!(p.center.iter().all(|&c| (0.0..side).contains(&c)));
            assert!(p.opacity == 1.0 || p.opacity == 0.4);
        }
        // The camera looks along (−1.4, 1.8, −1.1).
        let c = &s.camera;
        let d: Vec<f64> = (0..3).map(|k| (c.look_at[k] - c.eye[k]) / side).collect();
        assert!((d[0] + 1.4).abs() < 1e-12 && (d[1] - 1.8).abs() < 1e-12 && (d[2] + 1.1).abs() < 1e-12);
        assert_eq!(mixed_scene(10_000, 64, 48), s);
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("mixed.csv");
        let text = mixed_files(500, (32, 24), &csv).unwrap();
        let toml = dir.path().join("mixed.toml");
        std::fs::write(&toml, &text).unwrap();
        let parsed = Scene::load(&toml).unwrap();
        assert_eq!(parsed.particles, mixed_scene(500, 32, 24).particles);
    }

    #[test]
    fn granular_spheres_are_opaque_and_never_overlap() {
        let s = granular_scene(1000, 32, 24);
        assert_eq!(s.particles.len(), 1000);
        assert!(s.particles.iter().all(|p| p.opacity == 1.0 && p.radius == 0.5));
        // Neighbouring sites are 1.05 apart and each centre moves by at most 0.02 per
        // axis: every pair is more than a diameter apart.
        for (i, a) in s.particles.iter().enumerate() {
            for b in &s.particles[i + 1..] {
                let d2: f64 = (0..3).map(|k| (a.center[k] - b.center[k]).powi(2)).sum();
                assert!(d2 > 1.0, "{:?} and {:?} overlap", a.center, b.center);
            }
        }
        assert_eq!(s.lights.len(), 2);
        assert_eq!(granular_scene(1000, 32, 24), s, "the seed is fixed");
    }

    #[test]
    fn perf_scene_has_the_asked_size_and_valid_particles() {
        let s = perf_scene(1000, 8, 16, 9);
        assert_eq!(s.particles.len(), 1000);
        assert_eq!(s.lights.len(), 8);
        for p in &s.particles {
            kugel_shared::scene::validate_particle(p).unwrap();
            assert!(p.center.iter().all(|c| c.abs() <= 1.0));
        }
        // Same seed, same scene.
        assert_eq!(perf_scene(1000, 8, 16, 9), s);
    }
}
