//! Rendering: the primary integral of MODEL.md §3 per sample, pixels, tiles.
//!
//! `render_tile(&PreparedScene, &RenderSettings, Tile) -> TileImage` is pure and
//! synchronous: no I/O, no clock, no shared mutable state. Parallelism is the caller's
//! ([`render_tiles`] uses rayon over tiles); a pixel never depends on it (MODEL.md §8).

use glam::DVec3;
use serde::Serialize;

use crate::bvh::{Bvh, BvhPreset};
use crate::camera::{Camera, Ray};
use crate::geometry::{chord, Sphere};
use crate::image::{Image, Pixel, Tile, TileImage};
use crate::model::{
    clip_and_cut, mean_color, simple_radiance, tangencies, Chord, LightCandidates, LightKind, ModelLight, Piece,
    SourceScene, SourceScratch, Sweep,
};
use crate::quadrature::{gauss_legendre, smooth_left, smooth_right, smooth_step, KronrodPair, Rule};
use crate::scene::{Light, Scene};
use crate::settings::{QuadratureMethod, RenderSettings};

/// The most spheres a region query may return before secondary rays fall back to the
/// tree and tangency break points are no longer collected for that light.
const CANDIDATE_LIMIT: usize = 48;

/// A scene made ready to render: spheres with `σ`, the tree, the camera, the lights.
pub struct PreparedScene {
    pub spheres: Vec<Sphere>,
    pub bvh: Bvh,
    pub camera: Camera,
    pub lights: Vec<ModelLight>,
    pub background: [f64; 3],
    pub width: u32,
    pub height: u32,
    /// `L_scale`: the largest channel value among `I_B`, `C_i`, `E_j` (MODEL.md §6).
    pub l_scale: f64,
    /// Per channel, the smallest and largest values among `I_B`, `C_i`, `E_j`: every
    /// output lies between them (MODEL.md §5).
    pub lo: [f64; 3],
    pub hi: [f64; 3],
    /// How many particles were dropped at load for `Θ = 0`, and how many are opaque.
    pub dropped_transparent: usize,
    pub opaque_count: usize,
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

impl PreparedScene {
    /// Prepare a validated scene: drop `Θ = 0` particles (they change nothing, MODEL.md
    /// §5), compute `σ`, build the tree.
    pub fn new(scene: Scene, preset: BvhPreset) -> PreparedScene {
        let camera = Camera::new(&scene.camera, &scene.image);
        let total = scene.particles.len();
        // Convert in place where the allocation allows: Particle and Sphere are the same size.
        let spheres: Vec<Sphere> = scene
            .particles
            .into_iter()
            .filter(|p| p.opacity > 0.0)
            .map(|p| Sphere::from_particle(&p))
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
        let background = scene.image.background;
        let mut lo = background;
        let mut hi = background;
        let mut widen = |c: &[f64; 3]| {
            for k in 0..3 {
                lo[k] = lo[k].min(c[k]);
                hi[k] = hi[k].max(c[k]);
            }
        };
        for s in &spheres {
            widen(&s.color);
        }
        for l in &lights {
            widen(&l.intensity);
        }
        let l_scale = hi.iter().fold(0.0f64, |a, &b| a.max(b));
        let opaque_count = spheres.iter().filter(|s| s.is_opaque()).count();
        let bvh = Bvh::build(&spheres, preset);
        PreparedScene {
            spheres,
            bvh,
            camera,
            lights,
            background,
            width: scene.image.width,
            height: scene.image.height,
            l_scale,
            lo,
            hi,
            dropped_transparent,
            opaque_count,
        }
    }

    /// What the settings make this scene simulate.
    pub fn effects(&self, settings: &RenderSettings) -> Effects {
        let extended = !self.lights.is_empty() && settings.front_k.count() > 0 && !self.spheres.is_empty();
        Effects {
            model: if extended { "extended" } else { "closed-form" },
            lights: self.lights.len(),
            global_shadows: extended,
            opaque_limit: self.opaque_count > 0,
            overlapping_possible: self.spheres.len() > 1,
            quadrature: if extended { settings.quadrature.name() } else { "none" },
        }
    }

