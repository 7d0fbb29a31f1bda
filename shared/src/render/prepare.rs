//! Scene preparation (MODEL.md §1, §5, §6): spheres with `σ`, `Θ = 0` particles
//! dropped, the tree, the camera, `L_scale` and the input bounds; the light grids on
//! the first lit render that needs them.

use std::sync::OnceLock;

use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

use crate::bvh::{Bvh, BvhPreset};
use crate::camera::Camera;
use crate::geometry::Sphere;
use crate::lightgrid::LightGrid;
use crate::model::{LightKind, ModelLight, SourceScene};
use crate::scene::{Light, Scene};
use crate::settings::RenderSettings;

/// A scene made ready to render: spheres with `σ`, the tree, the camera, the lights.
pub struct PreparedScene {
    pub spheres: Vec<Sphere>,
    pub bvh: Bvh,
    pub camera: Camera,
    pub lights: Vec<ModelLight>,
    /// Each light's grid of the spheres its secondary rays may cross (`lightgrid.rs`);
    /// `None` where a grid would not fit its memory budget. Built on first use
    /// ([`PreparedScene::light_grids`]): only the extended model's secondary rays read
    /// them, so a closed-form render never pays for them.
    grids: OnceLock<Vec<Option<LightGrid>>>,
    pub background: [f64; 3],
    pub width: u32,
    pub height: u32,
    /// `L_scale`: the largest channel value among `I_B`, `C_i`, `E_j` (MODEL.md §6).
    pub l_scale: f64,
    /// Per channel, the smallest and largest values among `I_B`, `C_i`, `E_j`: every
    /// output lies between them (MODEL.md §5).
    pub lo: [f64; 3],
    pub hi: [f64; 3],
    /// `max_c (hi_c − lo_c)`: what a wrong weight can cost (docs/MODEL.md §9).
    pub range: f64,
    /// How many particles were dropped at load for `Θ = 0`, and how many are opaque.
    pub dropped_transparent: usize,
    pub opaque_count: usize,
    /// The largest sphere radius (0 without spheres), for the stop point's error margin
    /// (render/primary.rs).
    pub max_radius: f64,
    /// The power of two every length was multiplied by (docs/MODEL.md §9.5): spheres,
    /// camera, lights and tree are in these units, `world = prepared / length_scale`.
    pub length_scale: f64,
}

/// The power of two `2^−e` that brings the scene's largest length (a coordinate, radius
/// or view height) into `[1, 2)` (docs/MODEL.md §9.5). Scaling a scene by `2^k` shifts
/// `e` by `k`, so the prepared scene, and with it the image, is the same bits.
pub fn length_scale(scene: &Scene) -> f64 {
    // The largest of exact values, on all threads: the same in any grouping.
    let mut m = scene
        .particles
        .par_iter()
        .map(|p| p.center.iter().fold(p.radius.abs(), |m, &x| m.max(x.abs())))
        .reduce(|| 0.0f64, f64::max);
    let mut see = |v: f64| m = m.max(v.abs());
    let c = &scene.camera;
    c.eye.iter().chain(&c.look_at).for_each(|&x| see(x));
    if let Some(h) = c.view_height {
        see(h);
    }
    for l in &scene.lights {
        if let Light::Point { position, .. } = l {
            position.iter().for_each(|&x| see(x));
        }
    }
    if !(m.is_normal()) {
        return 1.0;
    }
    // m = 2^e · (1 + f): the biased exponent is e + 1023, and 2^−e has biased −e + 1023.
    let e = ((m.to_bits() >> 52) & 0x7ff) as i64 - 1023;
    f64::from_bits(((1023 - e) as u64) << 52)
}

/// The scene with every length multiplied by the power of two `k` (exact where the
/// results stay normal, which scene validation ensures).
fn scale_lengths(scene: &mut Scene, k: f64) {
    let c = &mut scene.camera;
    c.eye = c.eye.map(|x| x * k);
    c.look_at = c.look_at.map(|x| x * k);
    c.view_height = c.view_height.map(|h| h * k);
    for l in &mut scene.lights {
        if let Light::Point { position, .. } = l {
            *position = position.map(|x| x * k);
        }
    }
}

/// What a render will simulate, for `info`, `probe` and the summary line.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Effects {
    /// `"closed-form"` (no lights, or `front_k = 0`) or `"extended"`.
    pub model: &'static str,
    pub lights: usize,
    pub global_shadows: bool,
    pub opaque_limit: bool,
    pub overlapping_possible: bool,
    pub quadrature: &'static str,
}

