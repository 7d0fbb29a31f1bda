//! The extended model's source term (MODEL.md §3, §5): the lights, the radiance
//! `L_j(x)` that reaches a point along its secondary ray (global shadows of every
//! particle on the way), the mean `S(x) = (1/m) Σ_j L_j(x)`, and the opaque limit
//! `S_opaque` of §5.

use glam::DVec3;

use super::batch::BatchChords;
use super::candidates::{entry_base, LightCandidates};
use super::medium::{clip_and_cut_between, clip_between, mean_color, Chord, OpaqueHit, Radiance};
use super::shadow::{stop_weight, SecondarySweep, SweepEnd};
use crate::bvh::Bvh;
use crate::geometry::{chord_hit, Hit, Sphere, U};
use crate::lightgrid::LightGrid;
use crate::quadrature::{Item, Substitution, WeightedScratch};

/// A light as the model uses it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LightKind {
    /// Unit direction *towards* the light (`−ω`).
    Directional {
        to_light: DVec3,
    },
    Point {
        position: DVec3,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelLight {
    pub kind: LightKind,
    pub intensity: [f64; 3],
}

impl ModelLight {
    /// The secondary ray from `x` towards the light: unit direction and length `D`
    /// (`∞` for a directional light). `None` where `x` is the point light's position.
    #[inline]
    pub fn secondary(&self, x: DVec3) -> Option<(DVec3, f64)> {
        match self.kind {
            LightKind::Directional { to_light } => Some((to_light, f64::INFINITY)),
            LightKind::Point { position } => {
                let v = position - x;
                let len = v.length();
                if len > 0.0 {
                    Some((v / len, len))
                } else {
                    None
                }
            }
        }
    }
}

/// Everything the source term needs: the scene's spheres, tree, lights and their grids.
pub struct SourceScene<'a> {
    pub spheres: &'a [Sphere],
    pub bvh: &'a Bvh,
    pub lights: &'a [ModelLight],
    /// One per light where it could be built (`lightgrid.rs`); may be empty.
    pub grids: &'a [Option<LightGrid>],
    /// A secondary ray that walks the tree stops where its transmittance falls to this
    /// (0: never); see [`SourceScene::light_radiance`].
    pub walk_stop: f64,
    /// `max_c (hi_c − lo_c)` over the inputs, and `L_scale` (MODEL.md §5, §6): what the
    /// error terms of docs/MODEL.md §9 are weighted by.
    pub range: f64,
    pub l_scale: f64,
}

/// A secondary ray's segment is rebased at its first chord where that chord starts more
/// than this many radii of its smallest sphere away (docs/MODEL.md §9.1): there the end
/// points near `s` would lose `log2(ratio)` bits of the overlaps' lengths (whole chords
/// keep theirs anyway, from the half-length). Grazing chords do not trigger it.
pub const REBASE_RATIO: f64 = 4096.0;

/// Scratch space for source evaluations, reused across samples.
#[derive(Default)]
pub struct SourceScratch {
    pub(crate) chords: Vec<Chord>,
    pub(crate) opaque: Vec<Chord>,
    pub(crate) sweep: SecondarySweep,
    /// One chord list per ray of a batch (`model::batch`).
    pub(crate) batch: BatchChords,
    /// The lit integral's working storage (`render::integrate`), kept here to be reused.
    pub(crate) lit: LitScratch,
}

/// Working storage of the weight-driven lit integral, reused across samples.
#[derive(Default)]
pub struct LitScratch {
    /// The items (piece, light) and their `(piece, light)` indices.
    pub(crate) items: Vec<Item>,
    pub(crate) keys: Vec<(u32, u32)>,
    /// Per item, its slot in `pool` once expanded.
    pub(crate) slots: Vec<u32>,
    pub(crate) pool: Vec<LightCandidates>,
    pub(crate) used: usize,
    pub(crate) breaks: Vec<f64>,
    pub(crate) subs: Vec<Substitution>,
    pub(crate) weighted: WeightedScratch,
}

