//! The emission–absorption model along one ray (MODEL.md §1–3, §5).
//!
//! A ray crosses spheres in chords; the medium is piecewise constant between the sorted
//! chord end points (§1). [`Sweep`] turns chords into those pieces, [`simple_radiance`]
//! evaluates the closed form of §2 over them, and [`Source`] evaluates the extended
//! model's source `S(x) = (1/m) Σ_j L_j(x)` of §3, with the global shadows of every
//! particle on the way to each light, and the opaque limit of §5.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use glam::DVec3;

use crate::bvh::{Bvh, Triangle};
use crate::geometry::{chord, Sphere};
use crate::lightgrid::LightGrid;

/// A chord of sphere `index` along a ray: `t ∈ [t_in, t_out]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Chord {
    pub t_in: f64,
    pub t_out: f64,
    pub index: u32,
    /// Uses the extended source (front-k, MODEL.md §4). Always true on secondary rays.
    pub ext: bool,
}

/// Sort chords by `(t_in, index)` (MODEL.md §8).
pub fn sort_chords(chords: &mut [Chord]) {
    chords.sort_unstable_by(|a, b| a.t_in.total_cmp(&b.t_in).then(a.index.cmp(&b.index)));
}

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

/// One piece of constant medium on `[t0, t1]` (MODEL.md §1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Piece {
    pub t0: f64,
    pub t1: f64,
    /// `σ_k`: total extinction.
    pub sigma: f64,
    /// The part of `σ_k` from particles that use the extended source.
    pub sigma_ext: f64,
    /// `Σ σ_i C_i` over the particles that use the simple source.
    pub emit_simple: [f64; 3],
    /// `ε_k / σ_k` over all particles: the colour of the simple model on this piece.
    pub color: [f64; 3],
}

/// Running sums over the chords that cover the current point of a sweep.
///
/// Entering adds, leaving subtracts; subtraction can cancel digits (a huge `σ` leaving
/// next to a small one), so an error bound is kept and the sums are recomputed from the
/// members whenever it exceeds `1e-10` of the total. The decision depends only on the
/// computed values, so the result is deterministic.
#[derive(Default)]
struct ActiveSums {
    members: Vec<usize>,
    alive: Vec<bool>,
    alive_count: usize,
    sigma: f64,
    sigma_ext: f64,
    emit_simple: [f64; 3],
    emit_all: [f64; 3],
    err: f64,
}

impl ActiveSums {
    fn reset(&mut self, n: usize) {
        self.members.clear();
        self.alive.clear();
        self.alive.resize(n, false);
        self.alive_count = 0;
        self.sigma = 0.0;
        self.sigma_ext = 0.0;
        self.emit_simple = [0.0; 3];
        self.emit_all = [0.0; 3];
        self.err = 0.0;
    }

    fn apply(&mut self, s: &Sphere, ext: bool, sign: f64) {
        let before = self.sigma;
        self.sigma += sign * s.sigma;
        if ext {
            self.sigma_ext += sign * s.sigma;
        }
        for c in 0..3 {
            let e = sign * s.sigma * s.color[c];
            self.emit_all[c] += e;
            if !ext {
                self.emit_simple[c] += e;
            }
        }
        self.err += f64::EPSILON * before.max(self.sigma);
    }

    fn enter(&mut self, pos: usize, s: &Sphere, ext: bool) {
        self.members.push(pos);
        self.alive[pos] = true;
        self.alive_count += 1;
        self.apply(s, ext, 1.0);
    }

    fn leave(&mut self, pos: usize, s: &Sphere, ext: bool) {
        self.alive[pos] = false;
        self.alive_count -= 1;
        self.apply(s, ext, -1.0);
        if self.members.len() > 2 * self.alive_count + 8 {
            let alive = &self.alive;
            self.members.retain(|&m| alive[m]);
        }
    }