    /// Bytes held by spheres and tree.
    pub fn memory_bytes(&self) -> usize {
        self.spheres.capacity() * std::mem::size_of::<Sphere>() + self.bvh.memory_bytes()
    }

    fn source_scene(&self) -> SourceScene<'_> {
        SourceScene {
            spheres: &self.spheres,
            bvh: &self.bvh,
            lights: &self.lights,
        }
    }
}

/// One sample's result, in f64.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Sample {
    pub rgb: [f64; 3],
    /// `T(0, ∞)` along the primary ray.
    pub transmittance: f64,
    /// A bound on `|rgb − rgb_exact|` (largest channel, radiance units) from the
    /// quadrature and any early cut-off. The closed form has 0.
    pub error: f64,
    /// Quadrature intervals and source evaluations used, for cost reports.
    pub intervals: u32,
    pub evaluations: u32,
}

/// Per-thread scratch space.
#[derive(Default)]
pub struct Scratch {
    chords: Vec<Chord>,
    opaque: Vec<Chord>,
    pieces: Vec<Piece>,
    sweep: Sweep,
    source: SourceScratch,
    cands: Vec<LightCandidates>,
    breaks: Vec<f64>,
    ranks: Vec<(f64, u32)>,
}

/// Quadrature rules, computed once per render.
pub struct Rules {
    method: QuadratureMethod,
    tolerance: f64,
    gauss: Rule,
    gauss_half: Option<Rule>,
    kronrod: KronrodPair,
    riemann_n: usize,
}

impl Rules {
    pub fn new(settings: &RenderSettings) -> Rules {
        let n = settings.quadrature_nodes.max(1) as usize;
        let tolerance = settings.effective_tolerance();
        Rules {
            method: settings.quadrature,
            tolerance,
            gauss: gauss_legendre(n),
            gauss_half: (n >= 2).then(|| gauss_legendre(n / 2)),
            kronrod: if tolerance >= 1e-5 {
                KronrodPair::gk7()
            } else {
                KronrodPair::gk15()
            },
            riemann_n: n,
        }
    }
}

/// Render one tile. Pure: the same inputs give the same bits.
pub fn render_tile(scene: &PreparedScene, settings: &RenderSettings, tile: Tile) -> TileImage {
    let rules = Rules::new(settings);
    let mut scratch = Scratch::default();
    let mut pixels = Vec::with_capacity(tile.pixel_count());
    for j in tile.y0..tile.y0 + tile.height {
        for i in tile.x0..tile.x0 + tile.width {
            let p = render_pixel(scene, settings, &rules, i, j, &mut scratch);
            pixels.push(Pixel {
                rgba: [
                    p.rgb[0] as f32,
                    p.rgb[1] as f32,
                    p.rgb[2] as f32,
                    (1.0 - p.transmittance) as f32,
                ],
                error: p.error as f32,
            });
        }
    }
    TileImage { tile, pixels }
}

/// Render tiles in parallel on the current rayon pool; results in input order.
pub fn render_tiles(scene: &PreparedScene, settings: &RenderSettings, tiles: &[Tile]) -> Vec<TileImage> {
    use rayon::prelude::*;
    tiles.par_iter().map(|&t| render_tile(scene, settings, t)).collect()
}

/// Render the whole image in-process (tiles of `tile_size`, in parallel).
pub fn render_image(scene: &PreparedScene, settings: &RenderSettings, tile_size: u32) -> Image {
    let tiles = Tile::grid(scene.width, scene.height, tile_size);
    let mut image = Image::new(scene.width, scene.height);
    for t in render_tiles(scene, settings, &tiles) {
        image.insert(&t);
    }
    image
}

