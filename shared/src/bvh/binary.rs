//! obvhs's binary tree over a scene's spheres, or over Morton-ordered clusters of them:
//! the tree [`super::wide::collapse`] makes the wide one of. Built by PLOC (Meister &
//! Bittner 2018, with reinsertion) over f32 boxes in a local frame centred on the scene,
//! rounded outwards so that every box contains its spheres exactly.

use glam::{DVec3, Vec3A};
use obvhs::aabb::Aabb;
use obvhs::bvh2::node::Bvh2Node;
use obvhs::bvh2::Bvh2;
use obvhs::Boundable;
use rayon::prelude::*;

use super::{f32_down, f32_up, BvhPreset};
use crate::geometry::Sphere;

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

/// obvhs's binary tree over a scene's spheres (or clusters of them), before it is
/// collapsed into [`Bvh`]'s wide one.
pub(super) struct Binary {
    pub(super) tree: Bvh2,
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
        let tree: Bvh2 = obvhs::bvh2::builder::build_bvh2(&boxes, params, &mut build_time);
        Binary {
            tree,
            order,
            cluster,
            frame,
            lo,
            hi,
            extent,
        }
    }

    /// The spheres of binary leaf `n`, in order.
    pub(super) fn leaf_spheres(&self, n: &Bvh2Node) -> impl Iterator<Item = u32> + '_ {
        let ids = &self.tree.primitive_indices[n.first_index as usize..(n.first_index + n.prim_count) as usize];
        ids.iter().flat_map(move |&c| {
            let c = c as usize * self.cluster;
            self.order[c..(c + self.cluster).min(self.order.len())].iter().copied()
        })
    }
}
