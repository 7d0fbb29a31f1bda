//! The bounding-volume hierarchy: a conservative filter over the spheres.
//!
//! The tree is built by obvhs (`binary`: PLOC, Meister & Bittner 2018, with
//! reinsertion; this is the only module that imports obvhs) over f32 boxes. The boxes
//! are built in a local frame centred on the scene, so that a scene far from the origin
//! keeps its f32 precision, and they are rounded *outwards*, so every box contains its
//! sphere exactly. Traversal is our own, over the binary tree collapsed into a 4-wide one
//! (`wide`), with a further padding: in f64 for region and secondary-ray queries, in
//! f32 for the primary walk ([`Bvh::ray_ordered`], widened well past its rounding), so a
//! node is culled only when the ray or region certainly misses it. The primary walk also
//! tests each leaf's spheres coarsely against the ray's line, on f32 copies that lie side
//! by side in leaf order. Which spheres are actually hit is decided afterwards by the
//! exact f64 test of [`crate::geometry`], so pixels never depend on the tree's layout or
//! build preset (MODEL.md §8).

use glam::DVec3;
use rayon::prelude::*;

use crate::geometry::{Sphere, U};

mod binary;
mod preset;
#[cfg(test)]
mod tests;
mod wide;

use binary::Binary;
pub use preset::{cluster_for, BvhPreset, CLUSTER_4_ABOVE, CLUSTER_8_ABOVE};
use wide::{Entry, NearLine, Node4, Slab4};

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

/// The slab test of a ray against boxes, in the tree's local frame, in f64.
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

