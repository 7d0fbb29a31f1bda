//! The secondary rays of one rule application, evaluated together.
//!
//! The new nodes of one rung of the ladder on one sub-interval (docs/MODEL.md §9.6, §9.8:
//! 7 for K7, 8 for P15, 16 for P31) send their secondary rays to the same light with the
//! same candidate list. Ray by ray, each candidate's sphere is loaded and tested once per
//! ray; here the chords of all the rays are collected candidate by candidate, so each
//! sphere is loaded once for all of them and the test's branches, which go the same way
//! for neighbouring nodes between two break points, are predicted. Every ray then ends
//! exactly as [`SourceScene::light_radiance`] ends it: the same chords in the same order,
//! the same sums, the same bits.

use glam::DVec3;

use super::candidates::LightCandidates;
use super::medium::Chord;
use super::source::{record_hit, secondary_lam, SourceScene, SourceScratch};
use crate::geometry::chord_hit_from;

/// The most rays collected together; longer batches are taken in parts.
pub const BATCH_MAX: usize = 8;

impl SourceScene<'_> {
    /// `out[n] = self.light_radiance(xs[n], lams[n], j, cands, None, s)` for every `n`,
    /// bit for bit. Lists with an opaque candidate (whose rays collect only as far as
    /// they matter) and rays that walk the tree go ray by ray.
    pub fn light_radiance_batch(
        &self,
        xs: &[DVec3],
        lams: &[f64],
        j: usize,
        cands: &LightCandidates,
        s: &mut SourceScratch,
        out: &mut [([f64; 3], f64)],
    ) {
        debug_assert!(xs.len() == lams.len() && xs.len() == out.len());
        let ids = match cands.list() {
            Some(ids) if !cands.opaque() && xs.len() > 1 => ids,
            _ => {
                for n in 0..xs.len() {
                    out[n] = self.light_radiance(xs[n], lams[n], j, cands, None, s);
                }
                return;
            }
        };
        let light = &self.lights[j];
        let mut chords = std::mem::take(&mut s.batch);
        if chords.len() < BATCH_MAX {
            chords.resize_with(BATCH_MAX, Vec::new);
        }
        for start in (0..xs.len()).step_by(BATCH_MAX) {
            let stop = (start + BATCH_MAX).min(xs.len());
            // The rays of this part that have a direction (a point light's own position
            // has none: its value is the light's).
            let mut rays = [Ray::default(); BATCH_MAX];
            let mut live = 0;
            for n in start..stop {
                match light.secondary(xs[n]) {
                    Some((l, d)) => {
                        rays[live] = Ray {
                            x: xs[n],
                            l,
                            d,
                            lam0: secondary_lam(light, xs[n], lams[n]),
                            g: 0.0,
                            node: n,
                        };
                        chords[live].clear();
                        live += 1;
                    }
                    None => out[n] = (light.intensity, 0.0),
                }
            }
            if live == 0 {
                continue;
            }
            // As many lanes as the rays fill, in pairs (a pair is one SSE2 operation; the
            // first rung of the Lobatto ladder sends 3 rays, its climb 2, KL7 at once 5):
            // the same operations per lane, so the same bits.
            let rays = &mut rays[..live];
            match live {
                1..=2 => self.collect::<2>(ids, rays, &mut chords),
                3..=4 => self.collect::<4>(ids, rays, &mut chords),
                5..=6 => self.collect::<6>(ids, rays, &mut chords),
                _ => self.collect::<BATCH_MAX>(ids, rays, &mut chords),
            }
            for (r, c) in rays.iter().zip(chords.iter_mut()) {
                std::mem::swap(&mut s.chords, c);
                out[r.node] = self.listed_tail(light, r.x, r.l, r.d, r.g, cands.translucent(), s);
                std::mem::swap(&mut s.chords, c);
            }
        }
        s.batch = chords;
    }

    /// The chords of every candidate `ids` on each of `rays` (at most `N`), into
    /// `chords[n]`: the rays' origins and directions by coordinate in `N` lanes, every
    /// lane filled (the unused ones with the first ray), so that the first half of the
    /// chord test runs over all lanes at once.
    #[inline(always)]
    fn collect<const N: usize>(&self, ids: &[u32], rays: &mut [Ray], chords: &mut [Vec<Chord>]) {
        let lanes = Lanes::<N>::new(rays);
        for &i in ids {
            let sp = &self.spheres[i as usize];
            let (b, l2) = lanes.closest_approach(sp.center);
            for (n, (r, c)) in rays.iter_mut().zip(chords.iter_mut()).enumerate() {
                let hit = chord_hit_from(b[n], l2[n], sp.radius, r.lam0);
                record_hit(sp, i, hit, (0.0, r.d), c, &mut r.g);
            }
        }
    }
}

/// One ray of a batch: from `x` along `l` for `d`, lateral uncertainty `lam0`, its
/// chords' errors so far `g`, and its place in the batch.
#[derive(Clone, Copy, Debug, Default)]
struct Ray {
    x: DVec3,
    l: DVec3,
    d: f64,
    lam0: f64,
    g: f64,
    node: usize,
}

/// A batch's origins `x` and directions `l` by coordinate, `N` lanes.
struct Lanes<const N: usize> {
    x: [[f64; N]; 3],
    l: [[f64; N]; 3],
}