    /// The piece values, recomputing the sums if rounding may have built up.
    fn piece(&mut self, t0: f64, t1: f64, chords: &[Chord], spheres: &[Sphere]) -> Piece {
        if self.err > 1e-10 * self.sigma || self.alive_count == 1 {
            let alive = &self.alive;
            self.members.retain(|&m| alive[m]);
            self.sigma = 0.0;
            self.sigma_ext = 0.0;
            self.emit_simple = [0.0; 3];
            self.emit_all = [0.0; 3];
            for &m in &self.members {
                let s = &spheres[chords[m].index as usize];
                self.sigma += s.sigma;
                if chords[m].ext {
                    self.sigma_ext += s.sigma;
                }
                for c in 0..3 {
                    self.emit_all[c] += s.sigma * s.color[c];
                    if !chords[m].ext {
                        self.emit_simple[c] += s.sigma * s.color[c];
                    }
                }
            }
            self.err = 0.0;
        }
        let color = if self.alive_count == 1 {
            // One particle: its colour exactly, not (σC)/σ.
            spheres[chords[self.members[0]].index as usize].color
        } else {
            let inv = 1.0 / self.sigma;
            [self.emit_all[0] * inv, self.emit_all[1] * inv, self.emit_all[2] * inv]
        };
        Piece {
            t0,
            t1,
            sigma: self.sigma,
            sigma_ext: self.sigma_ext,
            emit_simple: self.emit_simple,
            color,
        }
    }
}

/// Turns chords (sorted by `(t_in, index)`, clipped to the ray's interval, none
/// opaque) into pieces of constant medium. Reusable scratch space.
#[derive(Default)]
pub struct Sweep {
    sums: ActiveSums,
    exits: BinaryHeap<Reverse<(OrdF64, u32, usize)>>,
}

