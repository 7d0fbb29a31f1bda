//! Light-space grids: the spheres that secondary rays towards one light may cross.
//!
//! A secondary ray of MODEL.md §3 from `x` towards light `j` is fixed by one point `q(x)`
//! of the light's *view*:
//!
//! - directional light (unit `l` towards it): `q(x)` is `x` projected onto the plane
//!   perpendicular to `l`. Sphere `i` (centre `M_i`, radius `r_i`) can be crossed only if
//!   `|q(x) − q(M_i)| < r_i`, and only if it reaches past `x` towards the light:
//!   `(M_i − x)·l + r_i > 0`.
//! - point light at `P`: `q(x) = (x − P)/|x − P|`, a point of the unit sphere. The light
//!   sees sphere `i` within the cone of half-angle `α_i = asin(r_i/d_i)` around
//!   `q_i = (M_i − P)/d_i`, `d_i = |M_i − P|`: it can be crossed only if
//!   `|q(x) − q_i| < ρ_i = 2 sin(α_i/2)` (the cone's chordal radius), and only if it
//!   begins before `x`: `d_i − r_i < |x − P|`. A sphere that contains the light is met
//!   by every secondary ray and is kept in a list of its own.
//!
//! Each ball `(q_i, ρ_i)` goes to the level of cells whose size is at least its diameter
//! (levels double in size), so it meets at most two cells per axis, and a point of the
//! view meets one cell per level. A primary-ray segment maps to a short segment (or arc)
//! of the view, so the candidates of all its secondary rays come from a few cells,
//! however many spheres lie between it and the light; walking the tree along every
//! secondary ray was the renderer's hot spot (docs/PERFORMANCE.md).
//!
//! Like the tree, a grid only filters, and only conservatively (every test is padded well
//! beyond its rounding): the exact chord test decides what a ray crosses and chords are
//! sorted by `(t, index)` (MODEL.md §8). Which spheres a list holds decides only which
//! tangencies become break points of the quadrature, and a complete list has them all;
//! whether a list is complete (or a grid built at all) depends on the scene alone, never
//! on threads, tiles or machine.

use glam::DVec3;
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use crate::bvh::{distance_to_segment, f32_down, f32_up};
use crate::geometry::Sphere;
use crate::model::LightKind;

/// Bits of each cell index in a key; the level sits above three of them.
const AXIS_BITS: u32 = 19;
/// The finest cells are at least the view's extent over this, so indices fit in
/// [`AXIS_BITS`] with room for rounding.
const FINEST_DIVISIONS: f64 = (1u64 << 18) as f64;
/// A region query looks at no more cells than this; a longer region is the tree's job.
const MAX_QUERY_CELLS: usize = 256;
/// Memory the grids of one scene may take: four times its spheres' own 64 bytes each,
/// but at least 1 GiB and at most 6 GiB. A grid is built, light by light in order, only
/// if the most it can need (its build's sort and its entries, see
/// [`LightGrid::max_bytes`]) fits what the grids before it left; the other lights keep
/// walking the tree. The decision depends on the scene alone. A scene of many lights
/// thus gets grids for the first of them (about 14 directional lights at 1M spheres),
/// and with one light the budget admits about 37 million spheres for a directional
/// light and 18 million for a point light.
pub fn grids_budget_bytes(spheres: usize) -> usize {
    spheres.saturating_mul(4 * 64).clamp(GRIDS_BUDGET_MIN, GRIDS_BUDGET_MAX)
}

/// The bounds of [`grids_budget_bytes`].
pub const GRIDS_BUDGET_MIN: usize = 1 << 30;
pub const GRIDS_BUDGET_MAX: usize = 6 << 30;
/// Relative and absolute padding of the filters, far above their rounding (≈ 1e-15).
const REL_PAD: f64 = 1e-9;