impl<const N: usize> Lanes<N> {
    /// The lanes of `rays` (at least one, at most `N`).
    fn new(rays: &[Ray]) -> Lanes<N> {
        debug_assert!(!rays.is_empty() && rays.len() <= N);
        let mut lanes = Lanes {
            x: [[0.0; N]; 3],
            l: [[0.0; N]; 3],
        };
        for n in 0..N {
            let r = rays.get(n).unwrap_or(&rays[0]);
            for (c, (x, l)) in r.x.to_array().into_iter().zip(r.l.to_array()).enumerate() {
                lanes.x[c][n] = x;
                lanes.l[c][n] = l;
            }
        }
        lanes
    }

    /// Per lane, `b = f·l` and `|f − b·l|²` with `f = x − M`: the first half of
    /// [`crate::geometry::chord_hit`], operation for operation as it computes them (glam's
    /// `dot` sums left to right), so the rest gives the same bits.
    #[inline(always)]
    fn closest_approach(&self, m: DVec3) -> ([f64; N], [f64; N]) {
        let (mut b, mut l2) = ([0.0; N], [0.0; N]);
        for n in 0..N {
            let (fx, fy, fz) = (self.x[0][n] - m.x, self.x[1][n] - m.y, self.x[2][n] - m.z);
            let (lx, ly, lz) = (self.l[0][n], self.l[1][n], self.l[2][n]);
            let bn = fx * lx + fy * ly + fz * lz;
            let (qx, qy, qz) = (fx - bn * lx, fy - bn * ly, fz - bn * lz);
            b[n] = bn;
            l2[n] = qx * qx + qy * qy + qz * qz;
        }
        (b, l2)
    }
}

/// Kept by [`SourceScratch`]: one chord list per ray of a batch.
pub(crate) type BatchChords = Vec<Vec<Chord>>;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Sphere;
    use crate::lightgrid::tests::lcg;
    use crate::model::fixture::LitFixture;
    use crate::model::source::LightKind;

    /// Overlapping spheres of various σ; with `opaque`, every fifth is opaque.
    fn cloud(n: usize, opaque: bool) -> Vec<Sphere> {
        let mut next = lcg(5);
        (0..n)
            .map(|i| Sphere {
                center: DVec3::new(next() * 4.0 - 2.0, next() * 4.0 - 2.0, next() * 4.0 - 2.0),
                radius: 0.1 + 0.3 * next(),
                sigma: if opaque && i % 5 == 0 {
                    f64::INFINITY
                } else {
                    0.2 + 3.0 * next()
                },
                color: [next(), next(), next()],
            })
            .collect()
    }

    /// Batches of every size a rule sends (and longer ones, in parts; over four lanes and
    /// over eight) give each ray's value and bound bit for bit as one ray at a time does:
    /// listed rays, lists with an opaque sphere, rays that walk the tree, and a ray from
    /// the point light itself.
    #[test]
    fn a_batch_gives_each_rays_bits() {
        for opaque in [false, true] {
            let light_pos = DVec3::new(0.4, 0.3, -0.2);
            let kinds = [
                LightKind::Directional {
                    to_light: DVec3::new(0.3, -0.5, 0.8).normalize(),
                },
                LightKind::Point { position: light_pos },
            ];
            let fixture = LitFixture::new(cloud(500, opaque), &kinds);
            let lights = &fixture.lights;
            let src = fixture.source();
            let mut next = lcg(17);
            let mut one = SourceScratch::default();
            let mut many = SourceScratch::default();
            let (mut listed, mut chords) = (0, 0);
            for case in 0..240 {
                let a = DVec3::new(next() * 3.0 - 1.5, next() * 3.0 - 1.5, next() * 3.0 - 1.5);
                let b = a + DVec3::new(next() - 0.5, next() - 0.5, next() - 0.5) * 0.3;
                let n = [1, 2, 3, 4, 5, 7, 8, 11, 16, 31][case % 10];
                let mut xs: Vec<DVec3> = (0..n).map(|k| a + (b - a) * ((k as f64 + 0.5) / n as f64)).collect();
                let lams: Vec<f64> = (0..n).map(|k| 1e-15 * k as f64).collect();
                if case % 11 == 3 {
                    xs[n / 2] = light_pos;
                }
                if case % 13 == 5 {
                    // Every ray of the batch from the point light itself.
                    xs.iter_mut().for_each(|x| *x = light_pos);
                }
                for j in 0..lights.len() {
                    let mut cands = LightCandidates::default();
                    if case % 9 != 0 {
                        // Otherwise no list: the rays walk the tree.
                        src.candidates(a, b, j, &mut cands);
                    }
                    if cands.list().is_some() && !cands.opaque() {
                        listed += 1;
                    }
                    let mut got = vec![([0.0; 3], 0.0); n];
                    src.light_radiance_batch(&xs, &lams, j, &cands, &mut many, &mut got);
                    for k in 0..n {
                        let want = src.light_radiance(xs[k], lams[k], j, &cands, None, &mut one);
                        chords += one.chords.len();
                        assert_eq!(
                            (got[k].0.map(f64::to_bits), got[k].1.to_bits()),
                            (want.0.map(f64::to_bits), want.1.to_bits()),
                            "ray {k} of {n} towards light {j}, case {case}: {got:?} vs {want:?}"
                        );
                    }
                }
            }
            assert!(
                listed > 150 && chords > 5000,
                "{listed} listed batches, {chords} chords"
            );
        }
    }
}