/// A pixel: the mean of its `s²` samples (MODEL.md §7), in f64. The error bound of a
/// mean is the mean of the bounds.
pub fn render_pixel(
    scene: &PreparedScene,
    settings: &RenderSettings,
    rules: &Rules,
    i: u32,
    j: u32,
    scratch: &mut Scratch,
) -> Sample {
    let s = scene.camera.samples_per_axis();
    let mut acc = Sample::default();
    for b in 0..s {
        for a in 0..s {
            let ray = scene.camera.sample_ray(i, j, a, b);
            let r = render_sample(scene, settings, rules, &ray, scratch);
            for c in 0..3 {
                acc.rgb[c] += r.rgb[c];
            }
            acc.transmittance += r.transmittance;
            acc.error += r.error;
            acc.intervals += r.intervals;
            acc.evaluations += r.evaluations;
        }
    }
    let n = (s * s) as f64;
    for c in 0..3 {
        acc.rgb[c] /= n;
    }
    acc.transmittance /= n;
    acc.error /= n;
    acc
}

/// One primary ray: `I = I_B·T(0,∞) + ∫ σ(x)·source(x)·T(0,t) dt` (MODEL.md §3, §4).
pub fn render_sample(
    scene: &PreparedScene,
    settings: &RenderSettings,
    rules: &Rules,
    ray: &Ray,
    sc: &mut Scratch,
) -> Sample {
    let spheres = &scene.spheres;
    // Collect every chord in front of the camera, exactly.
    sc.chords.clear();
    scene.bvh.ray_candidates(ray.origin, ray.dir, f64::INFINITY, |i| {
        let s = &spheres[i as usize];
        if let Some((t_in, t_out)) = chord(ray.origin, ray.dir, s.center, s.radius) {
            if t_out > 0.0 {
                sc.chords.push(Chord {
                    t_in,
                    t_out,
                    index: i,
                    ext: true,
                });
            }
        }
    });
    let k = settings.front_k.count();
    let extended = !scene.lights.is_empty() && k > 0;
    // Front-k: rank by chord entry, ties by index (MODEL.md §4). With k at least the
    // number of chords every chord is extended: the same path as the exact model.
    if extended && k < sc.chords.len() {
        sc.ranks.clear();
        sc.ranks.extend(sc.chords.iter().map(|c| (c.t_in, c.index)));
        sc.ranks
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        sc.ranks.truncate(k);
        sc.ranks.sort_unstable_by_key(|r| r.1);
        for c in sc.chords.iter_mut() {
            c.ext = sc.ranks.binary_search_by_key(&c.index, |r| r.1).is_ok();
        }
    } else if !extended {
        for c in sc.chords.iter_mut() {
            c.ext = false;
        }
    }
    let hit = clip_and_cut(&mut sc.chords, spheres, f64::INFINITY, &mut sc.opaque);
    // A camera inside an opaque particle sees its colour (MODEL.md §5).
    if let Some(h) = hit {
        if h.inside {
            return Sample {
                rgb: mean_color(&sc.opaque, spheres),
                transmittance: 0.0,
                ..Sample::default()
            };
        }
    }
    sc.pieces.clear();
    sc.sweep.pieces(&sc.chords, spheres, &mut sc.pieces);

    if !extended {
        // The closed form of MODEL.md §2: no quadrature at all.
        let background = match hit {
            Some(_) => mean_color(&sc.opaque, spheres),
            None => scene.background,
        };
        let (rgb, tau) = simple_radiance(&sc.pieces, background);
        return Sample {
            rgb,
            transmittance: if hit.is_some() { 0.0 } else { libm::exp(-tau) },
            ..Sample::default()
        };
    }
    let opaque_ext: Vec<bool> = sc.opaque.iter().map(|c| c.ext).collect();
    integrate_extended(scene, rules, ray, hit.map(|h| h.t), &opaque_ext, sc)
}