/// [`SourceScene::secondary_chords`] for one candidate `i`: its chord into `out` where it
/// meets `(s_a, s_b)`, its error (and a near miss's) into `g`.
#[inline(always)]
fn secondary_test(
    spheres: &[Sphere],
    i: u32,
    x: DVec3,
    l: DVec3,
    (s_a, s_b): (f64, f64),
    lam0: f64,
    out: &mut Vec<Chord>,
    g: &mut f64,
) {
    let s = &spheres[i as usize];
    record_hit(s, i, chord_hit(x, l, s.center, s.radius, lam0), (s_a, s_b), out, g);
}

/// The second half of [`secondary_test`]: the chord `hit` of sphere `s` (index `i`) into
/// `out` where it meets `(s_a, s_b)`, its error (and a near miss's) into `g`.
#[inline(always)]
pub(crate) fn record_hit(
    s: &Sphere,
    i: u32,
    hit: Option<Hit>,
    (s_a, s_b): (f64, f64),
    out: &mut Vec<Chord>,
    g: &mut f64,
) {
    if let Some(h) = hit {
        // Moving one end by err changes the optical depth by σ·err at most; an opaque
        // chord's entry is counted where the ray stops, its near miss as a whole range
        // (min(1, ∞) = 1).
        let counts = !(h.half > 0.0 && s.is_opaque());
        if counts && h.t_out + h.err > s_a && h.t_in - h.err < s_b {
            *g += (2.0 * s.sigma * h.err).min(1.0);
        }
        if h.half > 0.0 && h.t_out > s_a && h.t_in < s_b {
            out.push(Chord::from_hit(&h, i, true));
        }
    }
}

/// Where a listed secondary ray may stop collecting chords (docs/MODEL.md §9.8): the list
/// is in order of entry key, so once the lower bound `base + k_n − margin` on where
/// candidate `n` (and every later one) may start lies beyond an opaque entry found, the
/// rest cannot change the value.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Trim {
    /// [`entry_base`] of this ray.
    pub base: f64,
    /// Covers the rounding of the keys and the base, and the ray's lateral uncertainty.
    pub margin: f64,
}

impl Trim {
    /// For the secondary ray from `x` (direction `l`, length `d`, lateral uncertainty
    /// `lam0`) over the ordered list `cands`. The keys and the base are each within a few
    /// u of their scale; the margin is far above that, and takes in how far `x` may lie
    /// from the real point.
    pub(crate) fn new(cands: &LightCandidates, kind: &LightKind, x: DVec3, l: DVec3, d: f64, lam0: f64) -> Trim {
        let (_, scale) = cands.keys();
        let reach = if d.is_finite() { d } else { 0.0 };
        Trim {
            base: entry_base(kind, x, l, d),
            margin: lam0 + 1e-9 * (scale + 2.0 * x.abs().max_element() + reach),
        }
    }
}

/// The lateral uncertainty of the secondary ray from `x` (itself `lam_x` off) towards
/// `light`: the direction towards a point light carries the rounding of `P − x`
/// (docs/MODEL.md §9.1).
#[inline]
pub(crate) fn secondary_lam(light: &ModelLight, x: DVec3, lam_x: f64) -> f64 {
    match light.kind {
        LightKind::Directional { .. } => lam_x,
        LightKind::Point { position } => lam_x + 2.0 * U * (x.abs().max_element() + position.abs().max_element()),
    }
}

