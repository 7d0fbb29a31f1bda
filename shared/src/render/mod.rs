//! Rendering: the primary integral of MODEL.md §3 per sample, pixels, tiles.
//!
//! `render_tile(&PreparedScene, &RenderSettings, Tile) -> TileImage` is pure and
//! synchronous: no I/O, no clock, no shared mutable state. Parallelism is the caller's
//! ([`render_tiles`] uses rayon over tiles); a pixel never depends on it (MODEL.md §8).
//!
//! - [`prepare`]: the scene made ready to render.
//! - `integrate`: the extended model's quadrature over one primary ray.
//! - [`primary`]: where a primary ray may stop (opaque chord, optical depth).
//! - `bundle`: the rays of a block of pixels share one walk of the tree.
//! - here: the drivers (tiles, pixels, samples) and the primary ray's chords.

mod bundle;
mod integrate;
pub mod prepare;
pub mod primary;

use serde::Serialize;

use crate::camera::{sideways_bound, Ray};
use crate::geometry::{chord_hit, U};
use crate::image::{Image, Pixel, Tile, TileImage};
use crate::model::{
    clip_and_cut_between, mean_color, simple_radiance, Chord, LightCandidates, Piece, SourceScratch, Sweep,
};
use crate::quadrature::{gauss_legendre, nested, Rule};
use crate::settings::{QuadratureMethod, RenderSettings};

use bundle::{Bundle, Shape};
use integrate::integrate_extended;
pub use prepare::{l_scale, length_scale, Effects, PreparedScene};
use primary::FrontStop;

/// One sample's result, in f64.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Sample {
    pub rgb: [f64; 3],
    /// `T(0, ∞)` along the primary ray.
    pub transmittance: f64,
    /// A bound on `|rgb − rgb_exact|` (largest channel, radiance units) against the
    /// real-number model: geometry, arithmetic, quadrature and cut-offs (docs/MODEL.md
    /// §8). Never a bare 0 where the image is not black.
    pub error: f64,
    /// Part of `error` rests on an estimate (a Gauss–Kronrod or Gauss difference times
    /// a safety factor) rather than a proof (docs/MODEL.md §9.6).
    pub estimated: bool,
    /// Quadrature intervals (summed over the lights, each integrated on its own) and
    /// light evaluations `L_j(x)` used, one secondary ray each, for cost reports.
    pub intervals: u32,
    pub evaluations: u32,
}

/// Per-thread scratch space.
#[derive(Default)]
pub struct Scratch {
    pub(crate) chords: Vec<Chord>,
    /// Spheres the computed primary ray just misses but the real one may cross, and
    /// where (the closest approach's parameter).
    pub(crate) near: Vec<u32>,
    pub(crate) near_t: Vec<f64>,
    /// The optical-depth lower bounds of [`primary::FrontStop`].
    pub(crate) depth: Vec<(f64, f64)>,
    pub(crate) opaque: Vec<Chord>,
    pub(crate) pieces: Vec<Piece>,
    pub(crate) sweep: Sweep,
    pub(crate) source: SourceScratch,
    pub(crate) cands: Vec<LightCandidates>,
    /// Per light, the break points of `L_j` in the current piece, sorted.
    pub(crate) breaks: Vec<Vec<f64>>,
    pub(crate) ranks: Vec<(f64, u32)>,
    pub(crate) bundle: Bundle,
    pub(crate) taus: Vec<f64>,
}

/// Quadrature rules, computed once per render.
pub struct Rules {
    pub(crate) method: QuadratureMethod,
    pub(crate) tolerance: f64,
    pub(crate) gauss: Rule,
    pub(crate) gauss_half: Option<Rule>,
    /// The highest rung of the nested rules (`quadrature::nested`) the lit integral
    /// climbs on an interval before it bisects: P31, or K7 at `preview` (tolerance 1e-2
    /// and looser), where G3/K7 and bisection suffice.
    pub(crate) top_rung: usize,
    pub(crate) riemann_n: usize,
    /// Stop primary rays early (render/primary.rs). Always on in renders; off only to
    /// compare against the exhaustive walk (tests, benchmarks).
    pub early_exit: bool,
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
            top_rung: if tolerance >= 1e-2 { nested::K7 } else { nested::P31 },
            riemann_n: n,
            early_exit: true,
        }
    }
}