/// How one light sees the scene.
#[derive(Clone, Copy, Debug)]
enum View {
    /// Coordinates `((x − c)·u, (x − c)·v, 0)` with `u`, `v`, `l` orthonormal; depth
    /// `(x − c)·l` grows towards the light.
    Directional { l: DVec3, u: DVec3, v: DVec3, c: DVec3 },
    /// Unit directions from the light; depth `|x − P|`.
    Point { p: DVec3 },
}

impl View {
    /// `q(x)`, or `None` where `x` is the point light itself.
    #[inline]
    fn q(&self, x: DVec3) -> Option<DVec3> {
        match *self {
            View::Directional { u, v, c, .. } => {
                let y = x - c;
                Some(DVec3::new(y.dot(u), y.dot(v), 0.0))
            }
            View::Point { p } => {
                let y = x - p;
                let len = y.length();
                (len > 0.0).then(|| y / len)
            }
        }
    }

    /// The ball `(q_i, ρ_i)` in which sphere `s` can be seen, padded; `None` for a
    /// sphere that contains the point light (every secondary ray meets it).
    #[inline]
    fn ball(&self, s: &Sphere) -> Option<(DVec3, f64)> {
        match *self {
            View::Directional { u, v, c, .. } => {
                let y = s.center - c;
                Some((DVec3::new(y.dot(u), y.dot(v), 0.0), s.radius * (1.0 + REL_PAD)))
            }
            View::Point { p } => {
                let y = s.center - p;
                let d = y.length();
                if !(d > s.radius * (1.0 + REL_PAD)) {
                    return None;
                }
                // ρ = 2 sin(α/2) = √(2(1 − cos α)) with sin α = r/d, written without the
                // cancellation of 1 − √(1 − sin²α) for small spheres far away.
                let sa = s.radius / d;
                let rho = sa * (2.0 / (1.0 + ((1.0 - sa) * (1.0 + sa)).sqrt())).sqrt();
                Some((y / d, rho * (1.0 + REL_PAD) + 1e-12))
            }
        }
    }
}

/// A sphere in a cell, as the light sees it, in f32 rounded outwards: the filter reads
/// these alone, not the spheres (64 bytes each, scattered in memory).
#[derive(Clone, Copy, Debug)]
struct Entry {
    /// `q_i − origin` (the third coordinate is 0 for a directional light).
    q: [f32; 3],
    /// `ρ_i`, rounded up.
    rho: f32,
    /// Directional: `(M_i − c)·l + r_i`, how far towards the light the sphere reaches,
    /// rounded up. Point: `d_i − r_i`, where it begins, rounded down.
    depth: f32,
    index: u32,
}

/// One level of cells, `h` on a side.
#[derive(Clone, Copy, Debug)]
struct Level {
    k: u64,
    inv_h: f64,
}

/// The grid of one light. See the module documentation.
pub struct LightGrid {
    view: View,
    /// Grid origin in view coordinates (the low corner of all balls) and the padding of
    /// the depth tests, in world units.
    origin: DVec3,
    depth_pad: f64,
    /// Non-empty levels, finest first.
    levels: Vec<Level>,
    /// Cell key → range of `entries`.
    cells: FxHashMap<u64, (u32, u32)>,
    entries: Vec<Entry>,
    /// Padding of the f32 filter in view units: above the rounding of `Entry`.
    q_pad: f64,
    /// Spheres that contain the point light.
    always: Vec<u32>,
}

/// Why a region query gave no list: the caller falls back to the tree.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Overflow;

impl LightGrid {
    /// The grids of `lights` over `spheres` (world bounds `bounds`), within
    /// [`grids_budget_bytes`]: `None` for a light whose grid did not fit.
    pub fn build_all(spheres: &[Sphere], bounds: (DVec3, DVec3), lights: &[LightKind]) -> Vec<Option<LightGrid>> {
        LightGrid::build_within(spheres, bounds, lights, grids_budget_bytes(spheres.len()))
    }

