//! Candidate lists for secondary rays (MODEL.md §3, §6): which spheres the secondary
//! rays from one span of a primary ray towards one light may cross, from the light's
//! grid or a region query of the tree, or "walk the tree" where the list would be long.
//! A complete list also gives every tangency break point of §6.

use glam::DVec3;

use super::source::{LightKind, SourceScene};
use crate::bvh::Triangle;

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