/// Render one tile. Pure: the same inputs give the same bits.
///
/// By bundles of rays ([`render_block`]), which give every pixel the bits of
/// [`render_pixel`] (docs/PERFORMANCE-14.md, "Issue 14: bundles of primary rays").
pub fn render_tile(scene: &PreparedScene, settings: &RenderSettings, tile: Tile) -> TileImage {
    scene.ready_for(settings);
    let rules = Rules::new(settings);
    let mut scratch = Scratch::default();
    let mut samples = Vec::with_capacity(tile.pixel_count());
    render_block(
        scene,
        settings,
        &rules,
        (tile.x0, tile.y0, tile.width, tile.height),
        &mut scratch,
        &mut samples,
    );
    let pixels = samples
        .iter()
        .map(|p| Pixel::from_f64(p.rgb, 1.0 - p.transmittance, p.error, p.estimated))
        .collect();
    TileImage { tile, pixels }
}

/// Block edge in pixels for `s` samples per axis: some 8×8 rays a bundle.
///
/// Measured (docs/PERFORMANCE-14.md, "Issue 14: bundles of primary rays"): on the 1080p
/// perf cloud, edges of 4, 6, 8 and 16 rays took 1.65, 1.61, 0.95 and 1.27 s against
/// 2.0–2.1 s ray by ray; on the dense mixed cloud 8 is level with single rays. Smaller
/// blocks pay their cone walk and reference ray over too few rays, larger ones test
/// every ray against too many candidates.
fn block_size(s: u32) -> u32 {
    (8 / s.max(1)).max(1)
}

/// The pixels of the rectangle `(x0, y0, w, h)` into `out`, row by row, the rays of
/// each block of neighbouring pixels as one bundle (render/bundle.rs): the same bits
/// as [`render_pixel`] for each pixel alone.
pub fn render_block(
    scene: &PreparedScene,
    settings: &RenderSettings,
    rules: &Rules,
    rect: (u32, u32, u32, u32),
    sc: &mut Scratch,
    out: &mut Vec<Sample>,
) {
    let (x0, y0, w, h) = rect;
    out.clear();
    out.resize((w * h) as usize, Sample::default());
    let s = scene.camera.samples_per_axis();
    let b = block_size(s);
    let cam = &scene.camera;
    let mut bundle = std::mem::take(&mut sc.bundle);
    for by in (0..h).step_by(b as usize) {
        for bx in (0..w).step_by(b as usize) {
            let (i0, j0) = (x0 + bx, y0 + by);
            let (i1, j1) = ((i0 + b).min(x0 + w), (j0 + b).min(y0 + h));
            let rays = (i1 - i0) * (j1 - j0) * s * s;
            let use_bundle = rays > 1 && scene.bvh.node_count() > 1;
            if use_bundle {
                let corners = [
                    cam.sample_ray(i0, j0, 0, 0),
                    cam.sample_ray(i1 - 1, j0, s - 1, 0),
                    cam.sample_ray(i0, j1 - 1, 0, s - 1),
                    cam.sample_ray(i1 - 1, j1 - 1, s - 1, s - 1),
                ];
                let shape = Shape::around(cam.projection(), &corners);
                let depth = bundle_depth(
                    scene,
                    settings,
                    rules,
                    &cam.sample_ray((i0 + i1) / 2, (j0 + j1) / 2, s / 2, s / 2),
                    sc,
                );
                bundle.collect(scene, &shape, depth);
            }
            for j in j0..j1 {
                for i in i0..i1 {
                    let px = pixel_mean(scene, |a, b| {
                        let ray = cam.sample_ray(i, j, a, b);
                        render_sample_in(scene, settings, rules, &ray, use_bundle.then_some(&bundle), sc)
                    });
                    out[((j - y0) * w + (i - x0)) as usize] = px;
                }
            }
        }
    }
    sc.bundle = bundle;
}

/// How deep a bundle collects: a guess from one of its rays, walked alone, at four
/// times as far into the medium as it went (at least 64 radii). Only speed depends on
/// it: a ray that would go deeper walks the tree alone.
fn bundle_depth(scene: &PreparedScene, settings: &RenderSettings, rules: &Rules, ray: &Ray, sc: &mut Scratch) -> f64 {
    let lam_eye = scene.camera.origin_uncertainty(ray);
    let mut front = FrontStop::new(
        tau_stop(settings, rules),
        scene.max_radius,
        lam_eye,
        std::mem::take(&mut sc.depth),
    );
    collect_tree(scene, rules, ray, lam_eye, &mut front, sc);
    let stop = front.cull_limit();
    sc.depth = front.into_scratch();
    if !stop.is_finite() {
        return f64::INFINITY;
    }
    let t0 = sc
        .chords
        .iter()
        .map(|c| c.t_in)
        .fold(f64::INFINITY, f64::min)
        .max(0.0)
        .min(stop);
    t0 + (4.0 * (stop - t0)).max(64.0 * scene.max_radius)
}

