//! Building a light's grid ([`super::LightGrid`]): the plan of its view, cells and
//! memory bound, judged against the budget before anything large is allocated, then the
//! entries binned into their cells.

use super::*;

/// Everything a grid's cells need before they are made: the view, the origins and the
/// finest cell size, and how many entries the grid will hold at most (the budget is
/// judged before anything large is allocated).
pub(super) struct Plan {
    view: View,
    /// The low corner of all balls in the 3-D view (the entries' origin), and of all
    /// boxes in the square of cells.
    origin: DVec3,
    origin2: DVec2,
    h0: f64,
    /// Padding of the depth tests (world units) and of the f32 filter (view units).
    depth_pad: f64,
    q_pad: f64,
    /// The largest `f32_up(ρ_i)`, for the angular padding of a point light's query.
    rho_max: f64,
    /// At most this many entries; where `countable`, a budget that this bound passes
    /// is judged on the exact count instead ([`Plan::fits`]).
    entry_bound: usize,
    countable: bool,
}

impl Plan {
    /// The view of `light` over `spheres` (world bounds `bounds`), its cells' origin and
    /// sizes, and a bound on its entries: 4 per sphere for a directional light, 9 per
    /// box for a point light (a cap near an octant edge has boxes in several octants, so
    /// no small bound per sphere holds; the exact count, where the budget needs it, is
    /// one more pass, [`Plan::fits`]).
    pub(super) fn new(spheres: &[Sphere], bounds: (DVec3, DVec3), light: &LightKind) -> Plan {
        let (lo, hi) = bounds;
        let scale = (hi - lo)
            .abs()
            .max_element()
            .max(lo.abs().max_element())
            .max(hi.abs().max_element());
        let view = match *light {
            LightKind::Directional { to_light } => {
                let l = to_light.normalize();
                let u = l.any_orthonormal_vector();
                let v = l.cross(u);
                View::Directional {
                    l,
                    u,
                    v,
                    c: (lo + hi) * 0.5,
                }
            }
            LightKind::Point { position } => View::Point {
                p: position,
                frame: Frame::towards((lo + hi) * 0.5 - position),
            },
        };
        let point = matches!(view, View::Point { .. });
        // Pass 1: the balls' bounds and the smallest diameter (the 3-D view), and the
        // boxes' bounds and smallest size (the square of cells).
        #[derive(Clone, Copy)]
        struct Acc {
            lo: DVec3,
            hi: DVec3,
            min_d: f64,
            lo2: DVec2,
            hi2: DVec2,
            min_size: f64,
            rho_max: f64,
            rects: usize,
        }
        let empty = Acc {
            lo: DVec3::splat(f64::INFINITY),
            hi: DVec3::splat(f64::NEG_INFINITY),
            min_d: f64::INFINITY,
            lo2: DVec2::splat(f64::INFINITY),
            hi2: DVec2::splat(f64::NEG_INFINITY),
            min_size: f64::INFINITY,
            rho_max: 0.0,
            rects: 0,
        };
        let merge = |a: Acc, b: Acc| Acc {
            lo: a.lo.min(b.lo),
            hi: a.hi.max(b.hi),
            min_d: a.min_d.min(b.min_d),
            lo2: a.lo2.min(b.lo2),
            hi2: a.hi2.max(b.hi2),
            min_size: a.min_size.min(b.min_size),
            rho_max: a.rho_max.max(b.rho_max),
            rects: a.rects + b.rects,
        };
        let acc = spheres
            .par_iter()
            .filter_map(|s| view.ball(s))
            .fold(
                || empty,
                |a, (q, r)| {
                    let mut b = Acc {
                        lo: q - r,
                        hi: q + r,
                        min_d: 2.0 * r,
                        rho_max: f32_up(r) as f64,
                        ..empty
                    };
                    if point {
                        let (size, rects) = view.footprint(q, r, DVec2::ZERO);
                        b.min_size = size;
                        b.rects = rects.as_slice().len();
                        for x in rects.as_slice() {
                            b.lo2 = b.lo2.min(x.lo);
                            b.hi2 = b.hi2.max(x.hi);
                        }
                    }
                    merge(a, b)
                },
            )
            .reduce(|| empty, merge);
        let (blo, bhi) = (acc.lo, acc.hi);
        let depth_pad = REL_PAD * scale.max(f64::MIN_POSITIVE);
        let origin = if blo.x.is_finite() { blo } else { DVec3::ZERO };
        let extent = (bhi - blo).max_element();
        // The cells: the plane's coordinates as before for a directional light (the
        // same cells, bit for bit), the octahedral boxes' for a point light.
        let (origin2, extent2, min_size) = if point {
            let o = if acc.lo2.x.is_finite() { acc.lo2 } else { DVec2::ZERO };
            (o, (acc.hi2 - acc.lo2).max_element(), acc.min_size)
        } else {
            (DVec2::new(origin.x, origin.y), extent, acc.min_d)
        };
        let h0 = if extent2.is_finite() && extent2 > 0.0 {
            min_size.max(extent2 / FINEST_DIVISIONS)
        } else {
            1.0
        };
        // f32 rounding of q (2^-24 relative) and of the distance test, far exceeded.
        // Entries hold q − origin, so their rounding scales with the grid's extent, not
        // with |q| (a far point light sees the scene in a tiny cap of directions).
        let q_pad = 1e-6 * extent.max(0.0) + 1e-15 * (blo.abs().max(bhi.abs())).max_element() + f64::MIN_POSITIVE;
        Plan {
            view,
            origin,
            origin2,
            h0,
            depth_pad,
            q_pad,
            rho_max: acc.rho_max,
            entry_bound: if point {
                // A box no larger than its cells meets at most 3 of them per axis, also
                // with rounding.
                acc.rects.saturating_mul(9)
            } else {
                // A square of side 2ρ ≤ h meets at most 2×2 cells in exact arithmetic
                // (the bound of the 3-D grid's time, kept so the budget decides as it
                // did).
                spheres.len().saturating_mul(4)
            },
            countable: point,
        }
    }