#[derive(Clone, Copy, PartialEq)]
struct OrdF64(f64);
impl Eq for OrdF64 {}
impl PartialOrd for OrdF64 {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for OrdF64 {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

impl Sweep {
    /// Append the pieces of positive length and non-zero `σ` to `out`, in order.
    pub fn pieces(&mut self, chords: &[Chord], spheres: &[Sphere], out: &mut Vec<Piece>) {
        // Chords that do not overlap are their own pieces: the common case, without the
        // event queue. The values are the ones the general sweep computes for a single
        // particle, bit for bit.
        if chords.windows(2).all(|w| w[1].t_in >= w[0].t_out) {
            for c in chords {
                let s = &spheres[c.index as usize];
                if s.sigma > 0.0 {
                    out.push(Piece {
                        t0: c.t_in,
                        t1: c.t_out,
                        sigma: s.sigma,
                        sigma_ext: if c.ext { s.sigma } else { 0.0 },
                        emit_simple: if c.ext { [0.0; 3] } else { s.color.map(|x| s.sigma * x) },
                        color: s.color,
                    });
                }
            }
            return;
        }
        self.sums.reset(chords.len());
        self.exits.clear();
        let mut next = 0;
        let mut t_cur = match chords.first() {
            Some(c) => c.t_in,
            None => return,
        };
        loop {
            let t_entry = chords.get(next).map(|c| c.t_in);
            let t_exit = self.exits.peek().map(|e| e.0 .0 .0);
            let t_next = match (t_entry, t_exit) {
                (None, None) => break,
                (Some(a), None) => a,
                (None, Some(b)) => b,
                (Some(a), Some(b)) => a.min(b),
            };
            if t_next > t_cur && self.sums.alive_count > 0 {
                let p = self.sums.piece(t_cur, t_next, chords, spheres);
                if p.sigma > 0.0 {
                    out.push(p);
                }
            }
            t_cur = t_next;
            while let Some(Reverse((OrdF64(t), _, pos))) = self.exits.peek().copied() {
                if t > t_cur {
                    break;
                }
                self.exits.pop();
                let c = &chords[pos];
                self.sums.leave(pos, &spheres[c.index as usize], c.ext);
            }
            while let Some(c) = chords.get(next) {
                if c.t_in > t_cur {
                    break;
                }
                self.sums.enter(next, &spheres[c.index as usize], c.ext);
                self.exits.push(Reverse((OrdF64(c.t_out), c.index, next)));
                next += 1;
            }
        }
    }
}

/// Where a ray's chords meet an opaque particle (MODEL.md §5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OpaqueHit {
    /// Entry parameter, clipped to the ray's start.
    pub t: f64,
    /// The ray starts inside it (`t_in < 0`).
    pub inside: bool,
}

/// Clip chords to `[0, d_max]`, find the first opaque entry, drop everything behind it
/// and clip what straddles it. Opaque chords that start at that entry (ties) are moved
/// to `opaque`, sorted by index; the rest stay in `chords`, sorted by `(t_in, index)`.
///
/// A chord that starts before the ray's origin is clipped to 0; one that starts inside
/// an opaque particle is an opaque hit at 0 with `inside` set.
pub fn clip_and_cut(
    chords: &mut Vec<Chord>,
    spheres: &[Sphere],
    d_max: f64,
    opaque: &mut Vec<Chord>,
) -> Option<OpaqueHit> {
    clip_and_cut_between(chords, spheres, 0.0, d_max, opaque)
}

/// [`clip_and_cut`] for the part `[d_min, d_max]` of a ray (`inside`: the opaque chord
/// starts before `d_min`).
pub fn clip_and_cut_between(
    chords: &mut Vec<Chord>,
    spheres: &[Sphere],
    d_min: f64,
    d_max: f64,
    opaque: &mut Vec<Chord>,
) -> Option<OpaqueHit> {
    opaque.clear();
    let mut t_o = f64::INFINITY;
    let mut inside = false;
    for c in chords.iter_mut() {
        let raw_in = c.t_in;
        c.t_in = c.t_in.max(d_min);
        c.t_out = c.t_out.min(d_max);
        if spheres[c.index as usize].is_opaque() && c.t_in < c.t_out && c.t_in <= t_o {
            if c.t_in < t_o {
                inside = false;
            }
            t_o = c.t_in;
            inside |= raw_in < d_min;
        }
    }
    chords.retain(|c| c.t_in < c.t_out);
    if t_o == f64::INFINITY {
        sort_chords(chords);
        return None;
    }
    for c in chords.iter() {
        if c.t_in == t_o && spheres[c.index as usize].is_opaque() {
            opaque.push(*c);
        }
    }
    opaque.sort_unstable_by_key(|c| c.index);
    chords.retain(|c| c.t_in < t_o && !spheres[c.index as usize].is_opaque());
    for c in chords.iter_mut() {
        c.t_out = c.t_out.min(t_o);
    }
    sort_chords(chords);
    Some(OpaqueHit { t: t_o, inside })
}

/// The mean colour of the opaque particles entered at one `t`.
pub fn mean_color(opaque: &[Chord], spheres: &[Sphere]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for o in opaque {
        let s = &spheres[o.index as usize];
        for k in 0..3 {
            c[k] += s.color[k];
        }
    }
    let n = opaque.len() as f64;
    [c[0] / n, c[1] / n, c[2] / n]
}

/// The simple model over pieces (MODEL.md §2) with radiance `background` entering at
/// the far end: `L = B·T(0, D) + Σ_k T(0, t_k) · C_k · Θ_k`, `Θ_k = −expm1(−σ_k Δ_k)`.
/// Returns `L` and `T(0, D)`.
///
/// The transmittance is carried as the product `T(0, t_k+1) = T(0, t_k) · (1 − Θ_k)`,
/// one `expm1` per piece; its rounding is absolute (below 1e-16 per piece), which is what
/// the error of a radiance bounded by `L_scale` needs.
pub fn simple_radiance(pieces: &[Piece], background: [f64; 3]) -> ([f64; 3], f64) {
    let mut acc = Radiance::default();
    for p in pieces {
        acc.add(p.sigma * (p.t1 - p.t0), p.color);
    }
    acc.finish(background)
}

/// The running sums of [`simple_radiance`], shared with the secondary rays' fast path
/// so that both give the same bits.
struct Radiance {
    l: [f64; 3],
    t: f64,
}

impl Default for Radiance {
    fn default() -> Self {
        Radiance { l: [0.0; 3], t: 1.0 }
    }
}

impl Radiance {
    /// A piece of optical depth `od` and colour `color`.
    #[inline]
    fn add(&mut self, od: f64, color: [f64; 3]) {
        let theta = -libm::expm1(-od);
        let w = self.t * theta;
        for c in 0..3 {
            self.l[c] += w * color[c];
        }
        self.t *= 1.0 - theta;
    }

    #[inline]
    fn finish(mut self, background: [f64; 3]) -> ([f64; 3], f64) {
        for c in 0..3 {
            self.l[c] += self.t * background[c];
        }
        (self.l, self.t)
    }
}

/// How the spheres that secondary rays from one primary-ray span may cross are found:
/// a short list from the light's grid or a region query, or the BVH when the list would
/// be long. The default walks the tree.
#[derive(Clone, Debug, Default)]
pub struct LightCandidates {
    ids: Vec<u32>,
    listed: bool,
}

impl LightCandidates {
    /// The candidates (sorted, unique), or `None`: every secondary ray walks the tree.
    #[inline]
    pub fn list(&self) -> Option<&[u32]> {
        self.listed.then_some(&self.ids[..])
    }
}

/// The most spheres a list from a light's grid may hold before secondary rays walk the
/// tree instead (testing every listed sphere would then cost more than the walk).
pub const GRID_CANDIDATE_LIMIT: usize = 192;
/// The same for the tree's region query, which costs more the more it finds.
pub const REGION_CANDIDATE_LIMIT: usize = 48;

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
}

