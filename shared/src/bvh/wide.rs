//! The 4-wide tree that every walk reads, and the primary ray's front-to-back walk over it.
//!
//! obvhs builds a binary tree; [`collapse`] turns it into a tree of up to four children a
//! node by pulling grandchildren up (the child of largest surface area first, so the
//! big boxes are the ones opened), keeping the children in the binary tree's left-to-right
//! order. A node holds its children's f32 boxes side by side per axis (SoA), so one slab
//! test covers all four children in one pass of 4-lane arithmetic (a `glam::Vec4`): a
//! primary ray through the million-sphere cloud pops about 20 stack entries
//! instead of 33, and the closed-form render runs 13 % fewer instructions
//! (docs/PERFORMANCE-14.md, "Issue 14: a wider tree").
//!
//! The boxes are the binary tree's own (no box is grown or merged), and a wide walk tests
//! a subset of the boxes the binary walk tests on the way to each leaf (the binary nodes
//! pulled up are skipped), so every leaf the binary walk reaches it reaches too, whatever
//! the test. The f64 slab test of the ray queries is monotone under the boxes' nesting
//! (rounding is monotone), so there the leaves reached are exactly the binary walk's, in
//! its order (bvh/tests.rs).

use glam::{DVec3, Vec4};
use obvhs::bvh2::node::Bvh2Node;

use super::{f32_up, gt_max, lt_min, EPS32};

/// Children a node.
pub(super) const WIDTH: usize = 4;

/// `count` of an unused child slot (the used ones come first).
pub(super) const EMPTY: u32 = u32::MAX;

/// A node, 128 bytes (two cache lines): per child slot its box in f32 (the tree's local
/// frame, rounded outwards by the build), `lo[axis][slot]` and `hi[axis][slot]`, and
/// either an inner node (`count == 0`, the node `first`) or a leaf (`count` primitives
/// from `first` in the primitive list), or nothing (`count == EMPTY`).
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
pub(super) struct Node4 {
    pub(super) lo: [[f32; WIDTH]; 3],
    pub(super) hi: [[f32; WIDTH]; 3],
    pub(super) first: [u32; WIDTH],
    pub(super) count: [u32; WIDTH],
}

impl Node4 {
    const UNUSED: Node4 = Node4 {
        lo: [[f32::INFINITY; WIDTH]; 3],
        hi: [[f32::NEG_INFINITY; WIDTH]; 3],
        first: [0; WIDTH],
        count: [EMPTY; WIDTH],
    };

    /// Slot `c`'s box.
    #[inline(always)]
    pub(super) fn child_box(&self, c: usize) -> ([f32; 3], [f32; 3]) {
        (
            [self.lo[0][c], self.lo[1][c], self.lo[2][c]],
            [self.hi[0][c], self.hi[1][c], self.hi[2][c]],
        )
    }
}

/// The 4-wide tree of obvhs's binary `src` (root at 0), and its depth in nodes. The
/// binary tree's leaves are the nodes `i` with `leaf(i) > 0` (it stops there: see
/// `binary.rs` on the leaf collapse); `add_leaf(i)` lays out leaf `i`'s primitives and
/// returns where (`first`, `count`).
/// Nodes are numbered depth first, the root 0; a binary tree that is one leaf becomes a
/// root with one child.
pub(super) fn collapse(
    src: &[Bvh2Node],
    leaf: impl Fn(usize) -> u32,
    mut add_leaf: impl FnMut(usize) -> (u32, u32),
) -> (Vec<Node4>, usize) {
    let mut out: Vec<Node4> = Vec::with_capacity(src.len() / 3 + 1);
    let mut depth = 0;
    // A binary inner node to make a wide node of, and where that goes: the parent's
    // wide node and slot (none for the root) and its depth.
    struct Pending {
        b: usize,
        parent: Option<(usize, usize)>,
        d: usize,
    }
    let mut stack = vec![Pending {
        b: 0,
        parent: None,
        d: 1,
    }];
    while let Some(Pending { b, parent, d }) = stack.pop() {
        depth = depth.max(d);
        let id = out.len();
        out.push(Node4::UNUSED);
        if let Some((p, slot)) = parent {
            out[p].first[slot] = id as u32;
        }
        let mut kids = [0usize; WIDTH];
        let mut k = 1;
        kids[0] = b;
        if leaf(b) == 0 {
            let f = src[b].first_index as usize;
            kids[..2].copy_from_slice(&[f, f + 1]);
            k = 2;
            // Open the inner child of largest surface area (the first of equals) in
            // place, its two children taking its slot and the next: the leaves keep
            // the binary tree's order.
            while k < WIDTH {
                let mut best: Option<(usize, f32)> = None;
                for (j, &c) in kids[..k].iter().enumerate() {
                    let n = &src[c];
                    if leaf(c) == 0 && best.is_none_or(|(_, a)| n.aabb.half_area() > a) {
                        best = Some((j, n.aabb.half_area()));
                    }
                }
                let Some((j, _)) = best else { break };
                let f = src[kids[j]].first_index as usize;
                kids.copy_within(j + 1..k, j + 2);
                kids[j] = f;
                kids[j + 1] = f + 1;
                k += 1;
            }
        }
        let mut inner: [Option<Pending>; WIDTH] = Default::default();
        let mut inners = 0;
        for (slot, &c) in kids[..k].iter().enumerate() {
            let n = &src[c];
            let (lo, hi) = (n.aabb.min.to_array(), n.aabb.max.to_array());
            let node = &mut out[id];
            for a in 0..3 {
                node.lo[a][slot] = lo[a];
                node.hi[a][slot] = hi[a];
            }
            if leaf(c) > 0 {
                let (first, count) = add_leaf(c);
                node.first[slot] = first;
                node.count[slot] = count;
            } else {
                node.count[slot] = 0;
                inner[inners] = Some(Pending {
                    b: c,
                    parent: Some((id, slot)),
                    d: d + 1,
                });
                inners += 1;
            }
        }
        // The first inner child on top: walked (and laid out) first.
        stack.extend(inner[..inners].iter_mut().rev().filter_map(Option::take));
    }
    // Reserved for the binary tree's size; the wide one is smaller.
    out.shrink_to_fit();
    (out, depth)
}