    /// Bytes that building the grid of `entries` entries takes at most: 40 per entry
    /// (16 while sorting, 24 kept).
    pub(super) fn bytes(entries: usize) -> usize {
        entries.saturating_mul(16 + std::mem::size_of::<Entry>())
    }

    /// The most memory building the grid can take: from the bound of [`Plan::new`].
    pub(super) fn max_bytes(&self) -> usize {
        Plan::bytes(self.entry_bound)
    }

    /// Whether the grid's build fits in `left` bytes: its bound does, or else (a point
    /// light near its budget) its exact entry count, one more pass over the spheres.
    pub(super) fn fits(&self, spheres: &[Sphere], left: usize) -> bool {
        if self.max_bytes() <= left {
            return true;
        }
        if !self.countable {
            return false;
        }
        let view = self.view;
        let entries: usize = spheres
            .par_iter()
            .filter_map(|s| view.ball(s))
            .map(|(q, r)| self.cells(q, r).len)
            .sum();
        Plan::bytes(entries) <= left
    }

    /// The level of a box of size `d`: the first whose cells are at least that large.
    #[inline]
    fn level_of(&self, d: f64) -> u64 {
        let mut k = 0u64;
        let mut h = self.h0;
        while h < d && k < 40 {
            h *= 2.0;
            k += 1;
        }
        k
    }

    #[inline]
    fn inv_h(&self, k: u64) -> f64 {
        1.0 / (self.h0 * (1u64 << k) as f64)
    }