    fn build_within(
        spheres: &[Sphere],
        bounds: (DVec3, DVec3),
        lights: &[LightKind],
        budget: usize,
    ) -> Vec<Option<LightGrid>> {
        let mut left = budget;
        lights
            .iter()
            .map(|light| {
                if LightGrid::max_bytes(spheres.len(), light) > left {
                    return None;
                }
                let grid = LightGrid::build(spheres, bounds, light);
                left = left.saturating_sub(grid.memory_bytes());
                Some(grid)
            })
            .collect()
    }

    /// The most memory building the grid of `light` over `n` spheres can take: 40 bytes
    /// per entry (16 while sorting, 24 kept), and 4 entries per sphere for a directional
    /// light (2×2 cells) or 8 for a point light (2×2×2), the most in exact arithmetic.
    pub fn max_bytes(n: usize, light: &LightKind) -> usize {
        let per_sphere = match light {
            LightKind::Directional { .. } => 4,
            LightKind::Point { .. } => 8,
        };
        n.saturating_mul(per_sphere)
            .saturating_mul(16 + std::mem::size_of::<Entry>())
    }

    /// Build the grid of `light` over `spheres` (world bounds `bounds`).
    pub fn build(spheres: &[Sphere], bounds: (DVec3, DVec3), light: &LightKind) -> LightGrid {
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
            LightKind::Point { position } => View::Point { p: position },
        };
        // A point light's view is the unit sphere, in 3-D cells; a directional light's a
        // plane, in 2-D ones.
        let point = matches!(view, View::Point { .. });
        // Pass 1: the balls' bounds and the smallest diameter.
        let (blo, bhi, min_d) = spheres
            .par_iter()
            .filter_map(|s| view.ball(s))
            .fold(
                || {
                    (
                        DVec3::splat(f64::INFINITY),
                        DVec3::splat(f64::NEG_INFINITY),
                        f64::INFINITY,
                    )
                },
                |(a, b, m), (q, r)| (a.min(q - r), b.max(q + r), m.min(2.0 * r)),
            )
            .reduce(
                || {
                    (
                        DVec3::splat(f64::INFINITY),
                        DVec3::splat(f64::NEG_INFINITY),
                        f64::INFINITY,
                    )
                },
                |x, y| (x.0.min(y.0), x.1.max(y.1), x.2.min(y.2)),
            );
        let always: Vec<u32> = (0..spheres.len() as u32)
            .into_par_iter()
            .filter(|&i| view.ball(&spheres[i as usize]).is_none())
            .collect();
        let depth_pad = REL_PAD * scale.max(f64::MIN_POSITIVE);
        let origin = if blo.x.is_finite() { blo } else { DVec3::ZERO };
        let extent = (bhi - blo).max_element();
        let h0 = if extent.is_finite() && extent > 0.0 {
            min_d.max(extent / FINEST_DIVISIONS)
        } else {
            1.0
        };
        let level_of = |d: f64| -> u64 {
            let mut k = 0u64;
            let mut h = h0;
            while h < d && k < 40 {
                h *= 2.0;
                k += 1;
            }
            k
        };
        let inv_h = |k: u64| 1.0 / (h0 * (1u64 << k) as f64);
        // Pass 2: (cell key, sphere) for every cell a ball meets, sorted.
        let mut keyed: Vec<(u64, u32)> = spheres
            .par_iter()
            .enumerate()
            .filter_map(|(i, s)| view.ball(s).map(|b| (i as u32, b)))
            .flat_map_iter(|(i, (q, r))| {
                let k = level_of(2.0 * r);
                let ih = inv_h(k);
                let mut out = Cells::default();
                let range = |x: f64| cell_range(x - r, x + r, ih);
                let (xs, ys) = (range(q.x - origin.x), range(q.y - origin.y));
                let zs = if point { range(q.z - origin.z) } else { (0, 0) };
                for ix in xs.0..=xs.1 {
                    for iy in ys.0..=ys.1 {
                        for iz in zs.0..=zs.1 {
                            if point && !meets_unit_sphere([ix, iy, iz], origin, ih) {
                                continue;
                            }
                            out.push(key(k, ix, iy, iz));
                        }
                    }
                }
                out.into_iter().map(move |c| (c, i))
            })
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
            let k = c >> (3 * AXIS_BITS);
            if levels.last().is_none_or(|l| l.k != k) {
                levels.push(Level { k, inv_h: inv_h(k) });
            }
            start = end;
        }
        let entries: Vec<Entry> = keyed
            .par_iter()
            .map(|&(_, i)| {
                let s = &spheres[i as usize];
                let (q, rho) = view.ball(s).expect("only spheres with a ball have cells");
                let depth = match view {
                    View::Directional { l, c, .. } => f32_up((s.center - c).dot(l) + s.radius),
                    View::Point { p } => f32_down((s.center - p).length() - s.radius),
                };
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
        // f32 rounding of q (2^-24 relative) and of the distance test, far exceeded.
        // Entries hold q − origin, so their rounding scales with the grid's extent, not
        // with |q| (a far point light sees the scene in a tiny cap of directions).
        let q_pad = 1e-6 * extent.max(0.0) + 1e-15 * (blo.abs().max(bhi.abs())).max_element() + f64::MIN_POSITIVE;
        LightGrid {
            view,
            origin,
            depth_pad,
            levels,
            cells,
            entries,
            q_pad,
            always,
        }
    }

    /// Bytes held by the grid.
    pub fn memory_bytes(&self) -> usize {
        self.entries.capacity() * std::mem::size_of::<Entry>() + self.cells.capacity() * 24 + self.always.capacity() * 4
    }

    /// Fill `out` (sorted, unique) with every sphere that a secondary ray towards the
    /// light from some point of the segment `[a, b]` may cross, a superset; `Overflow` if
    /// the region is too large for the grid or the list would pass `limit`.
    pub fn segment_candidates(&self, a: DVec3, b: DVec3, limit: usize, out: &mut Vec<u32>) -> Result<(), Overflow> {
        out.clear();
        let (Some(qa), Some(qb)) = (self.view.q(a), self.view.q(b)) else {
            return Err(Overflow);
        };
        // The region of the view the segment maps to, a slack for the filter, and the
        // depth test.
        let (slack, depth) = match self.view {
            View::Directional { l, c, .. } => {
                // A segment maps to a segment; depths along l are linear, the lowest at
                // an end.
                let low = (a - c).dot(l).min((b - c).dot(l)) - self.depth_pad;
                (0.0, Depth::Beyond { low })
            }
            View::Point { p } => {
                // A segment not through P maps to the minor arc between qa and qb, which
                // lies within the sagitta 1 − √(1 − c²/4) ≤ c²/4 of the chord.
                if distance_to_segment(p, a, b) <= REL_PAD * (b - a).length() {
                    return Err(Overflow);
                }
                let c2 = (qa - qb).length_squared();
                let high = (a - p).length().max((b - p).length()) + self.depth_pad;
                (c2 * 0.25 * (1.0 + REL_PAD) + 1e-12, Depth::Before { high })
            }
        };
        let (qa, qb) = (qa - self.origin, qb - self.origin);
        let lo = qa.min(qb) - slack;
        let hi = qa.max(qb) + slack;
        let is3 = matches!(self.view, View::Point { .. });
        let mut visited = 0usize;
        for lv in &self.levels {
            let (xs, ys) = (cell_range(lo.x, hi.x, lv.inv_h), cell_range(lo.y, hi.y, lv.inv_h));
            let zs = if is3 { cell_range(lo.z, hi.z, lv.inv_h) } else { (0, 0) };
            visited += ((xs.1 - xs.0 + 1) * (ys.1 - ys.0 + 1) * (zs.1 - zs.0 + 1)) as usize;
            if visited > MAX_QUERY_CELLS {
                return Err(Overflow);
            }
            for ix in xs.0..=xs.1 {
                for iy in ys.0..=ys.1 {
                    for iz in zs.0..=zs.1 {
                        let Some(&(s0, n)) = self.cells.get(&key(lv.k, ix, iy, iz)) else {
                            continue;
                        };
                        for e in &self.entries[s0 as usize..(s0 + n) as usize] {
                            let q = DVec3::new(e.q[0] as f64, e.q[1] as f64, e.q[2] as f64);
                            if depth.keeps(e.depth as f64)
                                && distance_to_segment(q, qa, qb) <= e.rho as f64 + slack + self.q_pad
                            {
                                if out.len() >= 4 * limit {
                                    return Err(Overflow);
                                }
                                out.push(e.index);
                            }
                        }
                    }
                }
            }
        }
        out.extend_from_slice(&self.always);
        out.sort_unstable();
        out.dedup();
        if out.len() > limit {
            return Err(Overflow);
        }
        Ok(())
    }
}

