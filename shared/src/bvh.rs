//! The bounding-volume hierarchy: a conservative filter over the spheres.
//!
//! The tree is built by obvhs (PLOC, Meister & Bittner 2018, with reinsertion; the only
//! module that imports obvhs) over f32 boxes. The boxes are built in a local frame
//! centred on the scene, so that a scene far from the origin keeps its f32 precision,
//! and they are rounded *outwards*, so every box contains its sphere exactly. Traversal
//! is our own, with a further padding: in f64 for region and secondary-ray queries, in
//! f32 for the primary walk ([`Bvh::ray_ordered`], widened well past its rounding), so
//! a node is culled only when the ray or region certainly misses it. The primary walk
//! also tests each leaf's spheres coarsely against the ray's line, on f32 copies that
//! lie side by side in leaf order. Which spheres are actually hit is decided afterwards by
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
    /// obvhs' `very_fast_build`: `fast` with a narrower PLOC search and less
    /// reinsertion.
    VeryFast,
}

impl BvhPreset {
    pub const ALL: [BvhPreset; 5] = [
        BvhPreset::Fastest,
        BvhPreset::VeryFast,
        BvhPreset::Fast,
        BvhPreset::Medium,
        BvhPreset::Slow,
    ];

    fn params(self) -> BvhBuildParams {
        match self {
            BvhPreset::Fastest => BvhBuildParams::fastest_build(),
            BvhPreset::VeryFast => BvhBuildParams::very_fast_build(),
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
            "very-fast" => Ok(BvhPreset::VeryFast),
            "fast" => Ok(BvhPreset::Fast),
            "medium" => Ok(BvhPreset::Medium),
            "slow" => Ok(BvhPreset::Slow),
            _ => Err(format!(
                "BVH preset must be fastest, very-fast, fast, medium or slow, got {s:?}"
            )),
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

/// A node of the flattened tree, 32 bytes: its box in f32 (local frame, rounded outwards
/// by the build), and either two children at `first` and `first + 1` (`count == 0`;
/// `first` is even, so the two share one 64-byte line) or `count` primitives from
/// `first` in the primitive list. The walk reads both children of a node at once, so a
/// node pair per cache line halves what a step loads from memory, which is where a walk
/// through a million small spheres spends its time (docs/PERFORMANCE.md, issue 14).
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
struct Node {
    lo: [f32; 3],
    first: u32,
    hi: [f32; 3],
    count: u32,
}

impl Node {
    const EMPTY: Node = Node {
        lo: [f32::INFINITY; 3],
        first: 0,
        hi: [f32::NEG_INFINITY; 3],
        count: 0,
    };
}

/// Two sibling nodes on one cache line.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
struct Pair([Node; 2]);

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

/// The slab test in f32 against the nodes' own f32 boxes, widened to stay
/// conservative: each axis's interval is grown by `e_k = 32·ε·(|o|∞ + M)·|1/d_k|`
/// (`ε = 2^−24`, `M` the largest coordinate of the tree's boxes), far above the rounding
/// of the origin, the reciprocal, the difference and the product (together under
/// `8·ε·(|o|∞ + M)·|1/d_k|`). So the interval computed contains the exact one of the
/// box: a box the ray enters at `t` gives an entry of at most `t`.
struct Slab32 {
    o: [f32; 3],
    inv: [f32; 3],
    e: [f32; 3],
}

impl Slab32 {
    /// `o` in the local frame; `m` the largest absolute box coordinate.
    fn new(o: DVec3, dir: DVec3, m: f64) -> Slab32 {
        // The same finite stand-in for 1/0 as `Slab`, small enough for f32: products of
        // it with the frame's coordinates (a few units, the scene being scaled into
        // [1, 2), docs/MODEL.md §9.5) stay finite, and the widening below covers it.
        const BIG: f64 = 1e30;
        let inv = (DVec3::ONE / dir).map(|v| {
            if v.is_finite() && v.abs() < BIG {
                v
            } else {
                BIG.copysign(v)
            }
        });
        let scale = 32.0 * EPS32 * (o.abs().max_element() + m);
        Slab32 {
            o: [o.x as f32, o.y as f32, o.z as f32],
            inv: [inv.x as f32, inv.y as f32, inv.z as f32],
            e: [
                f32_up(scale * inv.x.abs()),
                f32_up(scale * inv.y.abs()),
                f32_up(scale * inv.z.abs()),
            ],
        }
    }

    /// A parameter interval `[t0, t1]` that contains the ray's in the box, clipped to
    /// `[t_min, t_max]`; empty where `t0 > t1`.
    #[inline(always)]
    fn interval(&self, n: &Node, t_min: f32, t_max: f32) -> (f32, f32) {
        let mut t0 = t_min;
        let mut t1 = t_max;
        for k in 0..3 {
            let a = (n.lo[k] - self.o[k]) * self.inv[k];
            let b = (n.hi[k] - self.o[k]) * self.inv[k];
            t0 = gt_max(t0, lt_min(a, b) - self.e[k]);
            t1 = lt_min(t1, gt_max(a, b) + self.e[k]);
        }
        (t0, t1)
    }
}

/// The most primitives [`Bvh::ray_ordered`] hands to its callback at once.
const LEAF_BATCH: usize = 64;

/// The coarse test of [`Bvh::ray_ordered`]: may the ray's line pass within `reach` of a
/// sphere of `geo`? In f32, on the local frame's coordinates: the squared distance of
/// the centre from the line, `|f − (f·d)·d|²` with `f = c − o`, against
/// `(r + reach + s)²·(1 + 10⁻⁵)`, where the slack `s = 64·ε·(|o| + M)` (`ε = 2^−24`, `M`
/// the largest `|c|`) is far above the rounding of `o`, `d`, `c` and of the products
/// (under `12·ε·(|o| + M)`), and the factor above that of the squares. So a sphere the
/// line passes within `reach` of is never rejected; the exact f64 test decides the rest.
struct NearLine {
    o: [f32; 3],
    d: [f32; 3],
    pad: f32,
}

impl NearLine {
    fn new(o: DVec3, dir: DVec3, reach: f64, geo_m: f64) -> NearLine {
        let slack = 64.0 * EPS32 * (o.length() + geo_m);
        NearLine {
            o: [o.x as f32, o.y as f32, o.z as f32],
            d: [dir.x as f32, dir.y as f32, dir.z as f32],
            pad: f32_up((reach + slack) * (1.0 + 1e-6)),
        }
    }

    #[inline(always)]
    fn may_meet(&self, g: &[f32; 4]) -> bool {
        let f = [g[0] - self.o[0], g[1] - self.o[1], g[2] - self.o[2]];
        let b = f[0] * self.d[0] + f[1] * self.d[1] + f[2] * self.d[2];
        let l = [f[0] - b * self.d[0], f[1] - b * self.d[1], f[2] - b * self.d[2]];
        let l2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
        let rr = g[3] + self.pad;
        l2 <= rr * rr * (1.0 + 1e-5)
    }
}

/// The BVH over a scene's spheres.
pub struct Bvh {
    /// Node `i` is `nodes[i / 2].0[i % 2]`; the root is node 0 (node 1 is unused).
    nodes: Vec<Pair>,
    /// How many nodes obvhs built, for reports.
    node_count: usize,
    prims: Vec<u32>,
    /// Per entry of `prims`, its sphere's centre in the local frame (to the nearest f32)
    /// and radius (rounded up): a leaf's spheres side by side, so that the ray's coarse
    /// test reads one short run of memory, not one scattered 64-byte sphere each.
    geo: Vec<[f32; 4]>,
    /// The largest `|centre|` of `geo`, and the largest coordinate of any box.
    geo_m: f64,
    box_m: f64,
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
                node_count: 0,
                prims: Vec::new(),
                geo: Vec::new(),
                geo_m: 0.0,
                box_m: 0.0,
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
        // Flatten depth first: node pairs in the order a walk meets them, each leaf's
        // spheres contiguously in `prims` (and their coarse copies in `geo`).
        let src = &bvh.nodes;
        // One pair for the root (and the unused node 1), one per inner node.
        let mut nodes = Vec::with_capacity(src.len() / 2 + 1);
        nodes.push(Pair([Node::EMPTY; 2]));
        let mut prims = Vec::with_capacity(spheres.len());
        let mut stack: Vec<(usize, usize)> = vec![(0, 0)];
        while let Some((from, to)) = stack.pop() {
            let n = &src[from];
            let (first, count) = if n.prim_count > 0 {
                let start = prims.len();
                let ids = &bvh.primitive_indices[n.first_index as usize..(n.first_index + n.prim_count) as usize];
                for &c in ids {
                    let c = c as usize * cluster;
                    prims.extend_from_slice(&order[c..(c + cluster).min(order.len())]);
                }
                (start as u32, (prims.len() - start) as u32)
            } else {
                let pair = nodes.len();
                nodes.push(Pair([Node::EMPTY; 2]));
                // Left child on top: walked (and laid out) first.
                stack.push((n.first_index as usize + 1, 2 * pair + 1));
                stack.push((n.first_index as usize, 2 * pair));
                ((2 * pair) as u32, 0)
            };
            nodes[to / 2].0[to % 2] = Node {
                lo: n.aabb.min.to_array(),
                first,
                hi: n.aabb.max.to_array(),
                count,
            };
        }
        let root = &nodes[0].0[0];
        let box_m = (0..3)
            .map(|k| (root.lo[k].abs() as f64).max(root.hi[k].abs() as f64))
            .fold(0.0, f64::max);
        let geo: Vec<[f32; 4]> = prims
            .par_iter()
            .map(|&i| {
                let s = &spheres[i as usize];
                let c = s.center - frame;
                [c.x as f32, c.y as f32, c.z as f32, f32_up(s.radius)]
            })
            .collect();
        let geo_m = geo
            .iter()
            .map(|g| DVec3::new(g[0] as f64, g[1] as f64, g[2] as f64).length())
            .fold(0.0, f64::max);
        Bvh {
            nodes,
            node_count: src.len(),
            prims,
            geo,
            geo_m,
            box_m,
            stack_depth: bvh.max_depth + 2,
            frame,
            pad,
            bounds: Some((lo, hi)),
        }
    }

    /// Node `i`.
    #[inline(always)]
    fn node(&self, i: u32) -> &Node {
        &self.nodes[(i / 2) as usize].0[(i % 2) as usize]
    }

    /// Node `i`'s box in f64, padded for the f64 tests.
    #[inline(always)]
    fn box64(&self, n: &Node) -> (DVec3, DVec3) {
        let v = |a: [f32; 3]| DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        (v(n.lo) - self.pad, v(n.hi) + self.pad)
    }

    /// The bounds of all spheres, or `None` for an empty scene.
    pub fn bounds(&self) -> Option<(DVec3, DVec3)> {
        self.bounds
    }

    /// Number of nodes, for memory reports.
    pub fn node_count(&self) -> usize {
        self.node_count
    }

    /// Bytes held by the tree.
    pub fn memory_bytes(&self) -> usize {
        self.nodes.capacity() * std::mem::size_of::<Pair>()
            + self.prims.capacity() * 4
            + self.geo.capacity() * std::mem::size_of::<[f32; 4]>()
    }

    /// Visit every node whose box the predicate accepts (children are tested before
    /// they are pushed); call `leaf` for each primitive of an accepted leaf.
    #[inline]
    fn traverse(&self, mut accept: impl FnMut(DVec3, DVec3) -> bool, mut leaf: impl FnMut(u32)) {
        if self.nodes.is_empty() {
            return;
        }
        let (lo, hi) = self.box64(self.node(0));
        if !accept(lo, hi) {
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
            let n = self.node(stack[len]);
            if n.count > 0 {
                let first = n.first as usize;
                for &p in &self.prims[first..first + n.count as usize] {
                    leaf(p);
                }
                continue;
            }
            for c in [n.first + 1, n.first] {
                let (lo, hi) = self.box64(self.node(c));
                if accept(lo, hi) {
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
    /// exceeds the current `limit`. `leaf` gets the spheres of each leaf reached (in
    /// batches of at most [`LEAF_BATCH`]) that the ray's line may pass within `reach`
    /// of, and returns the new limit, which may only shrink.
    ///
    /// Every sphere whose box the ray enters at some `t ≤ L` (`L` the final limit) and
    /// whose ball grown by `reach` the line meets is passed to `leaf`: a node skipped had
    /// its entry above the limit of its time, which is at least `L`; the boxes contain
    /// their spheres; and both tests here are conservative (f32, widened well beyond
    /// their rounding: [`Slab32`], [`Bvh::near_line`]). Which further spheres are passed
    /// depends on the tree, so a caller must ignore those that start beyond `L` and make
    /// the limit a function of the spheres before it (MODEL.md §8).
    pub fn ray_ordered(&self, origin: DVec3, dir: DVec3, reach: f64, limit: f64, mut leaf: impl FnMut(&[u32]) -> f64) {
        if self.nodes.is_empty() {
            return;
        }
        let o = origin - self.frame;
        let slab = Slab32::new(o, dir, self.box_m);
        let line = NearLine::new(o, dir, reach, self.geo_m);
        let mut limit = limit;
        let mut lim32 = f32_up(limit);
        let (t0, t1) = slab.interval(self.node(0), 0.0, f32::INFINITY);
        if t0 > t1 || t0 > lim32 {
            return;
        }
        // Entries (node, entry t); the same fixed/heap stack as `traverse`.
        let mut small = [(0u32, 0f32); 128];
        let mut big = Vec::new();
        let stack: &mut [(u32, f32)] = if self.stack_depth <= small.len() {
            &mut small
        } else {
            big.resize(self.stack_depth, (0, 0.0));
            &mut big
        };
        let mut batch = [0u32; LEAF_BATCH];
        let mut len = 1;
        stack[0] = (0, t0);
        while len > 0 {
            len -= 1;
            let (id, t_entry) = stack[len];
            if t_entry > lim32 {
                continue;
            }
            let n = self.node(id);
            if n.count > 0 {
                let first = n.first as usize;
                let ids = &self.prims[first..first + n.count as usize];
                let geo = &self.geo[first..first + n.count as usize];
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
            let pair = &self.nodes[(n.first / 2) as usize].0;
            let (a0, a1) = slab.interval(&pair[0], 0.0, lim32);
            let (b0, b1) = slab.interval(&pair[1], 0.0, lim32);
            let (a, b) = (n.first, n.first + 1);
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

    /// Call `leaf` with the spheres of every leaf whose box may meet a ball that
    /// `accept(centre, radius)` accepts: the box's bounding ball (world space, centre
    /// and half-diagonal, padded). Used by bundles of primary rays (render/bundle.rs),
    /// which test each sphere exactly afterwards.
    pub fn ball_candidates(&self, mut accept: impl FnMut(DVec3, f64) -> bool, leaf: impl FnMut(u32)) {
        let frame = self.frame;
        let pad = self.pad;
        self.traverse(
            |lo, hi| {
                let c = (lo + hi) * 0.5 + frame;
                let half = (hi - lo).length() * 0.5 * (1.0 + 1e-12) + pad;
                accept(c, half)
            },
            leaf,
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

    /// The primary walk's f32 box and line tests are conservative: with no limit it
    /// hands on every sphere the ray hits, and every near miss within `reach`, for every
    /// preset and clustering, axis-aligned and grazing rays included.
    #[test]
    fn ordered_walk_hands_on_every_hit_and_near_miss() {
        let s = spheres(500);
        for (preset, cluster) in BvhPreset::ALL.into_iter().flat_map(|p| [(p, 1), (p, 8)]) {
            let bvh = Bvh::build_clustered(&s, preset, cluster);
            let mut rays: Vec<(DVec3, DVec3)> = (0..200)
                .map(|k| {
                    let o = DVec3::new(-1.0, (k % 20) as f64 * 0.5, (k / 20) as f64);
                    (o, DVec3::new(1.0, 0.013 * k as f64 % 0.3, 0.02).normalize())
                })
                .collect();
            // Grazing each of some spheres along an axis, just inside and just outside.
            for sp in s.iter().step_by(25) {
                for f in [0.999_999, 1.000_001] {
                    rays.push((DVec3::new(-5.0, sp.center.y + f * sp.radius, sp.center.z), DVec3::X));
                    rays.push((DVec3::new(sp.center.x, 20.0, sp.center.z - f * sp.radius), DVec3::NEG_Y));
                }
            }
            for (k, &(o, d)) in rays.iter().enumerate() {
                let reach = 1e-7;
                let mut got = Vec::new();
                bvh.ray_ordered(o, d, reach, f64::INFINITY, |ids| {
                    got.extend_from_slice(ids);
                    f64::INFINITY
                });
                for (i, sp) in s.iter().enumerate() {
                    let h = crate::geometry::chord_hit(o, d, sp.center, sp.radius, reach);
                    if h.is_some_and(|h| h.t_out + h.err > 0.0) {
                        assert!(
                            got.contains(&(i as u32)),
                            "preset {preset:?}, cluster {cluster}, ray {k}: sphere {i} not handed on"
                        );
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
