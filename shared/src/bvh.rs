//! The bounding-volume hierarchy: a conservative filter over the spheres.
//!
//! The tree is built by obvhs (PLOC, Meister & Bittner 2018, with reinsertion; the only
//! module that imports obvhs) over f32 boxes. The boxes are built in a local frame
//! centred on the scene, so that a scene far from the origin keeps its f32 precision,
//! and they are rounded *outwards*, so every box contains its sphere exactly. Traversal
//! is our own, in f64, with a further padding: a node is culled only when the ray or
//! region certainly misses it. Which spheres are actually hit is decided afterwards by
//! the exact f64 test of [`crate::geometry`], so pixels never depend on the tree's
//! layout or build preset (MODEL.md §8).

use glam::{DVec3, Vec3A};
use obvhs::aabb::Aabb;
use obvhs::bvh2::Bvh2;
use obvhs::{Boundable, BvhBuildParams};
use serde::{Deserialize, Serialize};

use crate::geometry::Sphere;

/// How much effort goes into building the tree. Changes speed, never pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BvhPreset {
    /// One sphere per leaf, no optimisation: quickest to build.
    Fastest,
    /// obvhs' `fast_build`: good trees in little time (the default).
    #[default]
    Fast,
    /// obvhs' `medium_build`.
    Medium,
    /// obvhs' `slow_build`: best trees, for renders that run for hours.
    Slow,
}

impl BvhPreset {
    pub const ALL: [BvhPreset; 4] = [BvhPreset::Fastest, BvhPreset::Fast, BvhPreset::Medium, BvhPreset::Slow];

    fn params(self) -> BvhBuildParams {
        match self {
            BvhPreset::Fastest => BvhBuildParams::fastest_build(),
            BvhPreset::Fast => BvhBuildParams::fast_build(),
            BvhPreset::Medium => BvhBuildParams::medium_build(),
            BvhPreset::Slow => BvhBuildParams::slow_build(),
        }
    }
}

impl std::str::FromStr for BvhPreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fastest" => Ok(BvhPreset::Fastest),
            "fast" => Ok(BvhPreset::Fast),
            "medium" => Ok(BvhPreset::Medium),
            "slow" => Ok(BvhPreset::Slow),
            _ => Err(format!("BVH preset must be fastest, fast, medium or slow, got {s:?}")),
        }
    }
}

struct PrimBox(Aabb);

impl Boundable for PrimBox {
    fn aabb(&self) -> Aabb {
        self.0
    }
}

/// Round an f64 down (or up) to the nearest f32 that does not lie inside the interval.
fn f32_down(x: f64) -> f32 {
    let y = x as f32;
    if (y as f64) > x {
        y.next_down()
    } else {
        y
    }
}

fn f32_up(x: f64) -> f32 {
    let y = x as f32;
    if (y as f64) < x {
        y.next_up()
    } else {
        y
    }
}

/// A conservative query region for secondary rays: the convex hull of three points
/// (a triangle, possibly degenerate). See [`Bvh::region_candidates`].
#[derive(Clone, Copy, Debug)]
pub struct Triangle(pub DVec3, pub DVec3, pub DVec3);

/// The BVH over a scene's spheres.
pub struct Bvh {
    bvh: Bvh2,
    /// The local frame's origin: the centre of the scene's bounding box.
    frame: DVec3,
    /// Extra padding in world units for the f64 traversal tests.
    pad: f64,
    /// Bounds of all spheres, world units (min, max); empty scene: `None`.
    bounds: Option<(DVec3, DVec3)>,
}

impl Bvh {
    /// Build over `spheres`; the primitive id of sphere `i` is `i`.
    pub fn build(spheres: &[Sphere], preset: BvhPreset) -> Bvh {
        if spheres.is_empty() {
            return Bvh {
                bvh: Bvh2::default(),
                frame: DVec3::ZERO,
                pad: 0.0,
                bounds: None,
            };
        }
        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        for s in spheres {
            lo = lo.min(s.center - s.radius);
            hi = hi.max(s.center + s.radius);
        }
        let frame = (lo + hi) * 0.5;
        let extent = (hi - lo).max_element();
        let boxes: Vec<PrimBox> = spheres
            .iter()
            .map(|s| {
                let a = s.center - frame - s.radius;
                let b = s.center - frame + s.radius;
                PrimBox(Aabb::new(
                    Vec3A::new(f32_down(a.x), f32_down(a.y), f32_down(a.z)),
                    Vec3A::new(f32_up(b.x), f32_up(b.y), f32_up(b.z)),
                ))
            })
            .collect();
        let mut build_time = std::time::Duration::ZERO;
        let bvh = obvhs::bvh2::builder::build_bvh2(&boxes, preset.params(), &mut build_time);
        Bvh {
            bvh,
            frame,
            // The boxes already contain their spheres exactly; this covers the rounding
            // of the f64 slab and distance tests below, which is far smaller.
            pad: 1e-9 * extent.max(f64::MIN_POSITIVE),
            bounds: Some((lo, hi)),
        }
    }