    /// The keys of the cells the ball `(q, ρ)` is entered in, sorted and unique.
    #[inline]
    fn cells(&self, q: DVec3, rho: f64) -> Cells {
        let (size, rects) = self.view.footprint(q, rho, self.origin2);
        let k = self.level_of(size);
        let ih = self.inv_h(k);
        let mut out = Cells::default();
        for r in rects.as_slice() {
            let (xs, ys) = (cell_range(r.lo.x, r.hi.x, ih), cell_range(r.lo.y, r.hi.y, ih));
            for ix in xs.0..=xs.1 {
                for iy in ys.0..=ys.1 {
                    out.push(key(k, ix, iy));
                }
            }
        }
        if rects.as_slice().len() > 1 {
            // Boxes of neighbouring octants share the cells along their common edge.
            out.keys[..out.len].sort_unstable();
            let mut n = 0;
            for i in 0..out.len {
                if n == 0 || out.keys[i] != out.keys[n - 1] {
                    out.keys[n] = out.keys[i];
                    n += 1;
                }
            }
            out.len = n;
        }
        out
    }

    /// Make the grid.
    pub(super) fn build(self, spheres: &[Sphere]) -> LightGrid {
        let view = self.view;
        let always: Vec<u32> = (0..spheres.len() as u32)
            .into_par_iter()
            .filter(|&i| view.ball(&spheres[i as usize]).is_none())
            .collect();
        // Pass 2: (cell key, scan key, sphere) for every cell a ball's boxes meet, sorted:
        // within a cell in the order a query's depth test scans them, so that it stops at
        // the first entry the test refuses (`LightGrid::segment_candidates`).
        let mut keyed: Vec<(u64, u32, u32)> = spheres
            .par_iter()
            .enumerate()
            .filter_map(|(i, s)| view.ball(s).map(|b| (i as u32, b, scan_key(&view, depth(&view, s)))))
            .flat_map_iter(|(i, (q, r), k)| self.cells(q, r).into_iter().map(move |c| (c, k, i)))
            .collect();
        keyed.par_sort_unstable();
        let mut levels: Vec<Level> = Vec::new();
        let mut cells = FxHashMap::default();
        let mut start = 0;
        while start < keyed.len() {
            let c = keyed[start].0;
            let mut end = start;
            while end < keyed.len() && keyed[end].0 == c {
                end += 1;
            }
            cells.insert(c, (start as u32, (end - start) as u32));
            let k = c >> (2 * AXIS_BITS);
            if levels.last().is_none_or(|l| l.k != k) {
                levels.push(Level {
                    k,
                    inv_h: self.inv_h(k),
                });
            }
            start = end;
        }
        let origin = self.origin;
        let entries: Vec<Entry> = keyed
            .par_iter()
            .map(|&(_, _, i)| {
                let s = &spheres[i as usize];
                let (q, rho) = view.ball(s).expect("only spheres with a ball have cells");
                let depth = depth(&view, s);
                Entry {
                    q: {
                        let y = q - origin;
                        [y.x as f32, y.y as f32, y.z as f32]
                    },
                    rho: f32_up(rho),
                    depth,
                    index: i,
                }
            })
            .collect();
        drop(keyed);
        LightGrid {
            view,
            origin,
            origin2: self.origin2,
            depth_pad: self.depth_pad,
            levels,
            cells,
            entries,
            q_pad: self.q_pad,
            rho_max: self.rho_max,
            always,
        }
    }
}

/// An entry's depth ([`Entry::depth`]): directional, `(M_i − c)·l + r_i`, how far towards
/// the light the sphere reaches, rounded up; point, `d_i − r_i`, where it begins, rounded
/// down.
fn depth(view: &View, s: &Sphere) -> f32 {
    match *view {
        View::Directional { l, c, .. } => f32_up((s.center - c).dot(l) + s.radius),
        View::Point { p, .. } => f32_down((s.center - p).length() - s.radius),
    }
}

/// The order of a cell's entries: the ones a query's depth test keeps first. A
/// directional query keeps depths above its lowest point (`Depth::Beyond`), so the
/// deepest come first; a point query keeps depths below its farthest (`Depth::Before`),
/// so the nearest come first. The key is `depth`'s total order as an integer (finite
/// depths: every sphere is finite after validation), inverted for the directional view.
fn scan_key(view: &View, depth: f32) -> u32 {
    let bits = depth.to_bits();
    let ascending = if bits >> 31 == 1 { !bits } else { bits | (1 << 31) };
    match view {
        View::Directional { .. } => !ascending,
        View::Point { .. } => ascending,
    }
}