/// The extended model over the pieces in `sc.pieces`, with the opaque particles of
/// `sc.opaque` (entered at `t_opaque`) at the end.
fn integrate_extended(
    scene: &PreparedScene,
    rules: &Rules,
    ray: &Ray,
    t_opaque: Option<f64>,
    opaque_ext: &[bool],
    sc: &mut Scratch,
) -> Sample {
    let src = scene.source_scene();
    let at = |t: f64| ray.origin + t * ray.dir;
    // The span over which the extended source is needed.
    let mut t_s = f64::INFINITY;
    let mut t_e = f64::NEG_INFINITY;
    for p in sc.pieces.iter().filter(|p| p.sigma_ext > 0.0) {
        t_s = t_s.min(p.t0);
        t_e = t_e.max(p.t1);
    }
    if let Some(t) = t_opaque {
        if opaque_ext.iter().any(|&e| e) {
            t_s = t_s.min(t);
            t_e = t_e.max(t);
        }
    }
    let mut out = Sample::default();
    // Optical depth in front of each piece, and the weight of the extended source.
    let mut w_sum = 0.0;
    {
        let mut tau = 0.0;
        for p in &sc.pieces {
            let od = p.sigma * (p.t1 - p.t0);
            if p.sigma_ext > 0.0 {
                w_sum += libm::exp(-tau) * (p.sigma_ext / p.sigma) * -libm::expm1(-od);
            }
            tau += od;
        }
    }
    // Candidates and break points only where the extended source is needed at all.
    sc.cands.clear();
    sc.breaks.clear();
    if t_s <= t_e {
        let (a, b) = (at(t_s), at(t_e));
        for j in 0..scene.lights.len() {
            let c = src.candidates(a, b, j, CANDIDATE_LIMIT);
            if let Some(ids) = &c.ids {
                for &i in ids {
                    let s = &scene.spheres[i as usize];
                    tangencies(
                        ray.origin,
                        ray.dir,
                        &scene.lights[j].kind,
                        s.center,
                        s.radius,
                        t_s,
                        t_e,
                        &mut sc.breaks,
                    );
                }
            }
            sc.cands.push(c);
        }
        sc.breaks.sort_unstable_by(f64::total_cmp);
        sc.breaks.dedup();
    }

    // The error budget E = tol · L_scale (MODEL.md §6). Once the transmittance left is
    // so small that replacing the source by anything within the bounds changes the
    // result by at most a tenth of E, the rest uses the simple source and that bound is
    // added to the estimate.
    let budget = rules.tolerance * scene.l_scale;
    let range = (0..3).map(|c| scene.hi[c] - scene.lo[c]).fold(0.0f64, f64::max);
    let cutoff = 0.1 * budget;
    let density = if w_sum > 0.0 { 0.9 * budget / w_sum } else { 0.0 };
    let mut tau = 0.0;
    let mut cut = false;
    let pieces = std::mem::take(&mut sc.pieces);
    for p in &pieces {
        let trans = libm::exp(-tau);
        let od = p.sigma * (p.t1 - p.t0);
        let theta = -libm::expm1(-od);
        if !cut && p.sigma_ext > 0.0 && trans * range <= cutoff {
            cut = true;
            out.error += trans * range;
        }
        if p.sigma_ext > 0.0 && !cut {
            let frac = p.sigma_ext / p.sigma;
            let (j, err) = integrate_piece(
                &src,
                rules,
                ray,
                p,
                theta,
                density,
                range,
                &sc.breaks,
                &sc.cands,
                &mut sc.source,
                &mut out,
            );
            for c in 0..3 {
                out.rgb[c] += trans * (frac * j[c] + p.emit_simple[c] / p.sigma * theta);
            }
            out.error += trans * frac * err;
        } else {
            // The simple source (all of it, if cut off).
            for c in 0..3 {
                out.rgb[c] += trans * p.color[c] * theta;
            }
        }
        tau += od;
    }
    sc.pieces = pieces;
    let trans = libm::exp(-tau);
    match t_opaque {
        Some(t) => {
            // T(0, t_e) · S_opaque(x_e), the mean over opaque particles entered together.
            let x_e = at(t);
            let mut sum = [0.0; 3];
            let opaque = std::mem::take(&mut sc.opaque);
            for (o, &ext) in opaque.iter().zip(opaque_ext) {
                let v = if ext && !cut {
                    out.evaluations += 1;
                    src.source_opaque(x_e, ray.dir, o.index, &sc.cands, &mut sc.source)
                } else {
                    scene.spheres[o.index as usize].color
                };
                for c in 0..3 {
                    sum[c] += v[c];
                }
            }
            let n = opaque.len() as f64;
            sc.opaque = opaque;
            for c in 0..3 {
                out.rgb[c] += trans * sum[c] / n;
            }
            out.transmittance = 0.0;
        }
        None => {
            for c in 0..3 {
                out.rgb[c] += trans * scene.background[c];
            }
            out.transmittance = trans;
        }
    }
    out
}