/// The slab test in f32 against a node's four child boxes at once, widened to stay
/// conservative: each axis's interval is grown by `e_k = 32·ε·(|o|∞ + M)·|1/d_k|`
/// (`ε = 2^−24`, `M` the largest coordinate of the tree's boxes), far above the rounding
/// of the origin, the reciprocal, the difference and the product (together under
/// `8·ε·(|o|∞ + M)·|1/d_k|`). So the interval computed contains the exact one of each
/// box: a box the ray enters at `t` gives an entry of at most `t`.
pub(super) struct Slab4 {
    o: [f32; 3],
    inv: [f32; 3],
    e: [f32; 3],
    /// Per axis, whether the ray runs towards −∞ (`1/d_k < 0`): its entry plane is then
    /// the box's `hi`, its exit plane the `lo`.
    neg: [bool; 3],
}

impl Slab4 {
    /// `o` in the local frame; `m` the largest absolute box coordinate.
    pub(super) fn new(o: DVec3, dir: DVec3, m: f64) -> Slab4 {
        // A finite stand-in for 1/0 keeps 0 · (1/d) from being NaN when the ray lies in
        // a slab's plane, small enough for f32: products of it with the frame's
        // coordinates (a few units, the scene being scaled into [1, 2), docs/MODEL.md
        // §9.5) stay finite, and the widening below covers it. A ray in a slab's plane
        // counts as inside it; one parallel to it outside gets an empty interval.
        const BIG: f64 = 1e30;
        let inv = (DVec3::ONE / dir).map(|v| {
            if v.is_finite() && v.abs() < BIG {
                v
            } else {
                BIG.copysign(v)
            }
        });
        let scale = 32.0 * EPS32 * (o.abs().max_element() + m);
        Slab4 {
            o: [o.x as f32, o.y as f32, o.z as f32],
            inv: [inv.x as f32, inv.y as f32, inv.z as f32],
            e: [
                f32_up(scale * inv.x.abs()),
                f32_up(scale * inv.y.abs()),
                f32_up(scale * inv.z.abs()),
            ],
            neg: [inv.x < 0.0, inv.y < 0.0, inv.z < 0.0],
        }
    }

    /// Per slot, a parameter interval `[t0, t1]` that contains the ray's in the box,
    /// clipped to `[t_min, t_max]`; empty where `t0 > t1` (or the slot is unused). One
    /// box gives `box_single`'s values exactly, lane by lane.
    ///
    /// The entry plane of each axis is chosen once per ray (`neg`), not per box by a
    /// min and max of the two planes' `t`: rounding is monotone, so with `1/d_k > 0` the
    /// `lo` plane's `t` is never above the `hi` plane's (and the reverse with
    /// `1/d_k < 0`; `1/d_k` is never 0), and the choice gives the same values as the
    /// min and max would. The four lanes are one `Vec4` (SSE on x86-64): its `max` and
    /// `min` are `gt_max` and `lt_min` lane by lane, the same on every target here, as no
    /// operand is NaN (the planes, `o`, `1/d` and `e` are finite or, in unused slots,
    /// infinite with a finite factor).
    #[inline(always)]
    pub(super) fn interval(&self, n: &Node4, t_min: f32, t_max: f32) -> ([f32; WIDTH], [f32; WIDTH]) {
        let mut t0 = Vec4::splat(t_min);
        let mut t1 = Vec4::splat(t_max);
        for k in 0..3 {
            let (near, far) = if self.neg[k] {
                (n.hi[k], n.lo[k])
            } else {
                (n.lo[k], n.hi[k])
            };
            let o = Vec4::splat(self.o[k]);
            let inv = Vec4::splat(self.inv[k]);
            let e = Vec4::splat(self.e[k]);
            t0 = t0.max((Vec4::from_array(near) - o) * inv - e);
            t1 = t1.min((Vec4::from_array(far) - o) * inv + e);
        }
        (t0.to_array(), t1.to_array())
    }