impl SourceScene<'_> {
    /// Collect the chords of the secondary ray `x + s·l` that meet `s ∈ (s_a, s_b)`, a
    /// segment of its length (`0 ≤ s_a < s_b ≤ d`), from `cands` (or the tree), leaving
    /// out sphere `skip`. `lam0` is the ray's lateral uncertainty at `x`; the chords' own
    /// errors and those of near misses go into `g` (weights on the range, docs/MODEL.md
    /// §9.2), opaque spheres' near misses as a whole range.
    ///
    /// With `trim` (a listed ray) the list is tested in its order of entry key and the
    /// collection may end early: `Some(limit)` says that every chord not collected starts
    /// after `limit` (the caller checks that the ray ended before it, or collects again
    /// without `trim`); `None`: every chord was collected.
    pub(crate) fn secondary_chords(
        &self,
        x: DVec3,
        l: DVec3,
        (s_a, s_b): (f64, f64),
        cands: &LightCandidates,
        skip: Option<u32>,
        lam0: f64,
        trim: Option<Trim>,
        out: &mut Vec<Chord>,
        g: &mut f64,
    ) -> Option<f64> {
        out.clear();
        let spheres = self.spheres;
        match (cands.list(), trim) {
            (Some(ids), Some(tr)) => {
                let (keys, _) = cands.keys();
                // The nearest opaque entry collected, plus its error.
                let mut opaque = f64::INFINITY;
                for (n, &i) in ids.iter().enumerate() {
                    let limit = tr.base + keys[n] - tr.margin;
                    if limit > opaque {
                        return Some(limit);
                    }
                    if Some(i) == skip {
                        continue;
                    }
                    let before = out.len();
                    secondary_test(spheres, i, x, l, (s_a, s_b), lam0, out, g);
                    if let Some(c) = out.get(before) {
                        if spheres[i as usize].is_opaque() {
                            opaque = opaque.min(c.t_in + c.err);
                        }
                    }
                }
                None
            }
            // The common case, a loop of its own so that the test is inlined into it.
            (Some(ids), None) => {
                for &i in ids {
                    if Some(i) != skip {
                        secondary_test(spheres, i, x, l, (s_a, s_b), lam0, out, g);
                    }
                }
                None
            }
            (None, _) => {
                self.bvh.ray_candidates_between(x, l, s_a, s_b, |i| {
                    if Some(i) != skip {
                        secondary_test(spheres, i, x, l, (s_a, s_b), lam0, out, g);
                    }
                });
                None
            }
        }
    }

    /// `L_j(x)`: the simple model along the secondary ray from `x` to light `j`, with the
    /// light as background (MODEL.md §3), and a bound on its error (largest channel,
    /// docs/MODEL.md §9.2–9.3, §9.8). An opaque particle on the way is the background instead,
    /// with its colour (§5). `lam_x` bounds how far `x` may lie from the real point.
    ///
    /// With a candidate list (or `walk_stop = 0`) the ray is one segment, swept by
    /// [`SecondarySweep::run`], which stops after the piece at which the transmittance
    /// falls below `walk_stop` (docs/MODEL.md §9.8; the replaced rest is in the returned
    /// bound, [`stop_weight`]). Its chords are collected in order of entry key only as far
    /// as they can matter ([`Trim`]). Without a list it
    /// walks the tree front to back in segments that double in length and stops once
    /// `T(x, s) ≤ walk_stop`: what lies beyond is then replaced by the light's intensity,
    /// which changes `L_j` by at most `walk_stop · range` (the caller counts that). In a
    /// dense medium (a liquid drawn at van der Waals radii) a secondary ray crosses
    /// hundreds of overlapping spheres, of which the first few dozen decide `L_j`.
    pub fn light_radiance(
        &self,
        x: DVec3,
        lam_x: f64,
        j: usize,
        cands: &LightCandidates,
        skip: Option<u32>,
        s: &mut SourceScratch,
    ) -> ([f64; 3], f64) {
        let light = &self.lights[j];
        let Some((l, d)) = light.secondary(x) else {
            return (light.intensity, 0.0);
        };
        let lam0 = secondary_lam(light, x, lam_x);
        if cands.list().is_some() && !cands.opaque() {
            // The common case: one segment, every listed chord collected (the batches of
            // `model::batch` take the same path).
            let mut g = 0.0;
            self.secondary_chords(x, l, (0.0, d), cands, skip, lam0, None, &mut s.chords, &mut g);
            return self.listed_tail(light, x, l, d, g, cands.translucent(), s);
        }
        // The segments: [0, d] whole, or from 0 in steps of diag/64, 2·diag/64, … up to
        // where the ray leaves the scene's box (padded: nothing lies beyond). The scene
        // is of unit size after preparation (docs/MODEL.md §9.5), so diag/64 > 0.
        let (mut end, mut len) = (d, f64::INFINITY);
        if cands.list().is_none() && self.walk_stop > 0.0 {
            let Some((lo, hi)) = self.bvh.bounds() else {
                return (light.intensity, 0.0);
            };
            let diag = (hi - lo).length();
            end = d.min(((lo + hi) * 0.5 - x).dot(l) + diag);
            len = diag / 64.0;
        }
        let listed = cands.list().is_some();
        // A listed ray that may meet an opaque particle collects its chords only as far as
        // they matter.
        let mut trim = cands.opaque().then(|| Trim::new(cands, &light.kind, x, l, d, lam0));
        let mut acc = Radiance::default();
        let mut g = 0.0;
        let mut s_a = 0.0f64;
        while s_a < end {
            let s_b = if s_a + len >= end { end } else { s_a + len };
            let collected = self.secondary_chords(x, l, (s_a, s_b), cands, skip, lam0, trim, &mut s.chords, &mut g);
            // A listed ray stops too, after the piece at which its transmittance has
            // fallen to walk_stop (docs/MODEL.md §9.8). A walking ray stops between
            // segments instead.
            let stop = if listed { self.walk_stop } else { 0.0 };
            // Not known translucent: the list holds an opaque sphere, or the tree's
            // chords have no list to tell.
            let (hit, swept, shift) = self.sweep_segment(x, l, (s_a, s_b), stop, false, s, &mut acc);
            if let Some(limit) = collected {
                // The chords not collected start after `limit`: the value is that of the
                // whole list where the ray ended before it, at an opaque entry or at the
                // stop. Otherwise (rare) collect the whole list and sweep again.
                let ended = match hit {
                    _ if swept.stopped => swept.at + shift <= limit,
                    Some(h) => h.t + shift < limit,
                    None => false,
                };
                if !ended {
                    trim = None;
                    acc = Radiance::default();
                    g = 0.0;
                    continue;
                }
            }
            if let Some(v) = self.segment_end(light, &acc, g, hit, swept, s) {
                return v;
            }
            if acc.t <= self.walk_stop {
                break;
            }
            s_a = s_b;
            len *= 2.0;
        }
        self.finish(acc, light.intensity, g, 0.0)
    }

    /// The rest of [`SourceScene::light_radiance`] for a listed ray that collects its
    /// whole list, once its chords over `[0, d]` are in `s.chords` and their errors in
    /// `g` (`translucent`: the list holds no opaque sphere).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn listed_tail(
        &self,
        light: &ModelLight,
        x: DVec3,
        l: DVec3,
        d: f64,
        g: f64,
        translucent: bool,
        s: &mut SourceScratch,
    ) -> ([f64; 3], f64) {
        let mut acc = Radiance::default();
        let (hit, swept, _) = self.sweep_segment(x, l, (0.0, d), self.walk_stop, translucent, s, &mut acc);
        self.segment_end(light, &acc, g, hit, swept, s)
            .unwrap_or_else(|| self.finish(acc, light.intensity, g, 0.0))
    }

    /// One segment `(s_a, s_b)` of a secondary ray, its chords in `s.chords`: rebased where
    /// they lie far from `x`, clipped at the first opaque entry and swept into `acc`,
    /// stopping after the piece whose transmittance falls below `stop` (docs/MODEL.md
    /// §9.8). Returns the opaque entry, how the sweep ended and the rebase's shift.
    /// `translucent`: no chord can be opaque (a list without opaque candidates).
    #[allow(clippy::too_many_arguments)]
    fn sweep_segment(
        &self,
        x: DVec3,
        l: DVec3,
        (s_a, s_b): (f64, f64),
        stop: f64,
        translucent: bool,
        s: &mut SourceScratch,
        acc: &mut Radiance,
    ) -> (Option<OpaqueHit>, SweepEnd, f64) {
        let spheres = self.spheres;
        // Chords far from x next to their length (a small sphere near a far point
        // light): rebase this segment at its first chord, as primary rays are
        // (docs/MODEL.md §9.1), so their lengths keep their digits. Scale-free, and
        // rare: one comparison otherwise.
        let (mut d_lo, mut d_hi) = (s_a, s_b);
        let mut shift = 0.0;
        let first = s.chords.iter().map(|c| c.t_in).fold(f64::INFINITY, f64::min);
        // The radii only where the first chord starts ahead of x (a ray from inside a
        // sphere never rebases).
        if first > 0.0
            && first.is_finite()
            && first
                > REBASE_RATIO
                    * s.chords
                        .iter()
                        .map(|c| spheres[c.index as usize].radius)
                        .fold(f64::INFINITY, f64::min)
        {
            let x2 = DVec3::new(
                libm::fma(first, l.x, x.x),
                libm::fma(first, l.y, x.y),
                libm::fma(first, l.z, x.z),
            );
            // The bound keeps the errors found before rebasing (and the near misses):
            // larger, so still a bound.
            let mut k = 0;
            for n in 0..s.chords.len() {
                let c = s.chords[n];
                let sp = &spheres[c.index as usize];
                if let Some(h) = chord_hit(x2, l, sp.center, sp.radius, 0.0) {
                    if h.half > 0.0 {
                        s.chords[k] = Chord::from_hit(&h, c.index, true);
                        k += 1;
                    }
                }
            }
            s.chords.truncate(k);
            (d_lo, d_hi, shift) = (s_a - first, s_b - first, first);
        }
        let hit = if translucent {
            debug_assert!(s.chords.iter().all(|c| !spheres[c.index as usize].is_opaque()));
            s.opaque.clear();
            clip_between(&mut s.chords, d_lo, d_hi);
            None
        } else {
            clip_and_cut_between(&mut s.chords, spheres, d_lo, d_hi, &mut s.opaque)
        };
        // Past the stop, what lies beyond is replaced by the light (within the bounds),
        // at most T(x, s_stop)·range, added to this value's own bound in `segment_end`.
        // In a protein at van der Waals radii the ray towards the light crosses dozens of
        // atoms, of which the first dozen decide L_j.
        let swept = s.sweep.run(&s.chords, spheres, stop, acc);
        (hit, swept, shift)
    }

    /// The value of a ray that ended in this segment, at an opaque entry or at the stop,
    /// with its bound; `None` where it goes on.
    fn segment_end(
        &self,
        light: &ModelLight,
        acc: &Radiance,
        mut g: f64,
        hit: Option<OpaqueHit>,
        swept: SweepEnd,
        s: &SourceScratch,
    ) -> Option<([f64; 3], f64)> {
        if !(swept.stopped || hit.is_some()) {
            return None;
        }
        let spheres = self.spheres;
        if hit.is_some() {
            // The opaque entry may be off by its chord's error: the medium in front
            // of it (at most every chord's σ) by as much.
            let e = s.opaque.iter().map(|c| c.err).fold(0.0, f64::max);
            let front: f64 = s.chords.iter().map(|c| spheres[c.index as usize].sigma).sum();
            g += (e * front).min(1.0);
        }
        // A stopped ray's rest, opaque particle or not, is the light's (within the
        // bounds, docs/MODEL.md §9.8).
        let (background, stop_err) = if swept.stopped {
            (light.intensity, self.range * stop_weight(acc, g + swept.depth_err))
        } else {
            (mean_color(&s.opaque, spheres), 0.0)
        };
        Some(self.finish(*acc, background, g, stop_err))
    }

    /// The value with `background` behind it, and its bound: the arithmetic's, the
    /// chords' (`g`) and a stop's (`extra`).
    #[inline]
    fn finish(&self, acc: Radiance, background: [f64; 3], g: f64, extra: f64) -> ([f64; 3], f64) {
        let acc = acc.finish(background);
        (
            acc.l,
            acc.error(self.range, self.l_scale) + self.range * g.min(1.0) + extra,
        )
    }

    /// `S(x) = (1/m) Σ_j L_j(x)` (MODEL.md §3, seed eq. 14), and a bound on its error.
    pub fn source(&self, x: DVec3, lam_x: f64, cands: &[LightCandidates], s: &mut SourceScratch) -> ([f64; 3], f64) {
        let mut sum = [0.0; 3];
        let mut err = 0.0;
        for j in 0..self.lights.len() {
            let (l, e) = self.light_radiance(x, lam_x, j, &cands[j], None, s);
            for c in 0..3 {
                sum[c] += l[c];
            }
            err += e;
        }
        let m = self.lights.len() as f64;
        (
            [sum[0] / m, sum[1] / m, sum[2] / m],
            err / m + (m + 2.0) * U * self.l_scale,
        )
    }

    /// The opaque limit `S_opaque(x_e)` of MODEL.md §5 for the primary ray `dir`
    /// entering opaque sphere `host` at `x_e`, and a bound on its error:
    ///
    /// `(1/m) Σ_j [μ_j/(μ_j+μ_v) · L'_j(x_e) + μ_v/(μ_j+μ_v) · C]` for `μ_j > 0`, else `C`,
    /// with `μ_v = −d·n`, `μ_j = ℓ_j·n` and `L'_j` leaving the host out.
    ///
    /// `x_e` may be `lam_x` off, so the normal `δn ≤ 2·lam_x/r + 4u` and each `μ` by
    /// `δμ ≤ δn + 3u`; the weight `a = μ_j/(μ_j+μ_v)` then moves by at most
    /// `δμ/(μ_j+μ_v)` (also across `μ_j = 0`, where the formula switches to `C`), which
    /// moves the term by that times the range (docs/MODEL.md §9.4).
    pub fn source_opaque(
        &self,
        x_e: DVec3,
        lam_x: f64,
        dir: DVec3,
        host: u32,
        cands: &[LightCandidates],
        s: &mut SourceScratch,
    ) -> ([f64; 3], f64) {
        let sphere = &self.spheres[host as usize];
        let n = ((x_e - sphere.center) / sphere.radius).normalize();
        // The entry point of a ray that hits the sphere has −d·n ≥ 0; a grazing entry
        // (μ_v = 0) weights every lit term entirely to L'_j, as the formula says.
        let mu_v = (-dir.dot(n)).max(0.0);
        let d_mu = 2.0 * lam_x / sphere.radius + 7.0 * U;
        let c = sphere.color;
        let mut sum = [0.0; 3];
        let mut err = 0.0;
        for j in 0..self.lights.len() {
            let light = &self.lights[j];
            let term = match light.secondary(x_e) {
                Some((l, _)) => {
                    let mu_j = l.dot(n);
                    let da = (d_mu / (mu_j.max(0.0) + mu_v)).min(1.0);
                    if mu_j > 0.0 {
                        let (lj, e) = self.light_radiance(x_e, lam_x, j, &cands[j], Some(host), s);
                        let a = mu_j / (mu_j + mu_v);
                        let b = mu_v / (mu_j + mu_v);
                        err += a * e + (da + 4.0 * U) * self.range;
                        [a * lj[0] + b * c[0], a * lj[1] + b * c[1], a * lj[2] + b * c[2]]
                    } else {
                        err += da * self.range;
                        c
                    }
                }
                // A point light exactly on the surface: it lights the layer unshadowed.
                None => light.intensity,
            };
            for k in 0..3 {
                sum[k] += term[k];
            }
        }
        let m = self.lights.len() as f64;
        (
            [sum[0] / m, sum[1] / m, sum[2] / m],
            err / m + (m + 4.0) * U * self.l_scale,
        )
    }
}
