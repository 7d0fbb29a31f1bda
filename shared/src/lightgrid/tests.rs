//! Tests of the light grids: lists hold every crossed sphere, equal the filter over all
//! entries near the octahedral map's edges and poles, and the budget.

use super::*;
use crate::geometry::chord;

/// A deterministic xorshift stream in `[0, 1)`.
pub(crate) fn lcg(seed: u64) -> impl FnMut() -> f64 {
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A deterministic cloud of spheres of mixed sizes.
fn cloud(n: usize) -> Vec<Sphere> {
    let mut x = 0x1234_5678_9abc_def0u64;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|i| Sphere {
            center: DVec3::new(next() * 4.0 - 2.0, next() * 4.0 - 2.0, next() * 4.0 - 2.0),
            radius: if i % 17 == 0 { 0.5 } else { 0.02 + 0.1 * next() },
            sigma: 1.0,
            color: [1.0; 3],
        })
        .collect()
}

fn bounds(s: &[Sphere]) -> (DVec3, DVec3) {
    s.iter().fold(
        (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
        |(a, b), s| (a.min(s.center - s.radius), b.max(s.center + s.radius)),
    )
}

/// Every sphere a secondary ray from a point of `[a, b]` crosses is in the list.
fn check(spheres: &[Sphere], light: LightKind, a: DVec3, b: DVec3) {
    let grid = LightGrid::build(spheres, bounds(spheres), &light);
    let mut ids = Vec::new();
    grid.segment_candidates(a, b, usize::MAX / 8, &mut ids)
        .expect("a short segment fits the grid");
    for n in 0..=64 {
        let x = a + (b - a) * (n as f64 / 64.0);
        let (l, d) = match light {
            LightKind::Directional { to_light } => (to_light, f64::INFINITY),
            LightKind::Point { position } => ((position - x).normalize(), (position - x).length()),
        };
        for (i, s) in spheres.iter().enumerate() {
            if let Some((t0, t1)) = chord(x, l, s.center, s.radius) {
                if t1 > 0.0 && t0 < d {
                    assert!(ids.binary_search(&(i as u32)).is_ok(), "missed sphere {i} from {x}");
                }
            }
        }
    }
}

#[test]
fn directional_lists_hold_every_crossed_sphere() {
    let s = cloud(3000);
    let light = LightKind::Directional {
        to_light: DVec3::new(0.3, 0.8, -0.5).normalize(),
    };
    for k in 0..20 {
        let a = DVec3::new(-1.5 + 0.15 * k as f64, 0.1 * k as f64 - 1.0, 0.3);
        check(&s, light, a, a + DVec3::new(0.05, 0.02, -0.03));
        check(&s, light, a, a);
    }
}

#[test]
fn point_lists_hold_every_crossed_sphere() {
    let s = cloud(3000);
    // Above the cloud, inside it, and so far away that the cloud fills a cap of
    // directions 4e-5 wide (the entries' f32 must still resolve it).
    for p in [
        DVec3::new(0.0, 5.0, 0.0),
        DVec3::new(0.1, 0.2, 0.3),
        DVec3::new(3.0, 1e5, -2.0),
    ] {
        let light = LightKind::Point { position: p };
        for k in 0..20 {
            let a = DVec3::new(-1.5 + 0.15 * k as f64, 0.1 * k as f64 - 1.0, -0.7);
            check(&s, light, a, a + DVec3::new(0.04, -0.02, 0.05));
            check(&s, light, a, a);
        }
    }
    // Small spheres seen by the far light, each within 1e-7 of direction: the
    // lists stay short and complete.
    let tiny: Vec<Sphere> = cloud(20_000)
        .into_iter()
        .map(|s| Sphere { radius: 0.005, ..s })
        .collect();
    let far = LightKind::Point {
        position: DVec3::new(3.0, 1e5, -2.0),
    };
    let grid = LightGrid::build(&tiny, bounds(&tiny), &far);
    let mut ids = Vec::new();
    grid.segment_candidates(DVec3::ZERO, DVec3::new(0.01, 0.0, 0.0), 10, &mut ids)
        .expect("a short list");
    check(&tiny, far, DVec3::ZERO, DVec3::new(0.01, 0.0, 0.0));
}

/// What the filter of [`LightGrid::segment_candidates`] keeps when it reads every
/// entry, not only those of the cells it visits: the list a query must return.
fn filter_everything(grid: &LightGrid, a: DVec3, b: DVec3) -> Vec<u32> {
    let (qa, qb) = (grid.view.q(a).unwrap(), grid.view.q(b).unwrap());
    let View::Point { p, .. } = grid.view else {
        panic!("a point light's grid")
    };
    let slack = (qa - qb).length_squared() * 0.25 * (1.0 + REL_PAD) + 1e-12;
    let high = (a - p).length().max((b - p).length()) + grid.depth_pad;
    let (qa, qb) = (qa - grid.origin, qb - grid.origin);
    let mut out: Vec<u32> = grid
        .entries
        .iter()
        .filter(|e| {
            let q = DVec3::new(e.q[0] as f64, e.q[1] as f64, e.q[2] as f64);
            (e.depth as f64) < high && distance_to_segment(q, qa, qb) <= e.rho as f64 + slack + grid.q_pad
        })
        .map(|e| e.index)
        .chain(grid.always.iter().copied())
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Spheres seen by a point light near the octahedral map's edges, vertices and
/// poles (in the grid's frame), where a cap falls into several octants and the lower
/// half's pieces lie far apart in the square: every query's list is exactly what its
/// filter keeps reading all entries, and holds every sphere its rays cross.
#[test]
fn point_lists_are_complete_at_octant_edges_and_poles() {
    let mut r = lcg(21);
    let p = DVec3::new(0.3, -0.2, 0.1);
    // The frame the grid will choose: the scene's bounds are fixed by two far
    // spheres, so the centre of the bounds, and the frame, are known in advance.
    let anchors = [DVec3::splat(-3.0) + p, DVec3::splat(3.0) + p];
    let frame = Frame::towards((anchors[0] + anchors[1]) * 0.5 - p);
    let mut specials = Vec::new();
    for x in [-1.0, 0.0, 1.0] {
        for y in [-1.0, 0.0, 1.0] {
            for z in [-1.0, 0.0, 1.0] {
                if x != 0.0 || y != 0.0 || z != 0.0 {
                    specials.push(DVec3::new(x, y, z).normalize());
                }
            }
        }
    }
    let near = |r: &mut dyn FnMut() -> f64, k: usize, jitter: f64| -> DVec3 {
        let j = DVec3::new(r() - 0.5, r() - 0.5, r() - 0.5) * jitter;
        frame.unapply((specials[k % specials.len()] + j).normalize())
    };
    let mut spheres: Vec<Sphere> = anchors
        .iter()
        .map(|&c| Sphere {
            center: c,
            radius: 0.01,
            sigma: 1.0,
            color: [1.0; 3],
        })
        .collect();
    for k in 0..4000 {
        let jitter = [1e-7, 1e-4, 1e-2, 0.2][k % 4];
        let dist = 0.2 + 2.5 * r();
        let radius: f64 = [1e-4, 3e-3, 0.03, 0.15][(k / 4) % 4];
        let radius = radius.min(0.9 * dist);
        spheres.push(Sphere {
            center: p + near(&mut r, k, jitter) * dist,
            radius,
            sigma: 1.0,
            color: [1.0; 3],
        });
    }
    let light = LightKind::Point { position: p };
    let grid = LightGrid::build(&spheres, bounds(&spheres), &light);
    assert!(matches!(grid.view, View::Point { .. }));
    let mut ids = Vec::new();
    let mut listed = 0;
    for k in 0..3000 {
        let dist = 0.3 + 2.5 * r();
        let a = p + near(&mut r, k, [1e-8, 1e-5, 1e-3, 0.05][k % 4]) * dist;
        let len = [0.0, 1e-4, 1e-3, 0.05][(k / 4) % 4];
        let b = a + DVec3::new(r() - 0.5, r() - 0.5, r() - 0.5) * len;
        if grid.segment_candidates(a, b, 100_000, &mut ids).is_ok() {
            listed += usize::from(len <= 1e-3);
            assert_eq!(ids, filter_everything(&grid, a, b), "query {k} from {a} to {b}");
            if k % 20 == 0 {
                check(&spheres, light, a, b);
            }
        }
    }
    // Arcs of 0.05 over cells of the smallest caps' size (1e-4) pass the cells a
    // query may visit; the shorter ones, like a primary ray's pieces, have lists.
    assert!(listed >= 2000, "only {listed} of 2250 short queries had a list");
}

/// Tiny spheres (caps far below the finest cells, `extent/2^18`, so the filter's
/// padding is a good part of a cell) and queries just outside them, where the
/// filter still keeps them: the query's region must reach their cells, across
/// octant edges too. Without the angular padding of [`LightGrid::arc_rects`] the
/// queries miss spheres (the first one already, with this seed).
#[test]
fn point_queries_reach_every_sphere_their_filter_keeps() {
    let mut r = lcg(5);
    let p = DVec3::ZERO;
    let mut spheres: Vec<Sphere> = [DVec3::new(-3.0, -3.0, -3.0), DVec3::new(3.0, 3.5, 3.0)]
        .iter()
        .map(|&c| Sphere {
            center: c,
            radius: 0.01,
            sigma: 1.0,
            color: [1.0; 3],
        })
        .collect();
    let frame = Frame::towards(DVec3::new(0.0, 0.25, 0.0));
    for k in 0..2000 {
        // Near the frame's octant edges and vertices, or anywhere.
        let e = [
            DVec3::new(1.0, 0.0, 0.0),
            DVec3::new(1.0, 1.0, 0.0),
            DVec3::new(0.0, -1.0, 1.0),
            DVec3::new(r() - 0.5, r() - 0.5, r() - 0.5),
        ][k % 4];
        let jitter = DVec3::new(r() - 0.5, r() - 0.5, r() - 0.5) * 1e-5;
        let dir = frame.unapply((e.normalize() + jitter).normalize());
        spheres.push(Sphere {
            center: p + dir * (1.0 + r()),
            radius: 1e-9,
            sigma: 1.0,
            color: [1.0; 3],
        });
    }
    let light = LightKind::Point { position: p };
    let grid = LightGrid::build(&spheres, bounds(&spheres), &light);
    let View::Point { frame: grid_frame, .. } = grid.view else {
        panic!("a point light's grid")
    };
    assert!((grid_frame.apply(DVec3::Y) - frame.apply(DVec3::Y)).length() < 1e-12);
    let mut ids = Vec::new();
    let mut tried = 0;
    for (i, s) in spheres.iter().enumerate().skip(2) {
        let e = grid
            .entries
            .iter()
            .find(|e| e.index == i as u32)
            .expect("every sphere has entries");
        let qe = DVec3::new(e.q[0] as f64, e.q[1] as f64, e.q[2] as f64) + grid.origin;
        let (u, v) = qe.normalize().any_orthonormal_pair();
        for m in 0..4 {
            let phi = r() * std::f64::consts::TAU;
            let off = e.rho as f64 + [0.5, 0.8, 0.95, 0.99][m] * grid.q_pad;
            let z = (qe + (u * phi.cos() + v * phi.sin()) * off).normalize();
            let x = p + z * ((s.center - p).length() + 1.0);
            if !filter_everything(&grid, x, x).contains(&(i as u32)) {
                continue;
            }
            tried += 1;
            grid.segment_candidates(x, x, 100_000, &mut ids)
                .expect("a point has a list");
            assert!(ids.contains(&(i as u32)), "sphere {i} missed from {x}");
        }
    }
    assert!(tried > 4000, "only {tried} queries tested");
}

#[test]
fn a_sphere_around_the_light_is_always_a_candidate() {
    let mut s = cloud(200);
    s.push(Sphere {
        center: DVec3::new(0.0, 0.0, 0.0),
        radius: 0.3,
        sigma: 1.0,
        color: [1.0; 3],
    });
    let light = LightKind::Point {
        position: DVec3::new(0.05, 0.0, 0.0),
    };
    let grid = LightGrid::build(&s, bounds(&s), &light);
    let mut ids = Vec::new();
    grid.segment_candidates(DVec3::splat(1.9), DVec3::splat(1.95), 10_000, &mut ids)
        .unwrap();
    assert!(ids.contains(&200));
}

#[test]
fn grids_stay_within_their_budget() {
    let s = cloud(1000);
    let lights = [
        LightKind::Directional { to_light: DVec3::Y },
        LightKind::Point {
            position: DVec3::new(0.0, 5.0, 0.0),
        },
        LightKind::Directional { to_light: DVec3::X },
    ];
    let all = LightGrid::build_within(&s, bounds(&s), &lights, usize::MAX);
    assert!(all.iter().all(|g| g.is_some()));
    // Room for the first directional grid only: the point light's grid would need
    // more than is left, and the lights after it are judged on what is left.
    let need = |light: &LightKind| Plan::new(&s, bounds(&s), light).max_bytes();
    let first = need(&lights[0]);
    let some = LightGrid::build_within(&s, bounds(&s), &lights, first);
    assert!(some[0].is_some() && some[1].is_none());
    let used = some[0].as_ref().unwrap().memory_bytes();
    assert_eq!(some[2].is_some(), need(&lights[2]) <= first - used);
    assert!(LightGrid::build_within(&s, bounds(&s), &lights, 0)
        .iter()
        .all(|g| g.is_none()));
    // A point light's grid, where its bound (9 entries per box) does not fit, is
    // judged on its exact entries.
    let point = [lights[1]];
    let exact = Plan::bytes(LightGrid::build(&s, bounds(&s), &point[0]).entry_count());
    assert!(exact < need(&point[0]));
    assert!(LightGrid::build_within(&s, bounds(&s), &point, exact)[0].is_some());
    assert!(LightGrid::build_within(&s, bounds(&s), &point, exact - 1)[0].is_none());
    // The scene's budget: four times its spheres, within [1 GiB, 6 GiB].
    assert_eq!(grids_budget_bytes(1000), GRIDS_BUDGET_MIN);
    assert_eq!(grids_budget_bytes(10_000_000), 2_560_000_000);
    assert_eq!(grids_budget_bytes(100_000_000), GRIDS_BUDGET_MAX);
}

#[test]
fn long_regions_overflow() {
    let s = cloud(3000);
    let light = LightKind::Directional { to_light: DVec3::Y };
    let grid = LightGrid::build(&s, bounds(&s), &light);
    let mut ids = Vec::new();
    assert_eq!(
        grid.segment_candidates(DVec3::splat(-2.0), DVec3::splat(2.0), 10, &mut ids),
        Err(Overflow)
    );
}

/// Within every cell the entries come in the order a query's depth test keeps them
/// (directional: deepest towards the light first; point: nearest the light first), ties
/// by sphere index, so that a query may stop at the first entry the test refuses.
#[test]
fn a_cells_entries_come_in_the_order_the_depth_test_keeps_them() {
    let s = cloud(3000);
    for light in [
        LightKind::Directional {
            to_light: DVec3::new(0.3, 0.8, -0.5).normalize(),
        },
        LightKind::Point {
            position: DVec3::new(0.1, 0.2, 0.3),
        },
    ] {
        let grid = LightGrid::build(&s, bounds(&s), &light);
        let directional = matches!(light, LightKind::Directional { .. });
        let mut checked = 0;
        for &(s0, len) in grid.cells.values() {
            let cell = &grid.entries[s0 as usize..(s0 + len) as usize];
            for w in cell.windows(2) {
                let (a, b) = (w[0].depth, w[1].depth);
                let in_order = if directional { a > b } else { a < b };
                assert!(
                    in_order || (a == b && w[0].index < w[1].index),
                    "entries {} ({a}) and {} ({b}) out of scan order",
                    w[0].index,
                    w[1].index
                );
                checked += 1;
            }
        }
        assert!(checked > 1000, "only {checked} neighbouring entries compared");
    }
}