/// `J_k = ∫_0^{Θ_k} S(x(t(w))) dw` with `t(w) = t_k − log1p(−w)/σ_k` (MODEL.md §6), and
/// a bound on its error (largest channel). `density` is the error allowed per unit `w`.
#[allow(clippy::too_many_arguments)]
fn integrate_piece(
    src: &SourceScene<'_>,
    rules: &Rules,
    ray: &Ray,
    p: &Piece,
    theta: f64,
    density: f64,
    range: f64,
    breaks: &[f64],
    cands: &[LightCandidates],
    scratch: &mut SourceScratch,
    stats: &mut Sample,
) -> ([f64; 3], f64) {
    let t_of_w = |w: f64| (p.t0 - libm::log1p(-w) / p.sigma).clamp(p.t0, p.t1);
    let w_of_t = |t: f64| -libm::expm1(-p.sigma * (t - p.t0));
    let evaluations = std::cell::Cell::new(0u32);
    let mut eval = |w: f64| {
        evaluations.set(evaluations.get() + 1);
        src.source(ray.origin + t_of_w(w) * ray.dir, cands, scratch)
    };
    let mut total = [0.0; 3];
    let mut err = 0.0;
    if rules.method == QuadratureMethod::Riemann {
        // The seed's eq. 13 in t: n equal steps, the integrand at each step's start.
        // The estimate compares with the n/2-step sum on every other node.
        let n = rules.riemann_n;
        let mut eval_t = |t: f64| {
            evaluations.set(evaluations.get() + 1);
            src.source(ray.origin + t * ray.dir, cands, scratch)
        };
        let dt = (p.t1 - p.t0) / n as f64;
        let mut half = [0.0; 3];
        for i in 0..n {
            let t = p.t0 + i as f64 * dt;
            let s = eval_t(t);
            let g = p.sigma * libm::exp(-p.sigma * (t - p.t0)) * dt;
            for c in 0..3 {
                total[c] += g * s[c];
                if i % 2 == 0 {
                    half[c] += 2.0 * g * s[c];
                }
            }
        }
        stats.intervals += 1;
        stats.evaluations += evaluations.get();
        err = if n >= 2 {
            (0..3).map(|c| (total[c] - half[c]).abs()).fold(0.0, f64::max)
        } else {
            theta * range
        };
        return (total, err);
    }
    // Sub-intervals between break points, in w; an end at a tangency is smoothed.
    let lo = breaks.partition_point(|&t| t <= p.t0);
    let hi = breaks.partition_point(|&t| t < p.t1);
    let mut edges: Vec<(f64, bool)> = Vec::with_capacity(hi - lo + 2);
    edges.push((0.0, false));
    for &t in &breaks[lo..hi] {
        let w = w_of_t(t);
        if w > edges.last().map_or(0.0, |e| e.0) && w < theta {
            edges.push((w, true));
        }
    }
    edges.push((theta, false));
    for pair in edges.windows(2) {
        let ((wa, sa), (wb, sb)) = (pair[0], pair[1]);
        if wb <= wa {
            continue;
        }
        let map = Substitution {
            wa,
            wb,
            left: sa,
            right: sb,
        };
        let (v, e) = match rules.method {
            QuadratureMethod::Gauss => {
                stats.intervals += 1;
                let full = apply_rule(&rules.gauss.nodes, &rules.gauss.weights, 0.0, 1.0, &map, &mut eval);
                let e = match &rules.gauss_half {
                    Some(h) => {
                        let coarse = apply_rule(&h.nodes, &h.weights, 0.0, 1.0, &map, &mut eval);
                        (0..3).map(|c| (full[c] - coarse[c]).abs()).fold(0.0, f64::max)
                    }
                    None => (wb - wa) * range,
                };
                (full, e)
            }
            _ => adaptive(
                &rules.kronrod,
                &map,
                0.0,
                1.0,
                density,
                0,
                &mut eval,
                &mut stats.intervals,
            ),
        };
        for c in 0..3 {
            total[c] += v[c];
        }
        err += e;
    }
    stats.evaluations += evaluations.get();
    (total, err)
}