    /// The same for one box.
    #[inline(always)]
    pub(super) fn box_single(&self, lo: &[f32; 3], hi: &[f32; 3], t_min: f32, t_max: f32) -> (f32, f32) {
        let mut t0 = t_min;
        let mut t1 = t_max;
        for k in 0..3 {
            let a = (lo[k] - self.o[k]) * self.inv[k];
            let b = (hi[k] - self.o[k]) * self.inv[k];
            t0 = gt_max(t0, lt_min(a, b) - self.e[k]);
            t1 = lt_min(t1, gt_max(a, b) + self.e[k]);
        }
        (t0, t1)
    }
}

/// The coarse test of [`super::Bvh::ray_ordered`]: may the ray's line pass within `reach`
/// of a sphere of `geo`? In f32, on the local frame's coordinates: the squared distance of
/// the centre from the line, `|f − (f·d)·d|²` with `f = c − o`, against
/// `(r + reach + s)²·(1 + 10⁻⁵)`, where the slack `s = 64·ε·(|o| + M)` (`ε = 2^−24`, `M`
/// the largest `|c|`) is far above the rounding of `o`, `d`, `c` and of the products
/// (under `12·ε·(|o| + M)`), and the factor above that of the squares. So a sphere the
/// line passes within `reach` of is never rejected; the exact f64 test decides the rest.
pub(super) struct NearLine {
    o: [f32; 3],
    d: [f32; 3],
    pad: f32,
}

impl NearLine {
    pub(super) fn new(o: DVec3, dir: DVec3, reach: f64, geo_m: f64) -> NearLine {
        let slack = 64.0 * EPS32 * (o.length() + geo_m);
        NearLine {
            o: [o.x as f32, o.y as f32, o.z as f32],
            d: [dir.x as f32, dir.y as f32, dir.z as f32],
            pad: f32_up((reach + slack) * (1.0 + 1e-6)),
        }
    }

    #[inline(always)]
    pub(super) fn may_meet(&self, g: &[f32; 4]) -> bool {
        let f = [g[0] - self.o[0], g[1] - self.o[1], g[2] - self.o[2]];
        let b = f[0] * self.d[0] + f[1] * self.d[1] + f[2] * self.d[2];
        let l = [f[0] - b * self.d[0], f[1] - b * self.d[1], f[2] - b * self.d[2]];
        let l2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
        let rr = g[3] + self.pad;
        l2 <= rr * rr * (1.0 + 1e-5)
    }

    /// [`NearLine::may_meet`] for four spheres at once, `[x, y, z, r]` each four lanes
    /// wide, in the same operations lane by lane: bit `k` set where sphere `k` may be
    /// met. A lane whose centre is NaN is never set.
    #[inline(always)]
    pub(super) fn may_meet4(&self, g: &[[f32; 4]; 4]) -> u32 {
        let (x, y, z, r) = (Vec4::from(g[0]), Vec4::from(g[1]), Vec4::from(g[2]), Vec4::from(g[3]));
        let f = [x - self.o[0], y - self.o[1], z - self.o[2]];
        let b = f[0] * self.d[0] + f[1] * self.d[1] + f[2] * self.d[2];
        let l = [f[0] - b * self.d[0], f[1] - b * self.d[1], f[2] - b * self.d[2]];
        let l2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
        let rr = r + self.pad;
        l2.cmple(rr * rr * (1.0 + 1e-5)).bitmask()
    }
}

/// An entry of the primary walk's stack: a child (node or leaf, as in [`Node4`]) and
/// the entry `t` its box test gave.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Entry {
    pub(super) first: u32,
    pub(super) count: u32,
    pub(super) t: f32,
}

/// The hit children of a node, `(entry, slot)`, sorted far first (descending entry, by
/// insertion: at most four), to be pushed in this order so that the nearest is popped
/// next. Returns how many.
#[inline(always)]
pub(super) fn hits_far_first(
    n: &Node4,
    t0: &[f32; WIDTH],
    t1: &[f32; WIDTH],
    out: &mut [(f32, usize); WIDTH],
) -> usize {
    let mut k = 0;
    for c in 0..WIDTH {
        if n.count[c] != EMPTY && t0[c] <= t1[c] {
            let mut j = k;
            while j > 0 && out[j - 1].0 < t0[c] {
                out[j] = out[j - 1];
                j -= 1;
            }
            out[j] = (t0[c], c);
            k += 1;
        }
    }
    k
}
