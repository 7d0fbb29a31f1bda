//! Candidate lists for secondary rays (MODEL.md §3, §6): which spheres the secondary
//! rays from one span of a primary ray towards one light may cross, from the light's
//! grid or a region query of the tree, or "walk the tree" where the list would be long.
//! A complete list also gives every tangency break point of §6.

use glam::DVec3;

use super::source::{LightKind, SourceScene};
use crate::bvh::Triangle;
use crate::geometry::Sphere;

/// How the spheres that secondary rays from one primary-ray span may cross are found:
/// a short list from the light's grid or a region query, or the BVH when the list would
/// be long. The default walks the tree.
#[derive(Clone, Debug, Default)]
pub struct LightCandidates {
    ids: Vec<u32>,
    /// Where the list is ordered by entry key ([`LightCandidates::order_by_entry`]): per
    /// listed sphere, in the list's order (ascending), its *entry key* `k_i`. The
    /// sphere's chord along the secondary ray from any `x` starts at or after
    /// `entry_base(x) + k_i` ([`entry_base`]), so a secondary ray can stop testing the
    /// list once that lies beyond what it still needs (`SourceScene::secondary_chords`).
    keys: Vec<f64>,
    /// The largest `|coordinate| + radius` of a listed sphere (and `|P|` of a point
    /// light): the scale of the keys' and bases' rounding.
    scale: f64,
    /// Scratch of the sort by key.
    order: Vec<(f64, u32)>,
    /// Whether the list holds an opaque sphere (and is a segment's, so ordered by key):
    /// secondary rays may then stop testing it at an opaque entry.
    opaque: bool,
    /// Whether the list is known to hold no opaque sphere (set with the order by key):
    /// its rays then clip their chords without looking for an opaque entry.
    translucent: bool,
    listed: bool,
}

impl LightCandidates {
    /// The candidates (unique; in order of entry key where the list is a segment's, else
    /// by index), or `None`: every secondary ray walks the tree.
    #[inline]
    pub fn list(&self) -> Option<&[u32]> {
        self.listed.then_some(&self.ids[..])
    }

    /// The entry keys of [`LightCandidates::list`], in its order, and their scale.
    #[inline]
    pub(crate) fn keys(&self) -> (&[f64], f64) {
        (&self.keys, self.scale)
    }

    /// Whether the list holds an opaque sphere and is in order of entry key
    /// ([`LightCandidates::order_by_entry`]).
    #[inline]
    pub(crate) fn opaque(&self) -> bool {
        self.listed && self.opaque
    }

    /// Whether the list holds no opaque sphere (false where that is not known).
    #[inline]
    pub(crate) fn translucent(&self) -> bool {
        self.listed && self.translucent
    }

    /// Order a segment's list by entry key (ties: by index), so that secondary rays meet
    /// its spheres roughly front to back: their chords then arrive nearly in order of
    /// entry, which the sort by entry of every ray (`clip_and_cut_between`) finishes in
    /// about one comparison a chord (4 % of the protein's render); and where the list
    /// holds an opaque sphere, a ray stops testing them once they lie beyond an opaque
    /// entry (docs/MODEL.md §9.8). The value does not depend on the list's order: the
    /// chords are sorted by `(t_in, index)` before the sweep.
    ///
    /// A point `y` of sphere `i` on the secondary ray `x + s·l` has
    /// - towards a directional light (`l` fixed): `s = (y − x)·l ≥ c_i·l − r_i − x·l`;
    /// - towards a point light `P` at distance `D`: `|y − P| = D − s ≤ |c_i − P| + r_i`,
    ///   so `s ≥ D − (|c_i − P| + r_i)`.
    ///
    /// So `k_i = c_i·l − r_i` with base `−x·l`, or `k_i = −(|c_i − P| + r_i)` with base `D`.
    ///
    /// The list of a single point (`point`: an opaque particle's entry, one secondary ray
    /// per light) keeps its order (by index): sorting it would cost more than it saves.
    fn order_by_entry(&mut self, spheres: &[Sphere], kind: &LightKind, point: bool) {
        self.keys.clear();
        let any_opaque = self.ids.iter().any(|&i| spheres[i as usize].is_opaque());
        self.opaque = self.listed && !point && any_opaque;
        self.translucent = self.listed && !any_opaque;
        if !self.listed || point {
            return;
        }
        self.order.clear();
        let mut scale = 0.0f64;
        for &i in &self.ids {
            let s = &spheres[i as usize];
            let key = match *kind {
                LightKind::Directional { to_light } => s.center.dot(to_light) - s.radius,
                LightKind::Point { position } => -((s.center - position).length() + s.radius),
            };
            scale = scale.max(s.center.abs().max_element() + s.radius);
            self.order.push((key, i));
        }
        if let LightKind::Point { position } = *kind {
            scale += position.abs().max_element();
        }
        self.order
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        self.ids.clear();
        for &(k, i) in &self.order {
            self.ids.push(i);
            self.keys.push(k);
        }
        self.scale = scale;
    }
}

/// The base of the entry keys for the secondary ray from `x` (unit direction `l`, length
/// `d` to a point light): `−x·l` towards a directional light, `d` towards a point light
/// ([`LightCandidates::order_by_entry`]).
#[inline]
pub(crate) fn entry_base(kind: &LightKind, x: DVec3, l: DVec3, d: f64) -> f64 {
    match kind {
        LightKind::Directional { .. } => -x.dot(l),
        LightKind::Point { .. } => d,
    }
}