/// The map from `u ∈ [0, 1]` to `w ∈ [wa, wb]`, smoothing tangency ends.
struct Substitution {
    wa: f64,
    wb: f64,
    left: bool,
    right: bool,
}

impl Substitution {
    #[inline]
    fn map(&self, u: f64) -> (f64, f64) {
        let (s, ds) = match (self.left, self.right) {
            (true, true) => smooth_step(u),
            (true, false) => smooth_left(u),
            (false, true) => smooth_right(u),
            (false, false) => (u, 1.0),
        };
        let h = self.wb - self.wa;
        (self.wa + h * s, h * ds)
    }
}

/// `∫_{ua}^{ub} S(w(u)) w'(u) du` by the rule `(nodes, weights)` on `[0, 1]`.
fn apply_rule(
    nodes: &[f64],
    weights: &[f64],
    ua: f64,
    ub: f64,
    map: &Substitution,
    f: &mut impl FnMut(f64) -> [f64; 3],
) -> [f64; 3] {
    let h = ub - ua;
    let mut acc = [0.0; 3];
    for (&x, &wt) in nodes.iter().zip(weights) {
        if wt == 0.0 {
            continue;
        }
        let (w, dw) = map.map(ua + h * x);
        let s = f(w);
        for c in 0..3 {
            acc[c] += wt * h * dw * s[c];
        }
    }
    acc
}

/// Adaptive Gauss–Kronrod on `[ua, ub]`: accept when `|K − G|` is within `density`
/// times the interval's width in `w`, else bisect (at most 40 levels deep). Decisions
/// depend only on computed values, so the result is deterministic (MODEL.md §6).
#[allow(clippy::too_many_arguments)]
fn adaptive(
    pair: &KronrodPair,
    map: &Substitution,
    ua: f64,
    ub: f64,
    density: f64,
    depth: u32,
    f: &mut impl FnMut(f64) -> [f64; 3],
    intervals: &mut u32,
) -> ([f64; 3], f64) {
    let h = ub - ua;
    let mut k = [0.0; 3];
    let mut g = [0.0; 3];
    for i in 0..pair.nodes.len() {
        let (w, dw) = map.map(ua + h * pair.nodes[i]);
        let s = f(w);
        for c in 0..3 {
            k[c] += pair.kronrod[i] * h * dw * s[c];
            g[c] += pair.gauss[i] * h * dw * s[c];
        }
    }
    *intervals += 1;
    let err = (0..3).map(|c| (k[c] - g[c]).abs()).fold(0.0, f64::max);
    let width_w = map.map(ub).0 - map.map(ua).0;
    if err <= density * width_w || depth >= 40 || h <= 1e-15 {
        return (k, err);
    }
    let mid = ua + 0.5 * h;
    let (a, ea) = adaptive(pair, map, ua, mid, density, depth + 1, f, intervals);
    let (b, eb) = adaptive(pair, map, mid, ub, density, depth + 1, f, intervals);
    ([a[0] + b[0], a[1] + b[1], a[2] + b[2]], ea + eb)
}