    /// The bounds of all spheres, or `None` for an empty scene.
    pub fn bounds(&self) -> Option<(DVec3, DVec3)> {
        self.bounds
    }

    /// Number of nodes, for memory reports.
    pub fn node_count(&self) -> usize {
        self.bvh.nodes.len()
    }

    /// Bytes held by the tree.
    pub fn memory_bytes(&self) -> usize {
        self.bvh.nodes.capacity() * std::mem::size_of::<obvhs::bvh2::node::Bvh2Node>()
            + self.bvh.primitive_indices.capacity() * 4
    }

    fn node_box(&self, i: usize) -> (DVec3, DVec3) {
        let n = &self.bvh.nodes[i];
        let lo = DVec3::new(n.aabb.min.x as f64, n.aabb.min.y as f64, n.aabb.min.z as f64) - self.pad;
        let hi = DVec3::new(n.aabb.max.x as f64, n.aabb.max.y as f64, n.aabb.max.z as f64) + self.pad;
        (lo, hi)
    }

    /// Visit every node the predicate accepts; call `leaf` for each primitive of an
    /// accepted leaf.
    fn traverse(&self, mut accept: impl FnMut(DVec3, DVec3) -> bool, mut leaf: impl FnMut(u32)) {
        if self.bvh.nodes.is_empty() {
            return;
        }
        let mut stack: Vec<u32> = Vec::with_capacity(64);
        stack.push(0);
        while let Some(i) = stack.pop() {
            let (lo, hi) = self.node_box(i as usize);
            if !accept(lo, hi) {
                continue;
            }
            let n = &self.bvh.nodes[i as usize];
            if n.prim_count > 0 {
                let first = n.first_index as usize;
                for &p in &self.bvh.primitive_indices[first..first + n.prim_count as usize] {
                    leaf(p);
                }
            } else {
                stack.push(n.first_index + 1);
                stack.push(n.first_index);
            }
        }
    }

    /// Call `f` with the id of every sphere whose box the ray segment `o + t·d`,
    /// `t ∈ [0, t_max]`, may touch. A superset of the spheres it hits.
    pub fn ray_candidates(&self, origin: DVec3, dir: DVec3, t_max: f64, f: impl FnMut(u32)) {
        let o = origin - self.frame;
        let inv = DVec3::ONE / dir;
        self.traverse(
            |lo, hi| {
                let a = (lo - o) * inv;
                let b = (hi - o) * inv;
                // f64::min / max ignore the NaN of 0 · ∞ (a ray in a slab's plane).
                let t0 = a.x.min(b.x).max(a.y.min(b.y)).max(a.z.min(b.z)).max(0.0);
                let t1 = a.x.max(b.x).min(a.y.max(b.y)).min(a.z.max(b.z)).min(t_max);
                t0 <= t1
            },
            f,
        );
    }

    /// Collect into `out` every sphere that meets the triangle `tri` (world space), up to
    /// `limit` of them; returns `false` if there are more. Each sphere is tested exactly
    /// (its distance to the triangle against its radius, padded for rounding), so the
    /// set, and the overflow decision, do not depend on the tree (MODEL.md §8).
    pub fn region_candidates(&self, tri: &Triangle, spheres: &[Sphere], limit: usize, out: &mut Vec<u32>) -> bool {
        let local = Triangle(tri.0 - self.frame, tri.1 - self.frame, tri.2 - self.frame);
        let overflow = std::cell::Cell::new(false);
        let pad = self.pad;
        self.traverse(
            |lo, hi| {
                if overflow.get() {
                    return false;
                }
                let c = (lo + hi) * 0.5;
                let half = (hi - lo).length() * 0.5;
                distance_to_triangle(c, &local) <= half + pad
            },
            |p| {
                if overflow.get() {
                    return;
                }
                let s = &spheres[p as usize];
                if distance_to_triangle(s.center, tri) <= s.radius * (1.0 + 1e-12) + pad {
                    if out.len() == limit {
                        overflow.set(true);
                    } else {
                        out.push(p);
                    }
                }
            },
        );
        !overflow.get()
    }