/// The most spheres a list from a light's grid may hold before secondary rays walk the
/// tree instead (testing every listed sphere would then cost more than the walk).
pub const GRID_CANDIDATE_LIMIT: usize = 192;
/// The same for the tree's region query, which costs more the more it finds.
pub const REGION_CANDIDATE_LIMIT: usize = 48;

impl SourceScene<'_> {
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
            out.order_by_entry(self.spheres, &self.lights[j].kind, a == b);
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
                    out.opaque = false;
                    out.translucent = true;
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
        out.order_by_entry(self.spheres, &self.lights[j].kind, a == b);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightgrid::tests::lcg;
    use crate::model::fixture::LitFixture;
    use crate::model::source::{SourceScratch, Trim};

    /// A cloud of overlapping spheres, every third opaque, the rest of various σ.
    fn cloud(n: usize) -> Vec<Sphere> {
        let mut next = lcg(7);
        (0..n)
            .map(|i| Sphere {
                center: DVec3::new(next() * 4.0 - 2.0, next() * 4.0 - 2.0, next() * 4.0 - 2.0),
                radius: 0.1 + 0.25 * next(),
                sigma: if i % 3 == 0 { f64::INFINITY } else { 0.2 + 3.0 * next() },
                color: [next(), next(), next()],
            })
            .collect()
    }

    /// A list with an opaque sphere is in order of entry key, every key is a lower bound
    /// on where its sphere's chord starts, and a secondary ray that stops testing it
    /// beyond an opaque entry gives the value of the whole list, bit for bit, with a bound
    /// no larger (the chords left out add no error terms).
    #[test]
    fn a_ray_that_stops_at_an_opaque_entry_keeps_the_whole_lists_value() {
        let kinds = [
            LightKind::Directional {
                to_light: DVec3::new(0.3, -0.5, 0.8).normalize(),
            },
            LightKind::Point {
                position: DVec3::new(2.5, 3.0, -2.8),
            },
        ];
        let fixture = LitFixture::new(cloud(400), &kinds);
        let (spheres, lights) = (&fixture.spheres, &fixture.lights);
        let src = fixture.source();
        let mut next = lcg(11);
        let mut scratch = SourceScratch::default();
        let (mut compared, mut stopped, mut left_out) = (0, 0, 0);
        for _ in 0..300 {
            let a = DVec3::new(next() * 3.0 - 1.5, next() * 3.0 - 1.5, next() * 3.0 - 1.5);
            let b = a + DVec3::new(next() - 0.5, next() - 0.5, next() - 0.5) * 0.3;
            for j in 0..lights.len() {
                let mut cands = LightCandidates::default();
                src.candidates(a, b, j, &mut cands);
                if !cands.opaque() {
                    continue;
                }
                let (keys, _) = cands.keys();
                assert!(keys.windows(2).all(|w| w[0] <= w[1]), "keys in order");
                let mut whole = cands.clone();
                whole.opaque = false;
                for n in 0..=4 {
                    let x = a + (b - a) * (n as f64 / 4.0);
                    let (l, d) = lights[j].secondary(x).unwrap();
                    let base = entry_base(&kinds[j], x, l, d);
                    // Every chord starts at or after its key's bound.
                    let mut chords = Vec::new();
                    let mut g = 0.0;
                    src.secondary_chords(x, l, (0.0, d), &whole, None, 0.0, None, &mut chords, &mut g);
                    for c in &chords {
                        let k = cands.ids.iter().position(|&i| i == c.index).unwrap();
                        assert!(c.t_in >= base + keys[k] - 1e-12, "chord of {} before its key", c.index);
                    }
                    let trim = Trim::new(&cands, &kinds[j], x, l, d, 0.0);
                    let mut g2 = 0.0;
                    let mut part = Vec::new();
                    if src
                        .secondary_chords(x, l, (0.0, d), &cands, None, 0.0, Some(trim), &mut part, &mut g2)
                        .is_some()
                    {
                        // What was left out starts beyond an opaque entry collected.
                        let entry = part
                            .iter()
                            .filter(|c| spheres[c.index as usize].is_opaque())
                            .map(|c| c.t_in)
                            .fold(f64::INFINITY, f64::min);
                        for c in chords.iter().filter(|c| !part.iter().any(|p| p.index == c.index)) {
                            assert!(c.t_in > entry, "chord of {} left out before the opaque entry", c.index);
                            left_out += 1;
                        }
                        stopped += 1;
                    }
                    let (v_trim, e_trim) = src.light_radiance(x, 0.0, j, &cands, None, &mut scratch);
                    let (v_whole, e_whole) = src.light_radiance(x, 0.0, j, &whole, None, &mut scratch);
                    assert_eq!(v_trim, v_whole, "value at {x} towards light {j}");
                    assert!(e_trim <= e_whole, "bound {e_trim} above the whole list's {e_whole}");
                    compared += 1;
                }
            }
        }
        assert!(
            compared > 200 && stopped > 50 && left_out > 50,
            "{compared} compared, {stopped} stopped early, {left_out} chords left out"
        );
    }
}
