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
use rayon::prelude::*;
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

/// Scenes with more spheres than this are built over clusters of 8 (see [`Bvh::build`]).
pub const CLUSTER_ABOVE: usize = 4_000_000;

/// The 63-bit Morton code of a point in the unit cube (21 bits per axis).
fn morton(p: DVec3) -> u64 {
    fn spread(v: f64) -> u64 {
        let mut x = ((v.clamp(0.0, 1.0) * ((1u64 << 21) - 1) as f64) as u64) & 0x1f_ffff;
        x = (x | x << 32) & 0x1f_0000_0000_ffff;
        x = (x | x << 16) & 0x1f_0000_ff00_00ff;
        x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
        x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
        x = (x | x << 2) & 0x1249_2492_4924_9249;
        x
    }
    spread(p.x) | spread(p.y) << 1 | spread(p.z) << 2
}

struct PrimBox(Aabb);

impl Boundable for PrimBox {
    fn aabb(&self) -> Aabb {
        self.0
    }
}

/// Round an f64 down (or up) to the nearest f32 that does not lie inside the interval.
pub(crate) fn f32_down(x: f64) -> f32 {
    let y = x as f32;
    if (y as f64) > x {
        y.next_down()
    } else {
        y
    }
}

pub(crate) fn f32_up(x: f64) -> f32 {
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

/// A node of the flattened tree: its box in f64 (local frame, padded), and either two
/// children at `first` and `first + 1` (`count == 0`) or `count` primitives from
/// `first` in the primitive list.
#[derive(Clone, Copy, Debug)]
struct Node {
    lo: DVec3,
    hi: DVec3,
    first: u32,
    count: u32,
}

/// The slab test of a ray against boxes, in the tree's local frame.
struct Slab {
    o: DVec3,
    inv: DVec3,
}

impl Slab {
    fn new(o: DVec3, dir: DVec3) -> Slab {
        // A finite stand-in for 1/0 keeps 0 · (1/d) from being NaN when the ray lies in
        // a slab's plane, so the plain comparisons below (minsd/maxsd, not the
        // NaN-aware f64::min) are exact: a ray in the plane counts as inside the slab,
        // a ray parallel to it outside gets an empty interval, as with ±∞.
        let inv = (DVec3::ONE / dir).map(|v| if v.is_finite() { v } else { 1e300f64.copysign(v) });
        Slab { o, inv }
    }

    /// The ray's parameter interval `[t0, t1]` inside the box, clipped to
    /// `[t_min, t_max]`; empty where `t0 > t1`.
    #[inline(always)]
    fn interval(&self, lo: DVec3, hi: DVec3, t_min: f64, t_max: f64) -> (f64, f64) {
        #[inline(always)]
        fn lt_min(a: f64, b: f64) -> f64 {
            if a < b {
                a
            } else {
                b
            }
        }
        #[inline(always)]
        fn gt_max(a: f64, b: f64) -> f64 {
            if a > b {
                a
            } else {
                b
            }
        }
        let a = (lo - self.o) * self.inv;
        let b = (hi - self.o) * self.inv;
        let t0 = gt_max(
            gt_max(gt_max(lt_min(a.x, b.x), lt_min(a.y, b.y)), lt_min(a.z, b.z)),
            t_min,
        );
        let t1 = lt_min(
            lt_min(lt_min(gt_max(a.x, b.x), gt_max(a.y, b.y)), gt_max(a.z, b.z)),
            t_max,
        );
        (t0, t1)
    }
}

/// The BVH over a scene's spheres.
pub struct Bvh {
    nodes: Vec<Node>,
    prims: Vec<u32>,
    /// Enough stack for a traversal of this tree.
    stack_depth: usize,
    /// The local frame's origin: the centre of the scene's bounding box.
    frame: DVec3,
    /// Extra padding in world units for the f64 traversal tests.
    pad: f64,
    /// Bounds of all spheres, world units (min, max); empty scene: `None`.
    bounds: Option<(DVec3, DVec3)>,
}

impl Bvh {
    /// Build over `spheres`; the primitive id of sphere `i` is `i`.
    ///
    /// Scenes of more than [`CLUSTER_ABOVE`] spheres are built over clusters of 8 (see
    /// below): obvhs' build needs some 300 bytes per primitive, which 100 million
    /// spheres could not afford, while clusters cost about a third more traversal work.
    pub fn build(spheres: &[Sphere], preset: BvhPreset) -> Bvh {
        let cluster = if spheres.len() > CLUSTER_ABOVE { 8 } else { 1 };
        Bvh::build_clustered(spheres, preset, cluster)
    }

    /// Build with `cluster` spheres per tree primitive.
    pub fn build_clustered(spheres: &[Sphere], preset: BvhPreset, cluster: usize) -> Bvh {
        if spheres.is_empty() {
            return Bvh {
                nodes: Vec::new(),
                prims: Vec::new(),
                stack_depth: 0,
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
        // Cluster the spheres: sort them along a Morton curve (ties by index) and take
        // runs of `cluster` as the tree's primitives. The tree is then built over N/8
        // boxes, which keeps obvhs' build memory to about 40 bytes per sphere, and its
        // leaves hold one cluster each. With `cluster = 1` the tree is obvhs' own.
        let cluster = cluster.max(1);
        let order: Vec<u32> = if cluster > 1 {
            let scale = if extent > 0.0 { 1.0 / extent } else { 0.0 };
            let mut keyed: Vec<(u64, u32)> = spheres
                .par_iter()
                .enumerate()
                .map(|(i, s)| (morton((s.center - lo) * scale), i as u32))
                .collect();
            keyed.par_sort_unstable();
            keyed.iter().map(|k| k.1).collect()
        } else {
            (0..spheres.len() as u32).collect()
        };
        let local_box = |s: &Sphere| {
            let a = s.center - frame - s.radius;
            let b = s.center - frame + s.radius;
            Aabb::new(
                Vec3A::new(f32_down(a.x), f32_down(a.y), f32_down(a.z)),
                Vec3A::new(f32_up(b.x), f32_up(b.y), f32_up(b.z)),
            )
        };
        let boxes: Vec<PrimBox> = order
            .par_chunks(cluster)
            .map(|c| {
                let mut bx = local_box(&spheres[c[0] as usize]);
                for &i in &c[1..] {
                    bx = bx.union(&local_box(&spheres[i as usize]));
                }
                PrimBox(bx)
            })
            .collect();
        let mut params = preset.params();
        if cluster > 1 {
            params.max_prims_per_leaf = 1;
        }
        let mut build_time = std::time::Duration::ZERO;
        let bvh: Bvh2 = obvhs::bvh2::builder::build_bvh2(&boxes, params, &mut build_time);
        drop(boxes);
        // The boxes already contain their spheres exactly; the padding covers the
        // rounding of the f64 slab and distance tests, which is far smaller.
        let pad = 1e-9 * extent.max(f64::MIN_POSITIVE);
        // Flatten: each leaf lists its spheres contiguously in `prims`.
        let mut prims = Vec::with_capacity(spheres.len());
        let nodes = bvh
            .nodes
            .iter()
            .map(|n| {
                let (first, count) = if n.prim_count > 0 {
                    let start = prims.len();
                    let ids = &bvh.primitive_indices[n.first_index as usize..(n.first_index + n.prim_count) as usize];
                    for &c in ids {
                        let c = c as usize * cluster;
                        prims.extend_from_slice(&order[c..(c + cluster).min(order.len())]);
                    }
                    (start as u32, (prims.len() - start) as u32)
                } else {
                    (n.first_index, 0)
                };
                Node {
                    lo: DVec3::new(n.aabb.min.x as f64, n.aabb.min.y as f64, n.aabb.min.z as f64) - pad,
                    hi: DVec3::new(n.aabb.max.x as f64, n.aabb.max.y as f64, n.aabb.max.z as f64) + pad,
                    first,
                    count,
                }
            })
            .collect();
        Bvh {
            nodes,
            prims,
            stack_depth: bvh.max_depth + 2,
            frame,
            pad,
            bounds: Some((lo, hi)),
        }
    }

    /// The bounds of all spheres, or `None` for an empty scene.
    pub fn bounds(&self) -> Option<(DVec3, DVec3)> {
        self.bounds
    }

    /// Number of nodes, for memory reports.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Bytes held by the tree.
    pub fn memory_bytes(&self) -> usize {
        self.nodes.capacity() * std::mem::size_of::<Node>() + self.prims.capacity() * 4
    }

    /// Visit every node whose box the predicate accepts (children are tested before
    /// they are pushed); call `leaf` for each primitive of an accepted leaf.
    #[inline]
    fn traverse(&self, mut accept: impl FnMut(DVec3, DVec3) -> bool, mut leaf: impl FnMut(u32)) {
        let Some(root) = self.nodes.first() else {
            return;
        };
        if !accept(root.lo, root.hi) {
            return;
        }
        // A fixed stack for the usual tree depths, a heap one for pathological trees.
        let mut small = [0u32; 128];
        let mut big = Vec::new();
        let stack: &mut [u32] = if self.stack_depth <= small.len() {
            &mut small
        } else {
            big.resize(self.stack_depth, 0);
            &mut big
        };
        let mut len = 1;
        stack[0] = 0;
        while len > 0 {
            len -= 1;
            let n = &self.nodes[stack[len] as usize];
            if n.count > 0 {
                let first = n.first as usize;
                for &p in &self.prims[first..first + n.count as usize] {
                    leaf(p);
                }
                continue;
            }
            for c in [n.first + 1, n.first] {
                let child = &self.nodes[c as usize];
                if accept(child.lo, child.hi) {
                    stack[len] = c;
                    len += 1;
                }
            }
        }
    }

    /// Call `f` with the id of every sphere whose box the ray segment `o + t·d`,
    /// `t ∈ [0, t_max]`, may touch. A superset of the spheres it hits.
    pub fn ray_candidates(&self, origin: DVec3, dir: DVec3, t_max: f64, f: impl FnMut(u32)) {
        self.ray_candidates_between(origin, dir, 0.0, t_max, f);
    }

    /// The same for `t ∈ [t_min, t_max]`.
    pub fn ray_candidates_between(&self, origin: DVec3, dir: DVec3, t_min: f64, t_max: f64, f: impl FnMut(u32)) {
        let slab = Slab::new(origin - self.frame, dir);
        self.traverse(
            |lo, hi| {
                let (t0, t1) = slab.interval(lo, hi, t_min, t_max);
                t0 <= t1
            },
            f,
        );
    }

    /// Front-to-back traversal of the ray `o + t·d`, `t ≥ 0`, that stops early: the
    /// near child is visited first, and a node is skipped when its box's entry `t`
    /// exceeds the current `limit`. `leaf` gets the spheres of each leaf reached and
    /// returns the new limit, which may only shrink.
    ///
    /// Every sphere whose box the ray enters at some `t ≤ L` (`L` the final limit) is
    /// passed to `leaf`: a node skipped had its entry above the limit of its time, which
    /// is at least `L`, and the boxes contain their spheres. Which further spheres are
    /// passed depends on the tree, so a caller must ignore those that start beyond `L`
    /// and make the limit a function of the spheres before it (MODEL.md §8).
    pub fn ray_ordered(&self, origin: DVec3, dir: DVec3, limit: f64, mut leaf: impl FnMut(&[u32]) -> f64) {
        let Some(root) = self.nodes.first() else {
            return;
        };
        let slab = Slab::new(origin - self.frame, dir);
        let mut limit = limit;
        let (t0, t1) = slab.interval(root.lo, root.hi, 0.0, f64::INFINITY);
        if t0 > t1 || t0 > limit {
            return;
        }
        // Entries (node, entry t); the same fixed/heap stack as `traverse`.
        let mut small = [(0u32, 0f64); 128];
        let mut big = Vec::new();
        let stack: &mut [(u32, f64)] = if self.stack_depth <= small.len() {
            &mut small
        } else {
            big.resize(self.stack_depth, (0, 0.0));
            &mut big
        };
        let mut len = 1;
        stack[0] = (0, t0);
        while len > 0 {
            len -= 1;
            let (id, t_entry) = stack[len];
            if t_entry > limit {
                continue;
            }
            let n = &self.nodes[id as usize];
            if n.count > 0 {
                let first = n.first as usize;
                limit = leaf(&self.prims[first..first + n.count as usize]);
                continue;
            }
            let (a, b) = (n.first, n.first + 1);
            let (na, nb) = (&self.nodes[a as usize], &self.nodes[b as usize]);
            let (a0, a1) = slab.interval(na.lo, na.hi, 0.0, limit);
            let (b0, b1) = slab.interval(nb.lo, nb.hi, 0.0, limit);
            let hit_a = a0 <= a1;
            let hit_b = b0 <= b1;
            // Push the far child first, so the near one is popped next.
            match (hit_a, hit_b) {
                (true, true) => {
                    let (near, far) = if b0 < a0 {
                        ((b, b0), (a, a0))
                    } else {
                        ((a, a0), (b, b0))
                    };
                    stack[len] = far;
                    stack[len + 1] = near;
                    len += 2;
                }
                (true, false) => {
                    stack[len] = (a, a0);
                    len += 1;
                }
                (false, true) => {
                    stack[len] = (b, b0);
                    len += 1;
                }
                (false, false) => {}
            }
        }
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
        for (preset, cluster) in BvhPreset::ALL.into_iter().flat_map(|p| [(p, 1), (p, 8), (p, 3)]) {
            let bvh = Bvh::build_clustered(&s, preset, cluster);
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
    fn axis_aligned_rays_find_their_spheres() {
        // Direction components of exactly 0 take the finite stand-in for 1/0; a ray
        // grazing a box face must still find the sphere inside.
        let s = spheres(300);
        for cluster in [1, 8] {
            let bvh = Bvh::build_clustered(&s, BvhPreset::Fast, cluster);
            for (i, sp) in s.iter().enumerate() {
                for (o, d) in [
                    (DVec3::new(-5.0, sp.center.y, sp.center.z), DVec3::X),
                    (DVec3::new(sp.center.x, 20.0, sp.center.z), DVec3::NEG_Y),
                    (DVec3::new(sp.center.x, sp.center.y + 0.999 * sp.radius, -5.0), DVec3::Z),
                ] {
                    let mut cand = Vec::new();
                    bvh.ray_candidates(o, d, f64::INFINITY, |p| cand.push(p));
                    assert!(
                        cand.contains(&(i as u32)),
                        "cluster {cluster}: sphere {i} missed along {d:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn region_candidates_include_every_meeting_sphere() {
        let s = spheres(500);
        let bvh = Bvh::build_clustered(&s, BvhPreset::Fast, 8);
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