    /// The world-space frame origin, for callers that need local coordinates.
    pub fn frame(&self) -> DVec3 {
        self.frame
    }
}

/// Distance from `p` to the closest point of the segment `[a, b]`.
pub fn distance_to_segment(p: DVec3, a: DVec3, b: DVec3) -> f64 {
    let ab = b - a;
    let len2 = ab.length_squared();
    let s = if len2 > 0.0 {
        ((p - a).dot(ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + s * ab)).length()
}

/// Distance from `p` to the closest point of the (filled) triangle; degenerate
/// triangles (a segment or a point) are handled as their edges.
pub fn distance_to_triangle(p: DVec3, t: &Triangle) -> f64 {
    let (a, b, c) = (t.0, t.1, t.2);
    let ab = b - a;
    let ac = c - a;
    let n = ab.cross(ac);
    let n2 = n.length_squared();
    let edges = || {
        distance_to_segment(p, a, b)
            .min(distance_to_segment(p, b, c))
            .min(distance_to_segment(p, c, a))
    };
    if n2.partial_cmp(&(1e-24 * ab.length_squared() * ac.length_squared())) != Some(std::cmp::Ordering::Greater) {
        return edges();
    }
    // Barycentric coordinates of the projection of p onto the plane.
    let ap = p - a;
    let v = ap.cross(ac).dot(n) / n2;
    let w = ab.cross(ap).dot(n) / n2;
    if v >= 0.0 && w >= 0.0 && v + w <= 1.0 {
        (ap.dot(n) / n2.sqrt()).abs()
    } else {
        edges()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spheres(n: usize) -> Vec<Sphere> {
        // A deterministic scatter of small spheres.
        (0..n)
            .map(|i| {
                let x = ((i * 7919) % 101) as f64 / 10.0;
                let y = ((i * 104729) % 97) as f64 / 10.0;
                let z = ((i * 1299709) % 89) as f64 / 10.0;
                Sphere {
                    center: DVec3::new(x, y, z),
                    radius: 0.05 + (i % 5) as f64 * 0.01,
                    sigma: 1.0,
                    color: [1.0; 3],
                }
            })
            .collect()
    }

    #[test]
    fn ray_candidates_include_every_hit() {
        let s = spheres(500);
        for preset in BvhPreset::ALL {
            let bvh = Bvh::build(&s, preset);
            for k in 0..200 {
                let o = DVec3::new(-1.0, (k % 20) as f64 * 0.5, (k / 20) as f64);
                let d = DVec3::new(1.0, 0.013 * k as f64 % 0.3, 0.02).normalize();
                let mut cand = Vec::new();
                bvh.ray_candidates(o, d, f64::INFINITY, |p| cand.push(p));
                for (i, sp) in s.iter().enumerate() {
                    if let Some((_, t1)) = crate::geometry::chord(o, d, sp.center, sp.radius) {
                        if t1 > 0.0 {
                            assert!(
                                cand.contains(&(i as u32)),
                                "preset {preset:?} ray {k} missed sphere {i}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn region_candidates_include_every_meeting_sphere() {
        let s = spheres(500);
        let bvh = Bvh::build(&s, BvhPreset::Fast);
        let tri = Triangle(
            DVec3::new(0.0, 0.0, 0.0),
            DVec3::new(10.0, 3.0, 5.0),
            DVec3::new(2.0, 9.0, 1.0),
        );
        let mut cand = Vec::new();
        assert!(bvh.region_candidates(&tri, &s, usize::MAX, &mut cand));
        for (i, sp) in s.iter().enumerate() {
            if distance_to_triangle(sp.center, &tri) < sp.radius {
                assert!(cand.contains(&(i as u32)), "missed sphere {i}");
            }
        }
        let mut few = Vec::new();
        assert!(!bvh.region_candidates(&tri, &s, 3, &mut few));
    }

    #[test]
    fn triangle_distance() {
        let t = Triangle(DVec3::ZERO, DVec3::X, DVec3::Y);
        assert_eq!(distance_to_triangle(DVec3::new(0.25, 0.25, 2.0), &t), 2.0);
        assert_eq!(distance_to_triangle(DVec3::new(-1.0, 0.0, 0.0), &t), 1.0);
        let seg = Triangle(DVec3::ZERO, DVec3::X, DVec3::X);
        assert_eq!(distance_to_triangle(DVec3::new(0.5, 3.0, 0.0), &seg), 3.0);
    }
}