/// Render tiles in parallel on the current rayon pool; results in input order.
pub fn render_tiles(scene: &PreparedScene, settings: &RenderSettings, tiles: &[Tile]) -> Vec<TileImage> {
    use rayon::prelude::*;
    // What a lit render reads, built once on the whole pool before the tiles start.
    scene.ready_for(settings);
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
/// mean is the mean of the bounds plus the mean's rounding.
pub fn render_pixel(
    scene: &PreparedScene,
    settings: &RenderSettings,
    rules: &Rules,
    i: u32,
    j: u32,
    scratch: &mut Scratch,
) -> Sample {
    pixel_mean(scene, |a, b| {
        let ray = scene.camera.sample_ray(i, j, a, b);
        render_sample(scene, settings, rules, &ray, scratch)
    })
}

/// The mean of a pixel's samples `sample(a, b)`, in the fixed order of MODEL.md §7.
#[inline]
fn pixel_mean(scene: &PreparedScene, mut sample: impl FnMut(u32, u32) -> Sample) -> Sample {
    let s = scene.camera.samples_per_axis();
    let mut acc = Sample::default();
    for b in 0..s {
        for a in 0..s {
            let r = sample(a, b);
            for c in 0..3 {
                acc.rgb[c] += r.rgb[c];
            }
            acc.transmittance += r.transmittance;
            acc.error += r.error;
            acc.estimated |= r.estimated;
            acc.intervals += r.intervals;
            acc.evaluations += r.evaluations;
        }
    }
    let n = (s * s) as f64;
    for c in 0..3 {
        acc.rgb[c] /= n;
    }
    acc.transmittance /= n;
    // The mean's own rounding (n additions and a division) on top of the mean bound.
    acc.error = acc.error / n + (n + 2.0) * U * scene.l_scale;
    acc
}

/// One primary ray: `I = I_B·T(0,∞) + ∫ σ(x)·source(x)·T(0,t) dt` (MODEL.md §3, §4),
/// with its error bound (docs/MODEL.md §9).
///
/// The ray is rebased at the first chord it meets (docs/MODEL.md §9.1): its origin
/// moves to `o' = o + t_r·d` (one correctly rounded fused multiply–add per coordinate)
/// and every chord is computed again from there, so that chords far from the camera are
/// differences of small numbers, not of two large, nearly equal ray parameters.
pub fn render_sample(
    scene: &PreparedScene,
    settings: &RenderSettings,
    rules: &Rules,
    ray: &Ray,
    sc: &mut Scratch,
) -> Sample {
    render_sample_in(scene, settings, rules, ray, None, sc)
}

/// `τ*` of these settings (render/primary.rs), `∞` without early exit.
fn tau_stop(settings: &RenderSettings, rules: &Rules) -> f64 {
    if rules.early_exit {
        primary::stop_depth(settings.effective_tolerance(), TRUNCATION_SHARE)
    } else {
        f64::INFINITY
    }
}

/// Test sphere `i` against the ray; a chord goes to `sc.chords` (and `front`), a near
/// miss to `sc.near`.
#[inline(always)]
fn test_sphere(scene: &PreparedScene, ray: &Ray, lam_eye: f64, i: u32, front: &mut FrontStop, sc: &mut Scratch) {
    let s = &scene.spheres[i as usize];
    if let Some(h) = chord_hit(ray.origin, ray.dir, s.center, s.radius, lam_eye) {
        if h.t_out + h.err > 0.0 {
            if h.half > 0.0 && h.t_out > 0.0 {
                sc.chords.push(Chord::from_hit(&h, i, true));
                front.add(&h, s.sigma);
            } else {
                sc.near.push(i);
                sc.near_t.push(h.t_in);
            }
        }
    }
}

/// Collect the ray's chords and near misses front to back through the tree, until the
/// stop point (render/primary.rs).
fn collect_tree(
    scene: &PreparedScene,
    rules: &Rules,
    ray: &Ray,
    lam_eye: f64,
    front: &mut FrontStop,
    sc: &mut Scratch,
) {
    sc.chords.clear();
    sc.near.clear();
    sc.near_t.clear();
    // The tree's coarse test passes every sphere the line comes within lam_eye of: all
    // that chord_hit can report as a chord or a near miss.
    scene
        .bvh
        .ray_ordered(ray.origin, ray.dir, lam_eye, f64::INFINITY, |prims| {
            for &i in prims {
                test_sphere(scene, ray, lam_eye, i, front, sc);
            }
            front.settle();
            if rules.early_exit {
                front.cull_limit()
            } else {
                f64::INFINITY
            }
        });
}

/// The same from a bundle's candidates, in key order; `false` where the list ends
/// before the ray may stop (the caller walks the tree instead).
fn collect_bundle(
    scene: &PreparedScene,
    rules: &Rules,
    ray: &Ray,
    lam_eye: f64,
    bundle: &Bundle,
    front: &mut FrontStop,
    sc: &mut Scratch,
) -> bool {
    sc.chords.clear();
    sc.near.clear();
    sc.near_t.clear();
    let mut limit = f64::INFINITY;
    // The tree walk's coarse test first, as for a leaf's spheres (collect_tree), four
    // candidates at a time. The keys are sorted: once one passes the limit, every later
    // one does.
    let line = scene.bvh.line_filter(ray.origin, ray.dir, lam_eye);
    for (group, g4) in bundle.cands.chunks(4).zip(&bundle.geo4) {
        if group[0].0 > limit {
            return true;
        }
        let mut mask = line.may_meet4(g4);
        while mask != 0 {
            let (key, i, _) = group[mask.trailing_zeros() as usize];
            mask &= mask - 1;
            if key > limit {
                return true;
            }
            test_sphere(scene, ray, lam_eye, i, front, sc);
            front.settle();
            if rules.early_exit {
                limit = front.cull_limit();
            }
        }
    }
    limit <= bundle.depth
}

/// [`render_sample`], the chords taken from `bundle` where given (the same chords as
/// the tree gives, so the same bits).
fn render_sample_in(
    scene: &PreparedScene,
    settings: &RenderSettings,
    rules: &Rules,
    ray: &Ray,
    bundle: Option<&Bundle>,
    sc: &mut Scratch,
) -> Sample {
    let spheres = &scene.spheres;
    let lam_eye = scene.camera.origin_uncertainty(ray);
    let k = settings.front_k.count();
    let extended = !scene.lights.is_empty() && k > 0;
    // Collect the chords in front of the camera, and the near misses, front to back
    // until the stop point (render/primary.rs): nothing behind the first opaque chord
    // is visible, and behind an optical depth of τ* nothing can matter within this
    // share of the budget (docs/MODEL.md §9.7).
    let tau_stop = tau_stop(settings, rules);
    let mut front = FrontStop::new(tau_stop, scene.max_radius, lam_eye, std::mem::take(&mut sc.depth));
    let done = match bundle {
        Some(b) => collect_bundle(scene, rules, ray, lam_eye, b, &mut front, sc),
        None => false,
    };
    if !done {
        front = FrontStop::new(tau_stop, scene.max_radius, lam_eye, front.into_scratch());
        collect_tree(scene, rules, ray, lam_eye, &mut front, sc);
    }
    // Keep what starts by the keep limit: the same set whatever the tree handed over
    // beyond it.
    let keep = if rules.early_exit {
        front.keep_limit()
    } else {
        f64::INFINITY
    };
    let t_stop = front.stopped_by_depth().then(|| front.stop());
    sc.depth = front.into_scratch();
    if keep < f64::INFINITY {
        sc.chords.retain(|c| c.t_in <= keep);
        let mut n = 0;
        for m in 0..sc.near.len() {
            if sc.near_t[m] <= keep {
                sc.near[n] = sc.near[m];
                n += 1;
            }
        }
        sc.near.truncate(n);
    }
    // In (t_in, index) order, and the near misses by index: every sum below then has
    // one order, whatever order the tree (or a packet) found them in (MODEL.md §8).
    crate::model::sort_chords(&mut sc.chords);
    sc.near.sort_unstable();
    // Rebase at the first entry in front of the camera (none where the camera is inside
    // a chord: the ray must start where it starts).
    let t_r = sc.chords.iter().map(|c| c.t_in).fold(f64::INFINITY, f64::min);
    let (ray, lam0, d_min) = if t_r > 0.0 && t_r.is_finite() {
        let o = ray.origin;
        let d = ray.dir;
        let o2 = glam::DVec3::new(
            libm::fma(t_r, d.x, o.x),
            libm::fma(t_r, d.y, o.y),
            libm::fma(t_r, d.z, o.z),
        );
        // The origin's, the direction's over t_r, and the rounding of o' (u|o'_c| per
        // coordinate, of which only the part across the ray counts).
        let o2_abs = o2.abs();
        let lam = lam_eye
            + scene.camera.direction_uncertainty() * t_r
            + 2.0 * U * sideways_bound(o2_abs, d).min(o2_abs.max_element());
        let moved = Ray { origin: o2, dir: d };
        let mut k = 0;
        for n in 0..sc.chords.len() {
            let c = sc.chords[n];
            let s = &spheres[c.index as usize];
            match chord_hit(o2, d, s.center, s.radius, lam) {
                Some(h) if h.half > 0.0 => {
                    sc.chords[k] = Chord::from_hit(&h, c.index, true);
                    k += 1;
                }
                Some(_) => sc.near.push(c.index),
                None => {}
            }
        }
        sc.chords.truncate(k);
        (moved, lam, -t_r)
    } else {
        (*ray, lam_eye, 0.0)
    };
    // The geometry's share of the bound (docs/MODEL.md §9.2): each chord's end points
    // may be off by err, each near miss may be a chord of half-length err.
    let mut g = 0.0;
    for c in &sc.chords {
        let s = &spheres[c.index as usize];
        if !s.is_opaque() {
            g += (2.0 * s.sigma * c.err).min(1.0);
        }
    }
    for &i in &sc.near {
        let s = &spheres[i as usize];
        if let Some(h) = chord_hit(ray.origin, ray.dir, s.center, s.radius, lam0) {
            g += (2.0 * s.sigma * h.err).min(1.0);
        }
    }
    // Front-k: rank by chord entry, unclipped, ties by index (MODEL.md §4). With k at
    // least the number of chords every chord is extended: the same path as the exact
    // model.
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
    // Where the optical depth stopped the ray, cut it there (in the rebased frame, with
    // a margin past the rounding of the shift) and count the rest as the tail.
    let d_max = match t_stop {
        Some(t) => t + d_min + 1e-12 * (t.abs() + d_min.abs() + ray.origin.abs().max_element()),
        None => f64::INFINITY,
    };
    let hit = clip_and_cut_between(&mut sc.chords, spheres, d_min, d_max, &mut sc.opaque);
    // The tail behind a depth stop: replaced by the background, and its transmittance
    // by T(0, d_max); both within T(0, d_max) ≤ e^{−τ*} of the truth, in units of
    // L_scale (alpha's too, docs/MODEL.md §9.7).
    let tail = match (t_stop, hit) {
        (Some(_), None) => truncation_error(tau_stop, scene.l_scale),
        _ => 0.0,
    };
    if hit.is_some() {
        // The opaque entry may be off by its chord's error: the medium in front of it
        // (at most every chord's σ) by as much.
        let e = sc.opaque.iter().map(|c| c.err).fold(0.0, f64::max);
        let front: f64 = sc.chords.iter().map(|c| spheres[c.index as usize].sigma).sum();
        g += (e * front).min(1.0);
    }
    let geometry = scene.range * g.min(1.0);
    // A camera inside an opaque particle sees its colour (MODEL.md §5).
    if let Some(h) = hit {
        if h.inside {
            return Sample {
                rgb: mean_color(&sc.opaque, spheres),
                transmittance: 0.0,
                error: geometry + 4.0 * U * scene.l_scale,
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
        let r = simple_radiance(&sc.pieces, background);
        return Sample {
            rgb: r.l,
            transmittance: if hit.is_some() { 0.0 } else { r.t },
            error: geometry + tail + r.error(scene.range, scene.l_scale),
            ..Sample::default()
        };
    }
    let mut out = integrate_extended(scene, rules, &ray, lam0, hit.map(|h| h.t), sc);
    out.error += geometry + tail;
    out
}

/// The share of the pixel's budget `tol · L_scale` that the truncation of a primary
/// ray behind an optical depth of `τ*` may take (docs/MODEL.md §9.7).
pub const TRUNCATION_SHARE: f64 = 0.01;

/// What replacing the rest of a ray behind optical depth `τ*` by the background can
/// change: the rest is `T·X` with `T ≤ e^{−τ*}` and `X` within the input bounds, and
/// the transmittance is off by at most `T` too, so `e^{−τ*} · L_scale` bounds both the
/// radiance (every channel differs by at most `T·range ≤ T·L_scale`) and, divided by
/// `L_scale`, alpha; rounded up.
pub fn truncation_error(tau_stop: f64, l_scale: f64) -> f64 {
    libm::exp(-tau_stop) * (1.0 + 1e-9) * l_scale
}