/// Scratch space for source evaluations, reused across samples.
#[derive(Default)]
pub struct SourceScratch {
    chords: Vec<Chord>,
    opaque: Vec<Chord>,
    pieces: Vec<Piece>,
    sweep: Sweep,
}

impl SourceScene<'_> {
    /// Collect the chords of the secondary ray `x + s·l` that meet `s ∈ (s_a, s_b)`, a
    /// segment of its length (`0 ≤ s_a < s_b ≤ d`), from `cands` (or the tree), leaving
    /// out sphere `skip`.
    fn secondary_chords(
        &self,
        x: DVec3,
        l: DVec3,
        (s_a, s_b): (f64, f64),
        cands: &LightCandidates,
        skip: Option<u32>,
        out: &mut Vec<Chord>,
    ) {
        out.clear();
        let spheres = self.spheres;
        let mut test = |i: u32| {
            if Some(i) == skip {
                return;
            }
            let s = &spheres[i as usize];
            if let Some((t_in, t_out)) = chord(x, l, s.center, s.radius) {
                if t_out > s_a && t_in < s_b {
                    out.push(Chord {
                        t_in,
                        t_out,
                        index: i,
                        ext: true,
                    });
                }
            }
        };
        match cands.list() {
            Some(ids) => ids.iter().for_each(|&i| test(i)),
            None => self.bvh.ray_candidates_between(x, l, s_a, s_b, test),
        }
    }

    /// `L_j(x)`: the simple model along the secondary ray from `x` to light `j`, with the
    /// light as background (MODEL.md §3). An opaque particle on the way is the
    /// background instead, with its colour (§5).
    ///
    /// With a candidate list (or `walk_stop = 0`) the ray is one segment. Without one it
    /// walks the tree front to back in segments that double in length and stops once
    /// `T(x, s) ≤ walk_stop`: what lies beyond is then replaced by the light's intensity,
    /// which changes `L_j` by at most `walk_stop · range`. In a dense medium (a liquid
    /// drawn at van der Waals radii) a secondary ray crosses hundreds of overlapping
    /// spheres, of which the first few dozen decide `L_j`.
    pub fn light_radiance(
        &self,
        x: DVec3,
        j: usize,
        cands: &LightCandidates,
        skip: Option<u32>,
        s: &mut SourceScratch,
    ) -> [f64; 3] {
        let light = &self.lights[j];
        let Some((l, d)) = light.secondary(x) else {
            return light.intensity;
        };
        // The segments: [0, d] whole, or from 0 in steps of diag/64, 2·diag/64, … up to
        // where the ray leaves the scene's box (padded: nothing lies beyond).
        let (mut end, mut len) = (d, f64::INFINITY);
        if cands.list().is_none() && self.walk_stop > 0.0 {
            let Some((lo, hi)) = self.bvh.bounds() else {
                return light.intensity;
            };
            let diag = (hi - lo).length();
            end = d.min(((lo + hi) * 0.5 - x).dot(l) + diag);
            // Never 0 (a scene of subnormal size): the segments must grow to reach the end.
            len = (diag / 64.0).max(f64::MIN_POSITIVE);
        }
        let spheres = self.spheres;
        let mut acc = Radiance::default();
        let mut s_a = 0.0f64;
        while s_a < end {
            let s_b = if s_a + len >= end { end } else { s_a + len };
            self.secondary_chords(x, l, (s_a, s_b), cands, skip, &mut s.chords);
            let hit = clip_and_cut_between(&mut s.chords, spheres, s_a, s_b, &mut s.opaque);
            if s.chords.windows(2).all(|w| w[1].t_in >= w[0].t_out) {
                // Chords that do not overlap are the pieces the sweep would make: the
                // same sums, bit for bit, without building them.
                for c in &s.chords {
                    let sp = &spheres[c.index as usize];
                    if sp.sigma > 0.0 {
                        acc.add(sp.sigma * (c.t_out - c.t_in), sp.color);
                    }
                }
            } else {
                s.pieces.clear();
                s.sweep.pieces(&s.chords, spheres, &mut s.pieces);
                for p in &s.pieces {
                    acc.add(p.sigma * (p.t1 - p.t0), p.color);
                }
            }
            if hit.is_some() {
                return acc.finish(mean_color(&s.opaque, spheres)).0;
            }
            if acc.t <= self.walk_stop {
                break;
            }
            s_a = s_b;
            len *= 2.0;
        }
        acc.finish(light.intensity).0
    }

    /// `S(x) = (1/m) Σ_j L_j(x)` (MODEL.md §3, seed eq. 14).
    pub fn source(&self, x: DVec3, cands: &[LightCandidates], s: &mut SourceScratch) -> [f64; 3] {
        let mut sum = [0.0; 3];
        for j in 0..self.lights.len() {
            let l = self.light_radiance(x, j, &cands[j], None, s);
            for c in 0..3 {
                sum[c] += l[c];
            }
        }
        let m = self.lights.len() as f64;
        [sum[0] / m, sum[1] / m, sum[2] / m]
    }

    /// The opaque limit `S_opaque(x_e)` of MODEL.md §5 for the primary ray `dir`
    /// entering opaque sphere `host` at `x_e`:
    ///
    /// `(1/m) Σ_j [μ_j/(μ_j+μ_v) · L'_j(x_e) + μ_v/(μ_j+μ_v) · C]` for `μ_j > 0`, else `C`,
    /// with `μ_v = −d·n`, `μ_j = ℓ_j·n` and `L'_j` leaving the host out.
    pub fn source_opaque(
        &self,
        x_e: DVec3,
        dir: DVec3,
        host: u32,
        cands: &[LightCandidates],
        s: &mut SourceScratch,
    ) -> [f64; 3] {
        let sphere = &self.spheres[host as usize];
        let n = ((x_e - sphere.center) / sphere.radius).normalize();
        // The entry point of a ray that hits the sphere has −d·n ≥ 0; a grazing entry
        // (μ_v = 0) weights every lit term entirely to L'_j, as the formula says.
        let mu_v = (-dir.dot(n)).max(0.0);
        let c = sphere.color;
        let mut sum = [0.0; 3];
        for j in 0..self.lights.len() {
            let light = &self.lights[j];
            let term = match light.secondary(x_e) {
                Some((l, _)) => {
                    let mu_j = l.dot(n);
                    if mu_j > 0.0 {
                        let lj = self.light_radiance(x_e, j, &cands[j], Some(host), s);
                        let a = mu_j / (mu_j + mu_v);
                        let b = mu_v / (mu_j + mu_v);
                        [a * lj[0] + b * c[0], a * lj[1] + b * c[1], a * lj[2] + b * c[2]]
                    } else {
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
        [sum[0] / m, sum[1] / m, sum[2] / m]
    }

    /// Find the candidates for secondary rays from the primary segment `[a, b]` to
    /// light `j`, into `out`. From the light's grid if it has one (where its list would
    /// be too long, secondary rays walk the tree). Without a grid: the spheres meeting the
    /// triangle `(a, b, P)` for a point light, or the strip swept from `[a, b]` towards a
    /// directional light (two triangles long enough to leave the scene), found in the
    /// tree; more than [`REGION_CANDIDATE_LIMIT`] of those: secondary rays walk the tree.
    pub fn candidates(&self, a: DVec3, b: DVec3, j: usize, out: &mut LightCandidates) {
        out.listed = false;
        if let Some(Some(grid)) = self.grids.get(j) {
            // Where the grid's list is too long, the tree's region query (a looser
            // filter with a shorter limit) would be too: walk the tree.
            out.listed = grid
                .segment_candidates(a, b, GRID_CANDIDATE_LIMIT, &mut out.ids)
                .is_ok();
            return;
        }
        let limit = REGION_CANDIDATE_LIMIT;
        let ids = &mut out.ids;
        ids.clear();
        let ok = match self.lights[j].kind {
            LightKind::Point { position } => {
                self.bvh
                    .region_candidates(&Triangle(a, b, position), self.spheres, limit, ids)
            }
            LightKind::Directional { to_light } => {
                let Some((lo, hi)) = self.bvh.bounds() else {
                    out.listed = true;
                    return;
                };
                // Long enough that a + len·l and b + len·l are beyond the scene.
                let diag = (hi - lo).length();
                let reach = |p: DVec3| ((lo + hi) * 0.5 - p).dot(to_light) + diag;
                let len = reach(a).max(reach(b)).max(0.0) * (1.0 + 1e-9) + diag * 1e-9;
                let (a2, b2) = (a + len * to_light, b + len * to_light);
                self.bvh
                    .region_candidates(&Triangle(a, b, b2), self.spheres, limit, ids)
                    && self
                        .bvh
                        .region_candidates(&Triangle(a, b2, a2), self.spheres, limit, ids)
            }
        };
        ids.sort_unstable();
        ids.dedup();
        out.listed = ok && ids.len() <= limit;
    }
}

/// The values of `t` in `(t_lo, t_hi)` at which the secondary ray from `o + t·d` to the
/// light is tangent to the sphere `(m, r)` at a point strictly between its start and
/// the light (MODEL.md §6's break points). Appends to `out`.
pub fn tangencies(o: DVec3, d: DVec3, light: &LightKind, m: DVec3, r: f64, t_lo: f64, t_hi: f64, out: &mut Vec<f64>) {
    let mut roots = [f64::NAN; 2];
    match *light {
        LightKind::Directional { to_light: l } => {
            // |q(t)⊥|² = r² with q(t) = o − M + t·d, ⊥ to l.
            let q0 = o - m;
            let dp = d - d.dot(l) * l;
            let qp = q0 - q0.dot(l) * l;
            solve_quadratic(
                dp.dot(dp),
                2.0 * qp.dot(dp),
                (qp.length() - r) * (qp.length() + r),
                &mut roots,
            );
            for t in roots {
                // The tangent point must lie ahead of x(t) along l.
                if t > t_lo && t < t_hi && (m - (o + t * d)).dot(l) > 0.0 {
                    out.push(t);
                }
            }
        }
        LightKind::Point { position: p } => {
            // With p = M − P and y(t) = x(t) − P split along p̂: the cone of lines through
            // P tangent to the sphere is (|p|² − r²)|y⊥|² = r² y∥².
            let pv = m - p;
            let pl = pv.length();
            if pl <= r {
                return;
            }
            let ph = pv / pl;
            let a_c = (pl - r) * (pl + r);
            let y0 = o - p;
            let (v0, v1) = (y0.dot(ph), d.dot(ph));
            let (u0, u1) = (y0 - v0 * ph, d - v1 * ph);
            let r2 = r * r;
            solve_quadratic(
                a_c * u1.dot(u1) - r2 * v1 * v1,
                2.0 * (a_c * u0.dot(u1) - r2 * v0 * v1),
                a_c * u0.dot(u0) - r2 * v0 * v0,
                &mut roots,
            );
            for t in roots {
                if !(t > t_lo && t < t_hi) {
                    continue;
                }
                // The foot of the perpendicular from M, λ along P → x(t), must be in (0, 1).
                let y = y0 + t * d;
                let lambda = pv.dot(y) / y.dot(y);
                if lambda > 0.0 && lambda < 1.0 {
                    out.push(t);
                }
            }
        }
    }
}

/// Real roots of `a t² + b t + c = 0` without cancellation; NaN where there are none.
fn solve_quadratic(a: f64, b: f64, c: f64, roots: &mut [f64; 2]) {
    *roots = [f64::NAN; 2];
    let scale = a.abs().max(b.abs()).max(c.abs());
    if scale.is_nan() || scale <= 0.0 || !scale.is_finite() {
        return;
    }
    if a.abs() <= 1e-14 * scale {
        if b != 0.0 {
            roots[0] = -c / b;
        }
        return;
    }
    let disc = b * b - 4.0 * a * c;
    if disc <= 0.0 {
        return;
    }
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    roots[0] = q / a;
    roots[1] = if q != 0.0 { c / q } else { f64::NAN };
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ch(t_in: f64, t_out: f64, index: u32, ext: bool) -> Chord {
        Chord {
            t_in,
            t_out,
            index,
            ext,
        }
    }

    fn sphere(c: [f64; 3], r: f64, sigma: f64, color: [f64; 3]) -> Sphere {
        Sphere {
            center: DVec3::from(c),
            radius: r,
            sigma,
            color,
        }
    }

    #[test]
    fn overlapping_chords_split_into_pieces() {
        let spheres = [
            sphere([0.0; 3], 1.0, 1.0, [1.0, 0.0, 0.0]),
            sphere([0.0; 3], 1.0, 3.0, [0.0, 1.0, 0.0]),
        ];
        let chords = [ch(0.0, 2.0, 0, true), ch(1.0, 3.0, 1, true)];
        let mut out = Vec::new();
        Sweep::default().pieces(&chords, &spheres, &mut out);
        assert_eq!(out.len(), 3);
        assert_eq!((out[0].t0, out[0].t1, out[0].sigma), (0.0, 1.0, 1.0));
        assert_eq!((out[1].t0, out[1].t1, out[1].sigma), (1.0, 2.0, 4.0));
        assert_eq!(out[1].color, [0.25, 0.75, 0.0]);
        assert_eq!(
            (out[2].t0, out[2].t1, out[2].sigma, out[2].color),
            (2.0, 3.0, 3.0, [0.0, 1.0, 0.0])
        );
    }

    #[test]
    fn separate_chords_give_the_same_pieces_as_the_general_sweep() {
        let spheres = [
            sphere([0.0; 3], 1.0, 0.7, [0.1, 0.2, 0.3]),
            sphere([0.0; 3], 1.0, 2.5, [0.9, 0.8, 0.7]),
        ];
        let sep = [ch(0.0, 1.0, 0, true), ch(1.5, 2.0, 1, false)];
        let mut fast = Vec::new();
        Sweep::default().pieces(&sep, &spheres, &mut fast);
        // The same chords plus a third that overlaps nothing of theirs but forces the
        // general sweep; its pieces must come out unchanged.
        let spheres3 = [spheres[0], spheres[1], sphere([0.0; 3], 1.0, 1.0, [0.5; 3])];
        let mut all = sep.to_vec();
        all.push(ch(3.0, 5.0, 2, true));
        all.push(ch(4.0, 6.0, 2, true));
        let mut general = Vec::new();
        Sweep::default().pieces(&all, &spheres3, &mut general);
        assert_eq!(&general[..2], &fast[..]);
    }

    #[test]
    fn huge_sigma_leaving_does_not_leave_garbage() {
        let spheres = [
            sphere([0.0; 3], 1.0, 1e300, [1.0; 3]),
            sphere([0.0; 3], 1.0, 1e-3, [0.5; 3]),
        ];
        let chords = [ch(0.0, 1.0, 0, true), ch(0.0, 2.0, 1, true)];
        let mut out = Vec::new();
        Sweep::default().pieces(&chords, &spheres, &mut out);
        assert_eq!(out[1].sigma, 1e-3);
        assert_eq!(out[1].color, [0.5; 3]);
    }

    #[test]
    fn tangency_of_directional_light() {
        // Primary ray along x at height 0, light straight up (+y); unit sphere at (0, 3, 0):
        // the vertical secondary rays touch it at x = ±1.
        let mut out = Vec::new();
        let light = LightKind::Directional { to_light: DVec3::Y };
        tangencies(
            DVec3::new(-5.0, 0.0, 0.0),
            DVec3::X,
            &light,
            DVec3::new(0.0, 3.0, 0.0),
            1.0,
            0.0,
            10.0,
            &mut out,
        );
        out.sort_by(f64::total_cmp);
        assert_eq!(out.len(), 2);
        assert!((out[0] - 4.0).abs() < 1e-12 && (out[1] - 6.0).abs() < 1e-12, "{out:?}");
    }

    #[test]
    fn tangency_of_point_light() {
        // Light at (0, 4, 0), unit sphere at (0, 2, 0): tangent lines from the light meet
        // y = 0 at |x| = 4 tan(asin(1/2)) = 4/√3.
        let mut out = Vec::new();
        let light = LightKind::Point {
            position: DVec3::new(0.0, 4.0, 0.0),
        };
        tangencies(
            DVec3::new(-5.0, 0.0, 0.0),
            DVec3::X,
            &light,
            DVec3::new(0.0, 2.0, 0.0),
            1.0,
            0.0,
            10.0,
            &mut out,
        );
        out.sort_by(f64::total_cmp);
        let x = 4.0 / 3f64.sqrt();
        assert_eq!(out.len(), 2, "{out:?}");
        assert!(
            (out[0] - (5.0 - x)).abs() < 1e-12 && (out[1] - (5.0 + x)).abs() < 1e-12,
            "{out:?}"
        );
    }
}