impl Effects {
    /// The effects for `lights` lights and `visible` particles (`Θ > 0`) of which
    /// `opaque` have `Θ = 1`.
    pub fn new(lights: usize, visible: usize, opaque: usize, settings: &RenderSettings) -> Effects {
        let extended = lights > 0 && settings.front_k.count() > 0 && visible > 0;
        Effects {
            model: if extended { "extended" } else { "closed-form" },
            lights,
            global_shadows: extended,
            opaque_limit: opaque > 0,
            overlapping_possible: visible > 1,
            quadrature: if extended { settings.quadrature.name() } else { "none" },
        }
    }

    /// The effects of a scene before it is prepared.
    pub fn of_scene(scene: &Scene, settings: &RenderSettings) -> Effects {
        let (visible, opaque) = scene
            .particles
            .par_iter()
            .map(|p| ((p.opacity > 0.0) as usize, (p.opacity == 1.0) as usize))
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        Effects::new(scene.lights.len(), visible, opaque, settings)
    }
}

/// `L_scale` of MODEL.md §6: the largest channel value among `I_B`, `C_i`, `E_j`
/// (particles with `Θ = 0` are left out, as they are at load).
pub fn l_scale(scene: &Scene) -> f64 {
    let colors = scene.particles.par_iter().filter(|p| p.opacity > 0.0).map(|p| p.color);
    let (_, hi) = input_bounds(
        scene.image.background,
        colors,
        scene.lights.iter().map(|l| l.intensity()),
    );
    hi.iter().fold(0.0f64, |a, &b| a.max(b))
}

/// Per channel, the smallest and largest value among the background, the particles'
/// `colors` (on all threads: min and max are exact, so any grouping gives the same) and
/// the lights' `intensities`.
fn input_bounds(
    background: [f64; 3],
    colors: impl ParallelIterator<Item = [f64; 3]>,
    intensities: impl Iterator<Item = [f64; 3]>,
) -> ([f64; 3], [f64; 3]) {
    let widen = |(mut lo, mut hi): ([f64; 3], [f64; 3]), c: [f64; 3]| {
        for k in 0..3 {
            lo[k] = lo[k].min(c[k]);
            hi[k] = hi[k].max(c[k]);
        }
        (lo, hi)
    };
    let start = (background, background);
    let particles = colors
        .fold(|| start, widen)
        .reduce(|| start, |a, b| widen(widen(a, b.0), b.1));
    intensities.fold(particles, widen)
}

impl PreparedScene {
    /// Prepare a validated scene: drop `Θ = 0` particles (they change nothing, MODEL.md
    /// §5), compute `σ`, build the tree.
    pub fn new(mut scene: Scene, preset: BvhPreset) -> PreparedScene {
        // Every length in units of the scene's own size (docs/MODEL.md §9.5).
        let k = length_scale(&scene);
        scale_lengths(&mut scene, k);
        let camera = Camera::new(&scene.camera, &scene.image);
        let total = scene.particles.len();
        // Convert in place where the allocation allows: Particle and Sphere are the same
        // size (so no second array, which would raise the peak memory of a clustered
        // build, see `Bvh::build`).
        let spheres: Vec<Sphere> = scene
            .particles
            .into_iter()
            .filter(|p| p.opacity > 0.0)
            .map(|mut p| {
                p.center = p.center.map(|x| x * k);
                p.radius *= k;
                Sphere::from_particle(&p)
            })
            .collect();
        let dropped_transparent = total - spheres.len();
        let lights: Vec<ModelLight> = scene
            .lights
            .iter()
            .map(|l| match *l {
                Light::Directional { direction, intensity } => ModelLight {
                    kind: LightKind::Directional {
                        to_light: -DVec3::from(direction).normalize(),
                    },
                    intensity,
                },
                Light::Point { position, intensity } => ModelLight {
                    kind: LightKind::Point {
                        position: DVec3::from(position),
                    },
                    intensity,
                },
            })
            .collect();
        let (lo, hi) = input_bounds(
            scene.image.background,
            spheres.par_iter().map(|s| s.color),
            lights.iter().map(|l| l.intensity),
        );
        let l_scale = hi.iter().fold(0.0f64, |a, &b| a.max(b));
        let opaque_count = spheres.par_iter().filter(|s| s.is_opaque()).count();
        let max_radius = spheres.par_iter().map(|s| s.radius).reduce(|| 0.0, f64::max);
        let bvh = Bvh::build(&spheres, preset);
        PreparedScene {
            spheres,
            bvh,
            camera,
            lights,
            grids: OnceLock::new(),
            background: scene.image.background,
            width: scene.image.width,
            height: scene.image.height,
            l_scale,
            lo,
            hi,
            range: (0..3).map(|c| hi[c] - lo[c]).fold(0.0f64, f64::max),
            dropped_transparent,
            opaque_count,
            max_radius,
            length_scale: k,
        }
    }

