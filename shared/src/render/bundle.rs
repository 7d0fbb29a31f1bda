//! Bundles of primary rays: the samples of a block of neighbouring pixels share one
//! walk of the tree (MODEL.md §7, §8).
//!
//! The block's rays lie in a cone (perspective: apex at the eye, around the mean
//! direction, half-angle to the farthest corner ray) or a cylinder (orthographic: along
//! the view direction, around the block's middle). One walk of the tree collects every
//! sphere that may meet it, up to a depth `D`, each with a lower bound `key` on where
//! any ray of the block can enter it; sorted by `(key, index)`. Each ray then tests the
//! candidates in that order and stops where the key passes its cull limit
//! (render/primary.rs): every sphere the single-ray walk of the tree would keep has its
//! key below that limit, so each ray gets the same chords, and the same bits, as alone.
//! A ray whose cull limit is still beyond `D` when the list ends walks the tree alone.
//!
//! Both steps read the tree's contiguous f32 copies of the spheres, not the scattered
//! spheres: the walk judges each by a ball that contains it ([`crate::bvh::GeoBall`]),
//! and each ray filters the candidates with the tree walk's own line test
//! ([`crate::bvh::LineFilter`]) before the exact chord test. Tiles are rendered this way
//! (`render_tile`), some 8×8 rays a block (docs/PERFORMANCE-14.md, "Issue 14: bundles of
//! primary rays").

use glam::DVec3;

use crate::camera::Ray;
use crate::geometry::U;
use crate::scene::Projection;

use super::PreparedScene;

/// The candidates of a block of rays.
#[derive(Default)]
pub struct Bundle {
    /// `(key, sphere, the tree's coarse copy of it)`, sorted by `(key, sphere)`.
    pub(crate) cands: Vec<(f64, u32, [f32; 4])>,
    /// The tree's coarse copies of the candidates, four at a time in the order of
    /// `cands` (`[x, y, z, r]`, four lanes each; the last group padded with NaN centres):
    /// each ray filters them as the tree's walk filters a leaf
    /// ([`crate::bvh::LineFilter::may_meet4`]), from one short run of memory.
    pub(crate) geo4: Vec<[[f32; 4]; 4]>,
    /// Every sphere whose key is at most this is in `cands`.
    pub(crate) depth: f64,
}

/// The cone (or cylinder) around a block's rays.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Shape {
    projection: Projection,
    /// Apex (perspective) or the middle of the origins (orthographic).
    origin: DVec3,
    axis: DVec3,
    /// Perspective: `cos θ`, `sin θ` of the half-angle (padded). Orthographic: the
    /// cylinder's radius in `sin` (padded), `cos` unused.
    cos: f64,
    sin: f64,
}

impl Shape {
    /// The shape around `rays` (their corners suffice: the block's directions, or
    /// origins, form a convex set spanned by them).
    pub(crate) fn around(projection: Projection, rays: &[Ray]) -> Shape {
        match projection {
            Projection::Perspective => {
                let origin = rays[0].origin;
                let axis = rays.iter().fold(DVec3::ZERO, |a, r| a + r.dir).normalize();
                // The largest angle to a corner, from the chord |d − a| = 2 sin(φ/2),
                // padded far beyond the rounding of the directions.
                let chord = rays.iter().map(|r| (r.dir - axis).length()).fold(0.0, f64::max);
                let half = 2.0 * (0.5 * chord).min(1.0).asin() * (1.0 + 1e-9) + 1e-9;
                let half = half.min(std::f64::consts::FRAC_PI_2);
                Shape {
                    projection,
                    origin,
                    axis,
                    cos: half.cos(),
                    sin: half.sin(),
                }
            }
            Projection::Orthographic => {
                let n = rays.len() as f64;
                let origin = rays.iter().fold(DVec3::ZERO, |a, r| a + r.origin) / n;
                let axis = rays[0].dir;
                let radius = rays
                    .iter()
                    .map(|r| {
                        let v = r.origin - origin;
                        (v - v.dot(axis) * axis).length()
                    })
                    .fold(0.0, f64::max);
                let scale = origin.abs().max_element() + radius;
                Shape {
                    projection,
                    origin,
                    axis,
                    cos: 1.0,
                    sin: radius * (1.0 + 1e-9) + 1e-9 * scale,
                }
            }
        }
    }

    /// May a ball of centre `c`, radius `r` meet the shape? Conservative: the rays'
    /// rounding and the chord test's uncertainty are far inside the padding.
    #[inline]
    pub(crate) fn meets(&self, c: DVec3, r: f64) -> bool {
        let v = c - self.origin;
        let along = v.dot(self.axis);
        let perp = (v - along * self.axis).length();
        let pad = 1e-9 * (v.abs().max_element() + r);
        match self.projection {
            // Distance to the cone's surface, or below it behind the apex (which only
            // accepts more).
            Projection::Perspective => perp * self.cos - along * self.sin <= r + pad,
            Projection::Orthographic => perp <= self.sin + r + pad,
        }
    }

    /// A lower bound on the ray parameter at which any ray of the block enters the
    /// ball: `|c − o| − r` from the common origin, or `(c − o)·f − r` from the plane
    /// of the origins, less a margin beyond their rounding.
    #[inline]
    pub(crate) fn key(&self, c: DVec3, r: f64) -> f64 {
        let v = c - self.origin;
        match self.projection {
            Projection::Perspective => {
                let d = v.length();
                d - r - 1e-9 * (d + r)
            }
            Projection::Orthographic => {
                let d = v.dot(self.axis);
                d - r - 1e-9 * (v.abs().max_element() + r + self.origin.abs().max_element() + self.sin)
            }
        }
    }
}

impl Bundle {
    /// Collect the candidates of `shape` with key at most `depth`.
    ///
    /// Each sphere is judged by the tree's coarse copy of it, a ball that contains it
    /// ([`crate::bvh::GeoBall`]): the shape test and the key only accept more, and a
    /// lower key only tests a sphere earlier, so each ray still gets every chord the
    /// single-ray walk gives it.
    pub(crate) fn collect(&mut self, scene: &PreparedScene, shape: &Shape, depth: f64) {
        self.depth = depth;
        let cands = &mut self.cands;
        cands.clear();
        scene.bvh.ball_candidates(
            // (Without a depth, as in a cloud no ray stops in, the key is not needed.)
            |c, r| shape.meets(c, r) && (depth == f64::INFINITY || shape.key(c, r) <= depth),
            |i, b| {
                // Padded for the near misses (a ray within λ of the ball, λ ≪ the pad).
                let r = b.radius * (1.0 + 1e-9) + 16.0 * U * (b.centre - shape.origin).abs().max_element();
                if shape.meets(b.centre, r) {
                    let key = shape.key(b.centre, b.radius);
                    if key <= depth {
                        cands.push((key, i, b.geo));
                    }
                }
            },
        );
        cands.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        self.geo4.clear();
        for group in cands.chunks(4) {
            let mut g4 = [[f32::NAN; 4]; 4];
            for (lane, &(_, _, g)) in group.iter().enumerate() {
                for axis in 0..4 {
                    g4[axis][lane] = g[axis];
                }
            }
            self.geo4.push(g4);
        }
    }
}
