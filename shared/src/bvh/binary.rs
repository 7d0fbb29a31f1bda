//! obvhs's binary tree over a scene's spheres, or over Morton-ordered clusters of them:
//! the tree [`super::wide::collapse`] makes the wide one of. Built by PLOC (Meister &
//! Bittner 2018, with reinsertion) over f32 boxes in a local frame centred on the scene,
//! rounded outwards so that every box contains its spheres exactly.
//!
//! obvhs's last step, the SAH leaf collapse, merges sibling leaves into their parent
//! where that is cheaper. Its implementation walks two million nodes up from the leaves
//! with atomic counters and then copies the whole tree; for a million spheres that was
//! about as long as PLOC itself (docs/PERFORMANCE-14.md, "Issue 14: loading and the tree
//! build"). Where nothing runs after it (the presets without post-collapse reinsertion)
//! we make the same decisions ourselves, in one post-order pass that only records, per
//! node, how many primitives it holds if it is a leaf of the collapsed tree
//! ([`Binary::leaf_count`]); the wide collapse then stops there. The collapsed tree is
//! obvhs's, node for node and primitive for primitive (bvh/tests.rs compares them).

use glam::{DVec3, Vec3A};
use obvhs::aabb::Aabb;
use obvhs::bvh2::node::Bvh2Node;
use obvhs::bvh2::reinsertion::ReinsertionOptimizer;
use obvhs::bvh2::Bvh2;
use obvhs::ploc::PlocBuilder;
use obvhs::{Boundable, BvhBuildParams};
use rayon::prelude::*;

use super::{f32_down, f32_up, BvhPreset};
use crate::geometry::Sphere;

/// Up to this many spheres the clusters' boxes are made before the Morton sort and carried
/// through it (24 bytes a sphere more while it runs); above, they are made after it, in
/// Morton order (see [`Binary::build_with`]).
const CARRY_BOXES_UP_TO: usize = super::CLUSTER_8_ABOVE;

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

pub(super) struct PrimBox(pub(super) Aabb);

impl Boundable for PrimBox {
    fn aabb(&self) -> Aabb {
        self.0
    }
}

/// obvhs's binary tree over a scene's spheres (or clusters of them), before it is
/// collapsed into [`Bvh`]'s wide one.
pub(super) struct Binary {
    pub(super) tree: Bvh2,
    /// Per node of `tree`, its primitive count if it is a leaf of the collapsed tree, else
    /// 0: the collapsed tree is the part of `tree` above and at these leaves.
    leaves: Vec<u32>,
    /// The spheres in primitive order: primitive `p` is `order[p·cluster ..][..cluster]`.
    pub(super) order: Vec<u32>,
    pub(super) cluster: usize,
    pub(super) frame: DVec3,
    pub(super) lo: DVec3,
    pub(super) hi: DVec3,
    pub(super) extent: f64,
}

impl Binary {
    /// Build over `spheres` (not empty) with `cluster` spheres per tree primitive.
    pub(super) fn build(spheres: &[Sphere], preset: BvhPreset, cluster: usize) -> Binary {
        Binary::build_with(spheres, preset, cluster, true)
    }

