//! The tree's tests: every walk offers what it must, for every preset and clustering.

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

/// Every preset with every clustering the tests try: none, the scenes' 4 and 8, and 3
/// (a last cluster that is not full).
fn builds() -> impl Iterator<Item = (BvhPreset, usize)> {
    BvhPreset::ALL
        .into_iter()
        .flat_map(|p| [(p, 1), (p, 8), (p, 4), (p, 3)])
}

#[test]
fn ray_candidates_include_every_hit() {
    let s = spheres(500);
    for (preset, cluster) in builds() {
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
    for (preset, cluster) in BvhPreset::ALL.into_iter().flat_map(|p| [(p, 1), (p, 8), (p, 4)]) {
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
    for cluster in [1, 8, 4] {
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

/// A small deterministic generator (splitmix64) for the clouds and rays below.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn dir(&mut self) -> DVec3 {
        loop {
            let v = DVec3::new(self.next(), self.next(), self.next()) * 2.0 - 1.0;
            let l = v.length();
            if l > 0.1 && l <= 1.0 {
                return v / l;
            }
        }
    }
}

fn sphere(center: DVec3, radius: f64) -> Sphere {
    Sphere {
        center,
        radius,
        sigma: 1.0,
        color: [1.0; 3],
    }
}

/// Uniform in a cube far from the origin, and clustered: dense blobs of varied sizes.
fn clouds() -> Vec<(&'static str, Vec<Sphere>)> {
    let mut rng = Rng(7);
    let base = DVec3::new(1000.0, -20.0, 3.0);
    let uniform = (0..1500)
        .map(|_| {
            sphere(
                base + DVec3::new(rng.next(), rng.next(), rng.next()) * 30.0,
                0.2 + 0.3 * rng.next(),
            )
        })
        .collect();
    let mut clustered = Vec::new();
    for _ in 0..12 {
        let c = base + DVec3::new(rng.next(), rng.next(), rng.next()) * 30.0;
        let spread = 0.5 + 3.0 * rng.next();
        for _ in 0..120 {
            let p = c + rng.dir() * spread * rng.next();
            clustered.push(sphere(p, 0.05 + 0.4 * rng.next()));
        }
    }
    vec![
        ("uniform", uniform),
        ("clustered", clustered),
        ("scatter", spheres(500)),
    ]
}

/// Random rays through the cloud, axis-aligned ones, and rays grazing spheres just
/// inside and just outside, along the axes and obliquely.
fn rays(s: &[Sphere]) -> Vec<(DVec3, DVec3)> {
    let mut rng = Rng(11);
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    for sp in s {
        lo = lo.min(sp.center);
        hi = hi.max(sp.center);
    }
    let mid = (lo + hi) * 0.5;
    let size = (hi - lo).max_element();
    let mut out = Vec::new();
    for _ in 0..150 {
        let o = mid + rng.dir() * size * (0.2 + rng.next());
        let target = lo + DVec3::new(rng.next(), rng.next(), rng.next()) * (hi - lo);
        out.push((o, (target - o).normalize()));
    }
    for k in 0..30 {
        let sp = &s[(k * 37) % s.len()];
        for d in [DVec3::X, DVec3::NEG_Y, DVec3::Z] {
            out.push((sp.center - d * size, d));
        }
        let d = rng.dir();
        let side = d.any_orthonormal_vector();
        for f in [0.999_999, 1.000_001] {
            for axis in [DVec3::X, DVec3::Y] {
                let offset = if axis == DVec3::X { DVec3::Y } else { DVec3::Z };
                out.push((sp.center - axis * size + offset * f * sp.radius, axis));
            }
            out.push((sp.center - d * size + side * f * sp.radius, d));
        }
    }
    out
}

/// The binary tree's walk with the same f32 tests and a fixed limit `lim`: the spheres
/// it offers (whose boxes, and their ancestors', the ray enters by `lim`, and whose
/// grown balls the line may meet).
fn binary_offers(bin: &Binary, bvh: &Bvh, s: &[Sphere], o: DVec3, d: DVec3, reach: f64, lim: f64) -> Vec<u32> {
    let lo = o - bin.frame;
    let slab = Slab4::new(lo, d, bvh.box_m);
    let line = NearLine::new(lo, d, reach, bvh.geo_m);
    let lim32 = f32_up(lim);
    let mut out = Vec::new();
    let mut stack = vec![0usize];
    while let Some(i) = stack.pop() {
        let n = &bin.tree.nodes[i];
        let (t0, t1) = slab.box_single(&n.aabb.min.to_array(), &n.aabb.max.to_array(), 0.0, f32::INFINITY);
        if t0 > t1 || t0 > lim32 {
            continue;
        }
        if bin.leaf_count(i) > 0 {
            let mut ids = Vec::new();
            bin.leaf_spheres(i, &mut ids);
            for p in ids {
                let sp = &s[p as usize];
                let c = sp.center - bin.frame;
                if line.may_meet(&[c.x as f32, c.y as f32, c.z as f32, f32_up(sp.radius)]) {
                    out.push(p);
                }
            }
        } else {
            stack.push(n.first_index as usize);
            stack.push(n.first_index as usize + 1);
        }
    }
    out
}

/// The binary tree's f64 ray query, left child first: the candidates in order.
fn binary_candidates(bin: &Binary, bvh: &Bvh, o: DVec3, d: DVec3, t_max: f64) -> Vec<u32> {
    let slab = Slab::new(o - bin.frame, d);
    let mut out = Vec::new();
    let mut stack = vec![0usize];
    while let Some(i) = stack.pop() {
        let n = &bin.tree.nodes[i];
        let (lo, hi) = bvh.box64((n.aabb.min.to_array(), n.aabb.max.to_array()));
        let (t0, t1) = slab.interval(lo, hi, 0.0, t_max);
        if t0 > t1 {
            continue;
        }
        if bin.leaf_count(i) > 0 {
            bin.leaf_spheres(i, &mut out);
        } else {
            stack.push(n.first_index as usize + 1);
            stack.push(n.first_index as usize);
        }
    }
    out
}

/// The wide walk offers every sphere the binary walk offers, for every preset and
/// clustering, on uniform and clustered clouds, grazing rays included: with fixed limits,
/// and with a limit that shrinks as spheres arrive (the first entry of a hit, as an
/// opaque particle stops a primary ray), against the binary walk at the final limit.
/// The f64 ray query gives the binary tree's candidates in the binary tree's order.
#[test]
fn wide_walk_offers_every_sphere_the_binary_walk_offers() {
    for (name, s) in clouds() {
        let rays = rays(&s);
        for (preset, cluster) in builds() {
            let bin = Binary::build(&s, preset, cluster);
            let bvh = Bvh::from_binary(&bin, &s);
            assert!(
                bvh.wide_node_count() * 2 < bvh.node_count().max(3),
                "{name}: the tree did not get wider"
            );
            for (k, &(o, d)) in rays.iter().enumerate() {
                let reach = 1e-7;
                let what = format!("{name}, preset {preset:?}, cluster {cluster}, ray {k}");
                for lim in [f64::INFINITY, 5.0, 20.0, 40.0] {
                    let mut got = Vec::new();
                    bvh.ray_ordered(o, d, reach, lim, |ids| {
                        got.extend_from_slice(ids);
                        lim
                    });
                    for p in binary_offers(&bin, &bvh, &s, o, d, reach, lim) {
                        assert!(got.contains(&p), "{what}, limit {lim}: sphere {p} not offered");
                    }
                }
                let mut got = Vec::new();
                let mut limit = f64::INFINITY;
                bvh.ray_ordered(o, d, reach, limit, |ids| {
                    got.extend_from_slice(ids);
                    for &i in ids {
                        let sp = &s[i as usize];
                        if let Some(h) = crate::geometry::chord_hit(o, d, sp.center, sp.radius, reach) {
                            if h.t_out > 0.0 {
                                limit = limit.min(h.t_in.max(0.0));
                            }
                        }
                    }
                    limit
                });
                for p in binary_offers(&bin, &bvh, &s, o, d, reach, limit) {
                    assert!(
                        got.contains(&p),
                        "{what}, shrinking limit {limit}: sphere {p} not offered"
                    );
                }
                let mut cand = Vec::new();
                bvh.ray_candidates(o, d, 25.0, |p| cand.push(p));
                assert_eq!(cand, binary_candidates(&bin, &bvh, o, d, 25.0), "{what}: candidates");
            }
        }
    }
}

/// The 4-lane slab test, which picks each axis's entry plane once per ray, gives every
/// used slot exactly the interval of the one-box test, which takes the min and max of
/// the two planes' `t`: the same bits, so the wide walk culls what that test would.
#[test]
fn four_lane_slab_test_equals_the_one_box_test() {
    for (name, s) in clouds() {
        let bvh = Bvh::build_clustered(&s, BvhPreset::Fast, 1);
        for (k, &(o, d)) in rays(&s).iter().enumerate() {
            let slab = Slab4::new(o - bvh.frame, d, bvh.box_m);
            for (i, n) in bvh.nodes.iter().enumerate() {
                for (t_min, t_max) in [(0.0, f32::INFINITY), (0.0, 7.5)] {
                    let (t0, t1) = slab.interval(n, t_min, t_max);
                    for c in (0..wide::WIDTH).filter(|&c| n.count[c] != wide::EMPTY) {
                        let (lo, hi) = n.child_box(c);
                        let (s0, s1) = slab.box_single(&lo, &hi, t_min, t_max);
                        assert_eq!(
                            (t0[c].to_bits(), t1[c].to_bits()),
                            (s0.to_bits(), s1.to_bits()),
                            "{name}, ray {k}, node {i}, slot {c}"
                        );
                    }
                }
            }
        }
    }
}

/// The four-lane line test gives, lane by lane, the one-sphere test's answer (both ways,
/// over every sphere of every cloud and ray), and never passes a NaN lane.
#[test]
fn four_lane_line_test_equals_the_one_sphere_test() {
    for (name, s) in clouds() {
        let bvh = Bvh::build_clustered(&s, BvhPreset::Fast, 1);
        let mut met = 0;
        for (k, &(o, d)) in rays(&s).iter().enumerate() {
            for reach in [0.0, 1e-3] {
                let line = bvh.line_filter(o, d, reach);
                for (n, group) in bvh.geo.chunks(4).enumerate() {
                    let mut g4 = [[f32::NAN; 4]; 4];
                    for (lane, g) in group.iter().enumerate() {
                        for axis in 0..4 {
                            g4[axis][lane] = g[axis];
                        }
                    }
                    let mask = line.may_meet4(&g4);
                    for lane in 0..4 {
                        let one = group.get(lane).is_some_and(|g| line.0.may_meet(g));
                        assert_eq!(mask >> lane & 1 == 1, one, "{name}, ray {k}, group {n}, lane {lane}");
                        met += one as usize;
                    }
                }
            }
        }
        assert!(met > 0, "{name}: no sphere near any ray");
    }
}

/// Our leaf collapse (binary.rs) makes obvhs's tree: the same wide nodes, bit for bit, the
/// same primitive order and the same node count, for every preset and clustering.
#[test]
fn fused_leaf_collapse_makes_obvhs_tree() {
    let mut all = clouds();
    all.push(("scatter of 20000", spheres(20_000)));
    let (mut swept, mut tried) = (0, 0);
    for (name, s) in all {
        for (preset, cluster) in builds() {
            let what = format!("{name}, preset {preset:?}, cluster {cluster}");
            let bin = Binary::build_with(&s, preset, cluster, true);
            let p = binary::leaf_params(preset, cluster);
            // (Clusters of 8 are built with one per leaf: nothing to collapse.)
            if p.max_prims_per_leaf > 1
                && p.reinsertion_batch_ratio * p.post_collapse_reinsertion_batch_ratio_multiplier <= 0.0
            {
                // The collapse is ours: the same leaves as a plain post-order walk.
                let (want, ordered) = binary::tests::post_order_leaves(&bin, preset);
                assert_eq!(
                    (0..want.len()).map(|i| bin.leaf_count(i)).collect::<Vec<_>>(),
                    want,
                    "{what}"
                );
                tried += 1;
                swept += ordered as usize;
            }
            let ours = Bvh::from_binary(&bin, &s);
            let theirs = Bvh::from_binary(&Binary::build_with(&s, preset, cluster, false), &s);
            assert_eq!(ours.prims, theirs.prims, "{what}: primitive order");
            assert_eq!(ours.node_count, theirs.node_count, "{what}: binary nodes");
            assert_eq!(ours.stack_depth, theirs.stack_depth, "{what}: depth");
            assert_eq!(ours.nodes.len(), theirs.nodes.len(), "{what}: wide nodes");
            let bits = |n: &Node4| {
                let b = |a: &[[f32; wide::WIDTH]; 3]| a.map(|r| r.map(f32::to_bits));
                (b(&n.lo), b(&n.hi), n.first, n.count)
            };
            for (k, (a, b)) in ours.nodes.iter().zip(&theirs.nodes).enumerate() {
                assert_eq!(bits(a), bits(b), "{what}: wide node {k}");
            }
        }
    }
    // Some trees keep PLOC's order (children after parents), some do not (reinsertion).
    assert!(swept > 0 && swept < tried, "{swept} of {tried} trees in PLOC's order");
}

/// The clusters' boxes carried through the Morton sort (scenes up to
/// `CLUSTER_8_ABOVE` spheres) are the boxes made after it: the same order, the same bits.
#[test]
fn boxes_carried_through_the_sort_are_the_boxes_made_after_it() {
    let mut all = clouds();
    all.push(("scatter of 20000", spheres(20_000)));
    for (name, s) in all {
        let (lo, hi) = s.iter().fold(
            (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
            |(lo, hi), s| (lo.min(s.center - s.radius), hi.max(s.center + s.radius)),
        );
        let (frame, extent) = ((lo + hi) * 0.5, (hi - lo).max_element());
        for cluster in [1, 3, 4, 8] {
            let (o1, b1) = binary::primitives(&s, cluster, lo, extent, frame, true);
            let (o2, b2) = binary::primitives(&s, cluster, lo, extent, frame, false);
            assert_eq!(o1, o2, "{name}, cluster {cluster}: order");
            let bits = |b: &[binary::PrimBox]| -> Vec<[u32; 6]> {
                b.iter()
                    .map(|p| {
                        let (a, z) = (p.0.min, p.0.max);
                        [a.x, a.y, a.z, z.x, z.y, z.z].map(f32::to_bits)
                    })
                    .collect()
            };
            assert_eq!(bits(&b1), bits(&b2), "{name}, cluster {cluster}: boxes");
            assert_eq!(b1.len(), s.len().div_ceil(cluster), "{name}, cluster {cluster}");
        }
    }
}
