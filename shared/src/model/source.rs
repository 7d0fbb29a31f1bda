//! The extended model's source term (MODEL.md §3, §5): the lights, the radiance
//! `L_j(x)` that reaches a point along its secondary ray (global shadows of every
//! particle on the way), the mean `S(x) = (1/m) Σ_j L_j(x)`, and the opaque limit
//! `S_opaque` of §5.

use glam::DVec3;

use super::candidates::LightCandidates;
use super::medium::{clip_and_cut_between, mean_color, Chord, Piece, Radiance, Sweep};
use crate::bvh::Bvh;
use crate::geometry::{chord, Sphere};
use crate::lightgrid::LightGrid;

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
}

/// Scratch space for source evaluations, reused across samples.
#[derive(Default)]
pub struct SourceScratch {
    pub(crate) chords: Vec<Chord>,
    pub(crate) opaque: Vec<Chord>,
    pub(crate) pieces: Vec<Piece>,
    pub(crate) sweep: Sweep,
}

impl SourceScene<'_> {
    /// Collect the chords of the secondary ray `x + s·l` that meet `s ∈ (s_a, s_b)`, a
    /// segment of its length (`0 ≤ s_a < s_b ≤ d`), from `cands` (or the tree), leaving
    /// out sphere `skip`.
    pub(crate) fn secondary_chords(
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
}