    /// [`Binary::build`]; with `fuse` false, obvhs collapses the leaves itself (tests
    /// compare the two).
    pub(super) fn build_with(spheres: &[Sphere], preset: BvhPreset, cluster: usize, fuse: bool) -> Binary {
        // The bounds, on all threads: min and max are exact, so any grouping gives the
        // same bits.
        let empty = || (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        let (lo, hi) = spheres
            .par_iter()
            .fold(empty, |(lo, hi), s| {
                (lo.min(s.center - s.radius), hi.max(s.center + s.radius))
            })
            .reduce(empty, |(a, b), (c, d)| (a.min(c), b.max(d)));
        let frame = (lo + hi) * 0.5;
        let extent = (hi - lo).max_element();
        // Cluster the spheres: sort them along a Morton curve (ties by index) and take
        // runs of `cluster` as the tree's primitives. The tree is then built over
        // N/cluster boxes (clusters of 8 keep obvhs' build memory to about 40 bytes per
        // sphere), and its leaves hold up to [`leaf_params`]'s clusters each. With
        // `cluster = 1` the tree is obvhs' own.
        let cluster = cluster.max(1);
        let carry = spheres.len() <= CARRY_BOXES_UP_TO;
        let (order, boxes) = primitives(spheres, cluster, lo, extent, frame, carry);
        let params = leaf_params(preset, cluster);
        // obvhs's `build_bvh2` is PLOC, reinsertion, the leaf collapse and a second
        // reinsertion (none for the presets with a multiplier of 0).
        let fuse =
            fuse && params.reinsertion_batch_ratio * params.post_collapse_reinsertion_batch_ratio_multiplier <= 0.0;
        let (tree, leaves) = if fuse {
            let mut tree = PlocBuilder::with_capacity(boxes.len()).build(
                params.ploc_search_distance,
                &boxes,
                (0..boxes.len() as u32).collect::<Vec<_>>(),
                params.sort_precision,
                params.search_depth_threshold,
            );
            ReinsertionOptimizer::default().run(&mut tree, params.reinsertion_batch_ratio, None);
            let leaves = collapsed_leaves(&tree, &params);
            (tree, leaves)
        } else {
            let mut build_time = std::time::Duration::ZERO;
            let tree = obvhs::bvh2::builder::build_bvh2(&boxes, params, &mut build_time);
            let leaves = tree.nodes.iter().map(|n| n.prim_count).collect();
            (tree, leaves)
        };
        Binary {
            tree,
            leaves,
            order,
            cluster,
            frame,
            lo,
            hi,
            extent,
        }
    }

    /// Node `i`'s primitive count if it is a leaf of the collapsed tree, else 0.
    pub(super) fn leaf_count(&self, i: usize) -> u32 {
        self.leaves[i]
    }

    /// Append the spheres of collapsed leaf `i` to `out`, in order: its binary leaves'
    /// left to right, as obvhs's collapse lays them out.
    pub(super) fn leaf_spheres(&self, i: usize, out: &mut Vec<u32>) {
        let n = &self.tree.nodes[i];
        if n.prim_count == 0 {
            self.leaf_spheres(n.first_index as usize, out);
            self.leaf_spheres(n.first_index as usize + 1, out);
            return;
        }
        let ids = &self.tree.primitive_indices[n.first_index as usize..(n.first_index + n.prim_count) as usize];
        if self.cluster == 1 {
            out.extend_from_slice(ids);
            return;
        }
        for &c in ids {
            let c = c as usize * self.cluster;
            out.extend_from_slice(&self.order[c..(c + self.cluster).min(self.order.len())]);
        }
    }
}

/// The tree's primitives: the sphere order (Morton order, ties by index, for `cluster >
/// 1`; else index order) and the f32 box of each run of `cluster` spheres in it, in the
/// local frame centred on `frame`, rounded outwards. With `carry` each sphere's box is
/// made in index order and carried through the sort, else made after it (the same boxes).
pub(super) fn primitives(
    spheres: &[Sphere],
    cluster: usize,
    lo: DVec3,
    extent: f64,
    frame: DVec3,
    carry: bool,
) -> (Vec<u32>, Vec<PrimBox>) {
    let local_box = |s: &Sphere| {
        let a = s.center - frame - s.radius;
        let b = s.center - frame + s.radius;
        [
            f32_down(a.x),
            f32_down(a.y),
            f32_down(a.z),
            f32_up(b.x),
            f32_up(b.y),
            f32_up(b.z),
        ]
    };
    // The union of a cluster's boxes, each as [lo; hi].
    fn union(mut boxes: impl Iterator<Item = [f32; 6]>) -> PrimBox {
        let aabb = |b: [f32; 6]| Aabb::new(Vec3A::new(b[0], b[1], b[2]), Vec3A::new(b[3], b[4], b[5]));
        let first = aabb(boxes.next().expect("a cluster holds a sphere"));
        PrimBox(boxes.fold(first, |bx, b| bx.union(&aabb(b))))
    }
    let scale = if extent > 0.0 { 1.0 / extent } else { 0.0 };
    let key = |i: usize, s: &Sphere| (morton((s.center - lo) * scale), i as u32);
    if cluster > 1 && carry {
        // Each sphere's box made in index order, where the spheres are read in
        // sequence, and carried through the sort: read in Morton order instead, the
        // spheres cost a cache miss each (a sixth of the build at a million spheres).
        let mut keyed: Vec<((u64, u32), [f32; 6])> = spheres
            .par_iter()
            .enumerate()
            .map(|(i, s)| (key(i, s), local_box(s)))
            .collect();
        keyed.par_sort_unstable_by_key(|k| k.0);
        let order = keyed.iter().map(|k| k.0 .1).collect();
        let boxes = keyed
            .par_chunks(cluster)
            .map(|c| union(c.iter().map(|k| k.1)))
            .collect();
        (order, boxes)
    } else {
        let order: Vec<u32> = if cluster > 1 {
            let mut keyed: Vec<(u64, u32)> = spheres.par_iter().enumerate().map(|(i, s)| key(i, s)).collect();
            keyed.par_sort_unstable();
            keyed.iter().map(|k| k.1).collect()
        } else {
            (0..spheres.len() as u32).collect()
        };
        let boxes = order
            .par_chunks(cluster)
            .map(|c| union(c.iter().map(|&i| local_box(&spheres[i as usize]))))
            .collect();
        (order, boxes)
    }
}

/// The preset's build parameters for primitives of `cluster` spheres: a leaf holds at
/// most as many spheres as the preset's leaves (8 for the SAH presets), so at most
/// `max_prims_per_leaf / cluster` clusters, and one where that is below one (clusters of
/// 8). The collapse's SAH rule is otherwise the preset's.
pub(super) fn leaf_params(preset: BvhPreset, cluster: usize) -> BvhBuildParams {
    let mut params = preset.params();
    if cluster > 1 {
        params.max_prims_per_leaf = (params.max_prims_per_leaf as usize / cluster).max(1) as u32;
    }
    params
}

/// The leaves obvhs's `leaf_collapser::collapse(tree, max_prims_per_leaf,
/// collapse_traversal_cost)` would make (see [`Binary::leaves`]), by its rule: children
/// before parents, a node whose two children are leaves of `l + r <= max` primitives in
/// all becomes one leaf if `A·(l + r − c) <= A_l·l + A_r·r` (`A` the half areas, `c` the
/// traversal cost; the same f32 expression). Its early exits too: then the leaves are
/// the tree's own. obvhs also zeroes the children of a merged node; a decision reads only
/// a node's own children, so that changes none, and the walks stop at the first leaf
/// from the root: nodes below a leaf keep their counts here, never read.
fn collapsed_leaves(tree: &Bvh2, params: &BvhBuildParams) -> Vec<u32> {
    let nodes = &tree.nodes;
    let max = params.max_prims_per_leaf.clamp(1, 255);
    if max <= 1
        || nodes.len() as u32 <= max * 2 + 1
        || (!tree.primitive_indices.is_empty() && tree.primitive_indices.len() as u32 <= max)
        || nodes.is_empty()
        || nodes[0].is_leaf()
    {
        return nodes.iter().map(|n| n.prim_count).collect();
    }
    let cost = params.collapse_traversal_cost;
    // Children before parents: PLOC lays every inner node's children out after it, so
    // one sweep from the last node to the first sees them first, except where the
    // reinsertion moved a subtree. There a child is still `UNKNOWN` and so stays its
    // parent (and each ancestor); a post-order walk from the root through the `UNKNOWN`
    // nodes finishes them.
    // Per node its count and half area side by side, so that a decision reads its two
    // children in one place (the nodes themselves lie far apart: the sweep's time was
    // cache misses).
    const UNKNOWN: u32 = u32::MAX;
    let mut info: Vec<(u32, f32)> = nodes
        .par_iter()
        .map(|n| (if n.is_leaf() { n.prim_count } else { UNKNOWN }, n.aabb().half_area()))
        .collect();
    for i in (0..nodes.len()).rev() {
        let f = nodes[i].first_index as usize;
        if !nodes[i].is_leaf() && info[f].0 != UNKNOWN && info[f + 1].0 != UNKNOWN {
            info[i].0 = merged(nodes, &info, i, max, cost);
        }
    }
    // (node, children done)
    let mut stack = vec![(0usize, false)];
    while let Some((i, done)) = stack.pop() {
        if info[i].0 != UNKNOWN {
            continue;
        }
        let f = nodes[i].first_index as usize;
        if done {
            info[i].0 = merged(nodes, &info, i, max, cost);
        } else {
            stack.extend([(i, true), (f + 1, false), (f, false)]);
        }
    }
    info.par_iter().map(|x| x.0).collect()
}

/// Inner node `i`'s count given its children's in `info` (count, half area): their sum
/// if it becomes a leaf, else 0.
#[inline]
fn merged(nodes: &[Bvh2Node], info: &[(u32, f32)], i: usize, max: u32, cost: f32) -> u32 {
    let f = nodes[i].first_index as usize;
    let ((l, area_l), (r, area_r)) = (info[f], info[f + 1]);
    let total = l + r;
    if l > 0 && r > 0 && total <= max {
        let collapse_cost = info[i].1 * (total as f32 - cost);
        let base_cost = area_l * l as f32 + area_r * r as f32;
        if collapse_cost <= base_cost || (total == 2 && nodes[f].first_index == nodes[f + 1].first_index) {
            return total;
        }
    }
    0
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// The leaves of [`collapsed_leaves`] by a plain post-order walk over every node, and
    /// whether the sweep there found every node's children first (for the caller's
    /// statistics: the trees of the tests should exercise both ways).
    pub(in crate::bvh) fn post_order_leaves(bin: &Binary, preset: BvhPreset) -> (Vec<u32>, bool) {
        let p = leaf_params(preset, bin.cluster);
        let max = p.max_prims_per_leaf.clamp(1, 255);
        let nodes = &bin.tree.nodes;
        let mut info: Vec<(u32, f32)> = nodes.iter().map(|n| (n.prim_count, n.aabb().half_area())).collect();
        let mut stack = vec![(0usize, false)];
        while let Some((i, done)) = stack.pop() {
            let n = &nodes[i];
            if n.is_leaf() {
                continue;
            }
            let f = n.first_index as usize;
            if done {
                info[i].0 = merged(nodes, &info, i, max, p.collapse_traversal_cost);
            } else {
                stack.extend([(i, true), (f + 1, false), (f, false)]);
            }
        }
        let ordered = nodes
            .iter()
            .enumerate()
            .all(|(i, n)| n.is_leaf() || n.first_index as usize > i);
        (info.into_iter().map(|x| x.0).collect(), ordered)
    }
}