    /// The primary ray of sample `(a, b)` of pixel `(i, j)` in world units (the camera
    /// works in prepared units; the power-of-two factor is undone exactly).
    pub fn world_ray(&self, i: u32, j: u32, a: u32, b: u32) -> crate::camera::Ray {
        let r = self.camera.sample_ray(i, j, a, b);
        crate::camera::Ray {
            origin: r.origin / self.length_scale,
            dir: r.dir,
        }
    }

    /// The tree's bounds in world units.
    pub fn world_bounds(&self) -> Option<(DVec3, DVec3)> {
        self.bvh
            .bounds()
            .map(|(lo, hi)| (lo / self.length_scale, hi / self.length_scale))
    }

    /// What the settings make this scene simulate.
    pub fn effects(&self, settings: &RenderSettings) -> Effects {
        Effects::new(self.lights.len(), self.spheres.len(), self.opaque_count, settings)
    }

    /// Bytes held by spheres, tree and the light grids built so far.
    pub fn memory_bytes(&self) -> usize {
        self.spheres.capacity() * std::mem::size_of::<Sphere>()
            + self.bvh.memory_bytes()
            + self
                .built_light_grids()
                .unwrap_or_default()
                .iter()
                .flatten()
                .map(LightGrid::memory_bytes)
                .sum::<usize>()
    }

    /// Whether a render with `settings` reads the light grids: the extended model's
    /// secondary rays (lights, `front_k > 0` and spheres), never the closed form.
    pub fn uses_light_grids(&self, settings: &RenderSettings) -> bool {
        !self.lights.is_empty() && settings.front_k.count() > 0 && !self.spheres.is_empty()
    }

    /// Build now what a render with `settings` will read (the light grids of a lit
    /// render), so that it is built once, on all of the current pool's threads, before
    /// the render spreads over them. Without this call the first lit sample builds them.
    pub fn ready_for(&self, settings: &RenderSettings) {
        if self.uses_light_grids(settings) {
            self.light_grids();
        }
    }

    /// The light grids, one entry per light, built on the first call. Which grids exist
    /// depends on the scene alone (the budget of [`crate::lightgrid::grids_budget_bytes`],
    /// light by light in order), and so does each grid, whichever render or thread asks
    /// first: the bits of a lit render never depend on when they were built.
    pub fn light_grids(&self) -> &[Option<LightGrid>] {
        self.grids.get_or_init(|| {
            if rayon::current_thread_index().is_none() {
                return self.build_light_grids();
            }
            // On a rayon worker, the render's other tasks (tiles) may be queued on this
            // pool. A build on this pool would, while it waits for its own parallel
            // parts, take up one of them on this very thread, whose first lit sample
            // would wait for the grids this thread is building: a deadlock. So the build
            // runs on a thread of its own with a pool of its own, as wide as this one,
            // while this thread (and any other that asks) waits.
            let threads = rayon::current_num_threads();
            std::thread::scope(|s| {
                s.spawn(|| {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .thread_name(|i| format!("kugel-light-grid-{i}"))
                        .build()
                        .unwrap_or_else(|e| panic!("cannot start threads to build the light grids: {e}"));
                    pool.install(|| self.build_light_grids())
                })
                .join()
                .unwrap_or_else(|e| std::panic::resume_unwind(e))
            })
        })
    }

    /// The light grids if they have been built, without building them.
    pub fn built_light_grids(&self) -> Option<&[Option<LightGrid>]> {
        self.grids.get().map(Vec::as_slice)
    }

    /// Forget the light grids and never build them: every secondary ray then finds its
    /// candidates through the tree (tests compare the two paths).
    pub fn drop_light_grids(&mut self) {
        self.grids = OnceLock::from(Vec::new());
    }

    /// The grids of MODEL.md §3's secondary rays, light by light within the budget.
    fn build_light_grids(&self) -> Vec<Option<LightGrid>> {
        match self.bvh.bounds() {
            Some(bounds) => {
                let kinds: Vec<LightKind> = self.lights.iter().map(|l| l.kind).collect();
                LightGrid::build_all(&self.spheres, bounds, &kinds)
            }
            None => Vec::new(),
        }
    }

    /// The scene as the source term sees it.
    pub fn source_scene(&self) -> SourceScene<'_> {
        SourceScene {
            spheres: &self.spheres,
            bvh: &self.bvh,
            lights: &self.lights,
            grids: self.light_grids(),
            walk_stop: 0.0,
            range: self.range,
            l_scale: self.l_scale,
        }
    }
}