/// The depth half of a region filter, on [`Entry::depth`].
enum Depth {
    /// Directional: the sphere reaches past depth `low` towards the light.
    Beyond { low: f64 },
    /// Point: the sphere begins before distance `high` from the light.
    Before { high: f64 },
}

impl Depth {
    #[inline]
    fn keeps(&self, depth: f64) -> bool {
        match *self {
            Depth::Beyond { low } => depth > low,
            Depth::Before { high } => depth < high,
        }
    }
}

/// Cell indices `[floor(lo/h), floor(hi/h)]`, clamped to the key's range.
#[inline]
fn cell_range(lo: f64, hi: f64, inv_h: f64) -> (u64, u64) {
    let max = ((1u64 << AXIS_BITS) - 1) as f64;
    let a = (lo * inv_h).floor().clamp(0.0, max);
    let b = (hi * inv_h).floor().clamp(0.0, max);
    (a as u64, b.max(a) as u64)
}

#[inline]
fn key(k: u64, ix: u64, iy: u64, iz: u64) -> u64 {
    (k << (3 * AXIS_BITS)) | (ix << (2 * AXIS_BITS)) | (iy << AXIS_BITS) | iz
}

/// Whether the cell `idx` of size `1/inv_h` (origin `origin`) may hold points of the
/// unit sphere (padded): the nearest point of its box is inside and the farthest outside.
fn meets_unit_sphere(idx: [u64; 3], origin: DVec3, inv_h: f64) -> bool {
    let h = 1.0 / inv_h;
    let lo = origin + DVec3::new(idx[0] as f64, idx[1] as f64, idx[2] as f64) * h;
    let hi = lo + h;
    let near = DVec3::ZERO.clamp(lo, hi).length();
    let far = lo.abs().max(hi.abs()).length();
    near <= 1.0 + 1e-6 && far >= 1.0 - 1e-6
}

/// The cells of one ball. A ball's diameter is at most its level's cell size `h`, so its
/// extent spans `2r/h ≤ 1` cell widths, plus rounding: at most 3 cells per axis (2 in
/// exact arithmetic), 27 in all.
#[derive(Default)]
struct Cells {
    keys: [u64; 27],
    len: usize,
}

impl Cells {
    fn push(&mut self, k: u64) {
        self.keys[self.len] = k;
        self.len += 1;
    }

    fn into_iter(self) -> impl Iterator<Item = u64> {
        let n = self.len;
        self.keys.into_iter().take(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::chord;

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
        let first = LightGrid::max_bytes(s.len(), &lights[0]);
        let some = LightGrid::build_within(&s, bounds(&s), &lights, first);
        assert!(some[0].is_some() && some[1].is_none());
        let used = some[0].as_ref().unwrap().memory_bytes();
        assert_eq!(
            some[2].is_some(),
            LightGrid::max_bytes(s.len(), &lights[2]) <= first - used
        );
        assert!(LightGrid::build_within(&s, bounds(&s), &lights, 0)
            .iter()
            .all(|g| g.is_none()));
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
}