#[inline(always)]
fn lt_min<T: PartialOrd>(a: T, b: T) -> T {
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn gt_max<T: PartialOrd>(a: T, b: T) -> T {
    if a > b {
        a
    } else {
        b
    }
}

/// f32's unit roundoff, `2^−24`.
const EPS32: f64 = 1.0 / (1u64 << 24) as f64;

/// The most primitives [`Bvh::ray_ordered`] hands to its callback at once.
const LEAF_BATCH: usize = 64;

/// Run `f` on a zeroed stack of at least `depth` entries: on the machine stack for the
/// usual depths (the smaller the array, the less there is to zero for each ray), on the
/// heap for pathological trees.
#[inline(always)]
fn with_stack<T: Copy + Default, R>(depth: usize, f: impl FnOnce(&mut [T]) -> R) -> R {
    if depth <= 64 {
        f(&mut [T::default(); 64])
    } else if depth <= 192 {
        f(&mut [T::default(); 192])
    } else {
        f(&mut vec![T::default(); depth])
    }
}

/// The BVH over a scene's spheres.
pub struct Bvh {
    /// The 4-wide tree ([`wide`]); the root is node 0 (none for an empty scene).
    nodes: Vec<Node4>,
    /// The root's box (local frame, f32), tested before any walk.
    root_box: ([f32; 3], [f32; 3]),
    /// How many nodes obvhs built (the binary tree's), for reports.
    node_count: usize,
    prims: Vec<u32>,
    /// Per entry of `prims`, its sphere's centre in the local frame (to the nearest f32)
    /// and radius (rounded up): a leaf's spheres side by side, so that the ray's coarse
    /// test reads one short run of memory, not one scattered 64-byte sphere each.
    geo: Vec<[f32; 4]>,
    /// The largest `|centre|` of `geo`, and the largest coordinate of any box.
    geo_m: f64,
    box_m: f64,
    /// Enough stack for a traversal of this tree: a node pushes at most `WIDTH − 1` more
    /// entries than it pops, so `(WIDTH − 1)·depth + 1`.
    stack_depth: usize,
    /// The local frame's origin: the centre of the scene's bounding box.
    frame: DVec3,
    /// Extra padding in world units for the f64 traversal tests.
    pad: f64,
    /// Bounds of all spheres, world units (min, max); empty scene: `None`.
    bounds: Option<(DVec3, DVec3)>,
    /// Spheres per tree primitive (1: single spheres; see [`cluster_for`]).
    cluster: usize,
}

impl Bvh {
    /// Build over `spheres`; the primitive id of sphere `i` is `i`.
    ///
    /// Scenes of more than [`CLUSTER_4_ABOVE`] spheres are built over Morton-ordered
    /// clusters of 4, and above [`CLUSTER_8_ABOVE`] of 8 ([`cluster_for`]). PLOC is most
    /// of the build, and its time goes with the number of primitives: clusters of 4,
    /// collapsed into leaves of up to two (8 spheres, as the unclustered tree's), build a
    /// million spheres in half the time with the same render cost
    /// (docs/PERFORMANCE-14-TREE.md). Clusters of 8 (one per leaf) keep obvhs'
    /// build memory, some 300 bytes per primitive, affordable for 100 million spheres, at
    /// about a third more traversal work. The image is the same with any clustering.
    pub fn build(spheres: &[Sphere], preset: BvhPreset) -> Bvh {
        Bvh::build_clustered(spheres, preset, cluster_for(spheres.len()))
    }

    /// Build with `cluster` spheres per tree primitive.
    pub fn build_clustered(spheres: &[Sphere], preset: BvhPreset, cluster: usize) -> Bvh {
        if spheres.is_empty() {
            return Bvh {
                nodes: Vec::new(),
                root_box: ([0.0; 3], [0.0; 3]),
                node_count: 0,
                prims: Vec::new(),
                geo: Vec::new(),
                geo_m: 0.0,
                box_m: 0.0,
                stack_depth: 0,
                frame: DVec3::ZERO,
                pad: 0.0,
                bounds: None,
                cluster: cluster.max(1),
            };
        }
        Bvh::from_binary(&Binary::build(spheres, preset, cluster), spheres)
    }

    /// Collapse `bin` (built over `spheres`) into the wide tree.
    fn from_binary(bin: &Binary, spheres: &[Sphere]) -> Bvh {
        let frame = bin.frame;
        // The boxes already contain their spheres exactly; the padding covers the
        // rounding of the f64 slab and distance tests, which is far smaller.
        let pad = 1e-9 * bin.extent.max(f64::MIN_POSITIVE);
        // Nodes depth first, in the order a walk meets them; each leaf's spheres
        // contiguously in `prims` (and their coarse copies in `geo`).
        let mut prims = Vec::with_capacity(spheres.len());
        let mut leaves = 0;
        let (nodes, depth) = wide::collapse(
            &bin.tree.nodes,
            |i| bin.leaf_count(i),
            |i| {
                let start = prims.len();
                bin.leaf_spheres(i, &mut prims);
                leaves += 1;
                (start as u32, (prims.len() - start) as u32)
            },
        );
        let root = &bin.tree.nodes[0].aabb;
        let root_box = (root.min.to_array(), root.max.to_array());
        let box_m = (0..3)
            .map(|k| (root_box.0[k].abs() as f64).max(root_box.1[k].abs() as f64))
            .fold(0.0, f64::max);
        let geo: Vec<[f32; 4]> = prims
            .par_iter()
            .map(|&i| {
                let s = &spheres[i as usize];
                let c = s.center - frame;
                [c.x as f32, c.y as f32, c.z as f32, f32_up(s.radius)]
            })
            .collect();
        // (The largest of exact values: the same bits in any grouping.)
        let geo_m = geo
            .par_iter()
            .map(|g| DVec3::new(g[0] as f64, g[1] as f64, g[2] as f64).length())
            .reduce(|| 0.0, f64::max);
        Bvh {
            nodes,
            root_box,
            // The collapsed binary tree's: a full binary tree of `leaves` leaves.
            node_count: 2 * leaves - 1,
            prims,
            geo,
            geo_m,
            box_m,
            stack_depth: (wide::WIDTH - 1) * depth + 2,
            frame,
            pad,
            bounds: Some((bin.lo, bin.hi)),
            cluster: bin.cluster,
        }
    }

    /// A box in f64, padded for the f64 tests.
    #[inline(always)]
    fn box64(&self, (lo, hi): ([f32; 3], [f32; 3])) -> (DVec3, DVec3) {
        let v = |a: [f32; 3]| DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        (v(lo) - self.pad, v(hi) + self.pad)
    }

    /// The bounds of all spheres, or `None` for an empty scene.
    pub fn bounds(&self) -> Option<(DVec3, DVec3)> {
        self.bounds
    }

    /// Spheres per primitive of the tree as built (1, or the clusters of [`cluster_for`]),
    /// for reports.
    pub fn cluster(&self) -> usize {
        self.cluster
    }

    /// Number of nodes of obvhs's binary tree, for reports.
    pub fn node_count(&self) -> usize {
        self.node_count
    }

    /// Number of nodes of the wide tree the walks read.
    pub fn wide_node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Bytes held by the tree.
    pub fn memory_bytes(&self) -> usize {
        self.nodes.capacity() * std::mem::size_of::<Node4>()
            + self.prims.capacity() * 4
            + self.geo.capacity() * std::mem::size_of::<[f32; 4]>()
    }

    /// Visit every node whose box the predicate accepts (children are tested before
    /// they are pushed); call `leaf` for each primitive of an accepted leaf, leaves in
    /// the binary tree's left-to-right order.
    #[inline]
    fn traverse(&self, accept: impl FnMut(DVec3, DVec3) -> bool, mut leaf: impl FnMut(u32)) {
        self.traverse_slots(accept, |k| leaf(self.prims[k]));
    }

    /// [`Bvh::traverse`], `leaf` called with each primitive's slot in `prims` (and `geo`).
    #[inline]
    fn traverse_slots(&self, mut accept: impl FnMut(DVec3, DVec3) -> bool, mut leaf: impl FnMut(usize)) {
        if self.nodes.is_empty() {
            return;
        }
        let (lo, hi) = self.box64(self.root_box);
        if !accept(lo, hi) {
            return;
        }
        // (first, count) as in `Node4`.
        with_stack(self.stack_depth, |stack: &mut [(u32, u32)]| {
            let mut len = 1;
            stack[0] = (0, 0);
            while len > 0 {
                len -= 1;
                let (first, count) = stack[len];
                if count > 0 {
                    let first = first as usize;
                    for k in first..first + count as usize {
                        leaf(k);
                    }
                    continue;
                }
                let n = &self.nodes[first as usize];
                // The last slot pushed first, so the first is popped next.
                for c in (0..wide::WIDTH).rev() {
                    if n.count[c] == wide::EMPTY {
                        continue;
                    }
                    let (lo, hi) = self.box64(n.child_box(c));
                    if accept(lo, hi) {
                        stack[len] = (n.first[c], n.count[c]);
                        len += 1;
                    }
                }
            }
        });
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

    /// Front-to-back traversal of the ray `o + t·d`, `t ≥ 0`, that stops early: a node's
    /// children are visited nearest entry first, and a child is skipped when its box's
    /// entry `t` exceeds the current `limit`. `leaf` gets the spheres of each leaf reached
    /// (in batches of at most `LEAF_BATCH`) that the ray's line may pass within `reach`
    /// of, and returns the new limit, which may only shrink.
    ///
    /// Every sphere whose box the ray enters at some `t ≤ L` (`L` the final limit) and
    /// whose ball grown by `reach` the line meets is passed to `leaf`: a child skipped had
    /// its entry above the limit of its time, which is at least `L`; the boxes contain
    /// their spheres and their children's boxes; and both tests here are conservative
    /// (f32, widened well beyond their rounding: `wide::Slab4`, `wide::NearLine`).
    /// Which further spheres are passed depends on the tree, so a caller must ignore
    /// those that start beyond `L` and make the limit a function of the spheres before it
    /// (MODEL.md §8).
    pub fn ray_ordered(&self, origin: DVec3, dir: DVec3, reach: f64, limit: f64, mut leaf: impl FnMut(&[u32]) -> f64) {
        if self.nodes.is_empty() {
            return;
        }
        let o = origin - self.frame;
        let slab = Slab4::new(o, dir, self.box_m);
        let line = NearLine::new(o, dir, reach, self.geo_m);
        let mut limit = limit;
        let mut lim32 = f32_up(limit);
        let (t0, t1) = slab.box_single(&self.root_box.0, &self.root_box.1, 0.0, f32::INFINITY);
        if t0 > t1 || t0 > lim32 {
            return;
        }
        with_stack(self.stack_depth, |stack: &mut [Entry]| {
            let mut batch = [0u32; LEAF_BATCH];
            let mut hits = [(0f32, 0usize); wide::WIDTH];
            let mut len = 1;
            stack[0] = Entry {
                first: 0,
                count: 0,
                t: t0,
            };
            while len > 0 {
                len -= 1;
                let e = stack[len];
                if e.t > lim32 {
                    continue;
                }
                if e.count > 0 {
                    let first = e.first as usize;
                    let ids = &self.prims[first..first + e.count as usize];
                    let geo = &self.geo[first..first + e.count as usize];
                    for (ids, geo) in ids.chunks(LEAF_BATCH).zip(geo.chunks(LEAF_BATCH)) {
                        let mut k = 0;
                        for (&i, g) in ids.iter().zip(geo) {
                            batch[k] = i;
                            k += line.may_meet(g) as usize;
                        }
                        if k > 0 {
                            limit = leaf(&batch[..k]);
                            lim32 = f32_up(limit);
                        }
                    }
                    continue;
                }
                let n = &self.nodes[e.first as usize];
                let (t0, t1) = slab.interval(n, 0.0, lim32);
                // Far first, so the nearest is popped next.
                let k = wide::hits_far_first(n, &t0, &t1, &mut hits);
                for &(t, c) in &hits[..k] {
                    stack[len] = Entry {
                        first: n.first[c],
                        count: n.count[c],
                        t,
                    };
                    len += 1;
                }
            }
        });
    }

    /// Call `leaf` with every sphere of every leaf whose box may meet a ball that
    /// `accept(centre, radius)` accepts: the box's bounding ball (world space, centre and
    /// half-diagonal, padded). For bundles of primary rays (render/bundle.rs): `leaf` gets
    /// each sphere's id and its coarse copy ([`GeoBall`]), read from the tree's own
    /// contiguous copies instead of the scattered spheres.
    pub fn ball_candidates(&self, mut accept: impl FnMut(DVec3, f64) -> bool, mut leaf: impl FnMut(u32, GeoBall)) {
        let frame = self.frame;
        let pad = self.pad;
        // The coarse copy's centre is within ε·|c| ≤ ε·geo_m of the local centre (ε = 2⁻²⁴), and
        // adding the frame back rounds by u·(|c| + |frame|): padded far above both.
        let ball_pad = 4.0 * EPS32 * self.geo_m + 8.0 * U * (frame.abs().max_element() + self.geo_m);
        self.traverse_slots(
            |lo, hi| {
                let c = (lo + hi) * 0.5 + frame;
                let half = (hi - lo).length() * 0.5 * (1.0 + 1e-12) + pad;
                accept(c, half)
            },
            |k| {
                let g = self.geo[k];
                let centre = DVec3::new(g[0] as f64, g[1] as f64, g[2] as f64) + frame;
                leaf(
                    self.prims[k],
                    GeoBall {
                        centre,
                        radius: g[3] as f64 + ball_pad,
                        geo: g,
                    },
                );
            },
        );
    }

    /// The coarse test of the primary walk for one ray, to filter a bundle's candidates
    /// ([`GeoBall::geo`]) as the walk filters a leaf's: a sphere the ray's line passes
    /// within `reach` of is never rejected.
    pub fn line_filter(&self, origin: DVec3, dir: DVec3, reach: f64) -> LineFilter {
        LineFilter(NearLine::new(origin - self.frame, dir, reach, self.geo_m))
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

/// A sphere as the tree's coarse copy holds it: a ball in world space that contains the
/// sphere (the copy's centre, its radius rounded up and padded for the copy's rounding),
/// and the copy itself for [`LineFilter::may_meet4`].
#[derive(Clone, Copy, Debug)]
pub struct GeoBall {
    pub centre: DVec3,
    pub radius: f64,
    pub geo: [f32; 4],
}

/// See [`Bvh::line_filter`].
pub struct LineFilter(NearLine);

impl LineFilter {
    /// May the ray's line pass within its reach of four spheres, their coarse copies
    /// side by side (`[x, y, z, r]`, four lanes each)? Bit `k` set where the `k`-th may
    /// be met, as the tree walk's one-sphere test decides; a lane with a NaN centre never
    /// is.
    #[inline(always)]
    pub fn may_meet4(&self, geo: &[[f32; 4]; 4]) -> u32 {
        self.0.may_meet4(geo)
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
