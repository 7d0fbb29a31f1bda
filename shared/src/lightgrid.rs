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
//! The cells are 2-D in both cases. A directional light's view is its plane, and a ball
//! `(q_i, r_i)` covers the square `q_i ± r_i`. A point light's view, the unit sphere, is
//! mapped onto the square `[-1, 1]²` by the octahedral map (`octahedral`), in a frame
//! that puts the scene's centre in the middle of a face; a cap `(q_i, α_i)` covers one
//! box per octant it meets (one, away from the octant edges), each bounded exactly up to
//! a padding far above its rounding. (The grid was 3-D before, cells of the unit sphere's
//! bounding cube: a ball met up to 8 of them, 4.4 on average at 1M spheres; now 2.9,
//! docs/PERFORMANCE-14-LIT.md.) Each sphere goes to the level of cells whose size is at least its
//! box's larger side (levels double in size), so each box meets at most two cells per axis,
//! and a point of the view one cell per level. A primary-ray segment maps to a short
//! segment (or arc) of the view, so the candidates of all its secondary rays come from a
//! few cells, however many spheres lie between it and the light; walking the tree along
//! every secondary ray was the renderer's hot spot (docs/PERFORMANCE.md).
//!
//! Like the tree, a grid only filters, and only conservatively (every test is padded well
//! beyond its rounding): the exact chord test decides what a ray crosses and chords are
//! sorted by `(t, index)` (MODEL.md §8). Which spheres a list holds decides only which
//! tangencies become break points of the quadrature, and a complete list has them all;
//! whether a list is complete (or a grid built at all) depends on the scene alone, never
//! on threads, tiles or machine. The cells only choose which entries the filter looks at:
//! the filter itself (a distance in the 3-D view and a depth, on the same f32 entries)
//! did not change with the octahedral cells, so a list is the same set as before wherever
//! neither grid overflowed.

mod build;
mod octahedral;

use glam::{DVec2, DVec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use crate::bvh::{distance_to_segment, f32_down, f32_up};
use crate::geometry::Sphere;
use crate::model::LightKind;
use build::Plan;
use octahedral::{cap_rects, Cap, Frame, Rect, Rects};

/// Bits of each cell index in a key; the level sits above two of them.
const AXIS_BITS: u32 = 19;
/// The finest cells are at least the view's extent over this, so indices fit in
/// [`AXIS_BITS`] with room for rounding.
const FINEST_DIVISIONS: f64 = (1u64 << 18) as f64;
/// A region query looks at no more cells than this; a longer region is the tree's job.
const MAX_QUERY_CELLS: usize = 256;
/// Memory the grids of one scene may take: four times its spheres' own 64 bytes each,
/// but at least 1 GiB and at most 6 GiB. A grid is built, light by light in order, only
/// if the most it can need (its build's sort and its entries: a bound, or for a point
/// light whose bound does not fit, its exact count; `Plan::fits`) fits what the grids
/// before it left; the other lights keep walking the tree. The
/// decision depends on the scene alone. A scene of many lights thus gets grids for the
/// first of them (about 14 directional lights at 1M spheres), and with one light the
/// budget admits about 37 million spheres for a directional light and, at the 2.9
/// entries per sphere of the perf cloud, about 55 million for a point light.
pub fn grids_budget_bytes(spheres: usize) -> usize {
    spheres.saturating_mul(4 * 64).clamp(GRIDS_BUDGET_MIN, GRIDS_BUDGET_MAX)
}

/// The bounds of [`grids_budget_bytes`].
pub const GRIDS_BUDGET_MIN: usize = 1 << 30;
pub const GRIDS_BUDGET_MAX: usize = 6 << 30;
/// Relative and absolute padding of the filters, far above their rounding (≈ 1e-15).
const REL_PAD: f64 = 1e-9;
/// A point light's query region is a cap around the arc's midpoint; wider than this
/// (radians) it would cover much of the view: the tree's job.
const MAX_QUERY_ANGLE: f64 = 1.2;

/// How one light sees the scene.
#[derive(Clone, Copy, Debug)]
enum View {
    /// Coordinates `((x − c)·u, (x − c)·v, 0)` with `u`, `v`, `l` orthonormal; depth
    /// `(x − c)·l` grows towards the light.
    Directional { l: DVec3, u: DVec3, v: DVec3, c: DVec3 },
    /// Unit directions from the light; depth `|x − P|`. Cells in the octahedral square of
    /// the directions in `frame`.
    Point { p: DVec3, frame: Frame },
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
            View::Point { p, .. } => {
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
            View::Point { p, .. } => {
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

    /// The cells' view of the ball `(q, ρ)`: its size (the level is chosen by it) and its
    /// boxes in the square of cells, relative to `origin`. A directional light's is the
    /// square `q ± ρ`, a point light's the octahedral boxes of the cap of chordal radius
    /// `f32_up(ρ)` (the filter's radius, [`Entry::rho`]), padded.
    #[inline]
    fn footprint(&self, q: DVec3, rho: f64, origin: DVec2) -> (f64, Rects) {
        match *self {
            View::Directional { .. } => {
                let x = DVec2::new(q.x - origin.x, q.y - origin.y);
                (
                    2.0 * rho,
                    Rects::one(Rect {
                        lo: x - rho,
                        hi: x + rho,
                    }),
                )
            }
            View::Point { frame, .. } => {
                let cap = Cap::from_chord(f32_up(rho) as f64 * (1.0 + REL_PAD) + 1e-13);
                let rects = point_rects(&frame, q, cap, origin);
                let size = rects.as_slice().iter().map(Rect::size).fold(0.0, f64::max);
                (size, rects)
            }
        }
    }
}

/// The octahedral boxes (relative to `origin`) of the cap `cap` around the unit vector
/// `q` (world directions, turned into `frame`).
#[inline]
fn point_rects(frame: &Frame, q: DVec3, cap: Cap, origin: DVec2) -> Rects {
    let mut rects = Rects::default();
    cap_rects(frame.apply(q), cap, &mut rects);
    rects.shift(-origin);
    rects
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
    /// The entries' origin in the 3-D view (the low corner of all balls), the cells'
    /// origin in their square, and the padding of the depth tests, in world units.
    origin: DVec3,
    origin2: DVec2,
    depth_pad: f64,
    /// Non-empty levels, finest first.
    levels: Vec<Level>,
    /// Cell key → range of `entries`.
    cells: FxHashMap<u64, (u32, u32)>,
    entries: Vec<Entry>,
    /// Padding of the f32 filter in view units: above the rounding of `Entry`.
    q_pad: f64,
    /// The largest [`Entry::rho`].
    rho_max: f64,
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
                let plan = Plan::new(spheres, bounds, light);
                if !plan.fits(spheres, left) {
                    return None;
                }
                let grid = plan.build(spheres);
                left = left.saturating_sub(grid.memory_bytes());
                Some(grid)
            })
            .collect()
    }

    /// Build the grid of `light` over `spheres` (world bounds `bounds`).
    pub fn build(spheres: &[Sphere], bounds: (DVec3, DVec3), light: &LightKind) -> LightGrid {
        Plan::new(spheres, bounds, light).build(spheres)
    }

    /// How many (cell, sphere) entries the grid holds.
    pub fn entry_count(&self) -> usize {
        self.entries.len()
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
        // The region of the view the segment maps to (boxes in the square of cells), a
        // slack for the filter, and the depth test.
        let (rects, slack, depth) = match self.view {
            View::Directional { l, c, .. } => {
                // A segment maps to a segment; depths along l are linear, the lowest at
                // an end.
                let low = (a - c).dot(l).min((b - c).dot(l)) - self.depth_pad;
                let (pa, pb) = (
                    DVec2::new(qa.x - self.origin.x, qa.y - self.origin.y),
                    DVec2::new(qb.x - self.origin.x, qb.y - self.origin.y),
                );
                let rect = Rect {
                    lo: pa.min(pb),
                    hi: pa.max(pb),
                };
                (Rects::one(rect), 0.0, Depth::Beyond { low })
            }
            View::Point { p, frame } => {
                // A segment not through P maps to the minor arc between qa and qb, which
                // lies within the sagitta 1 − √(1 − c²/4) ≤ c²/4 of the chord.
                if distance_to_segment(p, a, b) <= REL_PAD * (b - a).length() {
                    return Err(Overflow);
                }
                let c2 = (qa - qb).length_squared();
                let high = (a - p).length().max((b - p).length()) + self.depth_pad;
                let slack = c2 * 0.25 * (1.0 + REL_PAD) + 1e-12;
                (
                    self.arc_rects(&frame, qa, qb, c2, slack)?,
                    slack,
                    Depth::Before { high },
                )
            }
        };
        let (qa, qb) = (qa - self.origin, qb - self.origin);
        // The segment's box, for a rejection cheaper than the distance: a point farther
        // from the box along one axis than its reach is farther from the segment, and the
        // computed distance is off by a few u of these coordinates, far below `box_pad`
        // (so the set kept is the distance test's alone).
        let (seg_lo, seg_hi) = (qa.min(qb), qa.max(qb));
        let box_pad = 1e-9 * (1.0 + qa.abs().max_element().max(qb.abs().max_element()));
        let rects = rects.as_slice();
        let mut ranges = [((0u64, 0u64), (0u64, 0u64)); 8];
        let mut visited = 0usize;
        for lv in &self.levels {
            for (r, range) in rects.iter().zip(ranges.iter_mut()) {
                *range = (
                    cell_range(r.lo.x, r.hi.x, lv.inv_h),
                    cell_range(r.lo.y, r.hi.y, lv.inv_h),
                );
            }
            let ranges = &ranges[..rects.len()];
            for (n, &(xs, ys)) in ranges.iter().enumerate() {
                visited += ((xs.1 - xs.0 + 1) * (ys.1 - ys.0 + 1)) as usize;
                if visited > MAX_QUERY_CELLS {
                    return Err(Overflow);
                }
                for ix in xs.0..=xs.1 {
                    for iy in ys.0..=ys.1 {
                        // A cell on the edge between two octants' boxes is read once.
                        let seen =
                            |&(x, y): &((u64, u64), (u64, u64))| x.0 <= ix && ix <= x.1 && y.0 <= iy && iy <= y.1;
                        if ranges[..n].iter().any(seen) {
                            continue;
                        }
                        let Some(&(s0, len)) = self.cells.get(&key(lv.k, ix, iy)) else {
                            continue;
                        };
                        // A cell's entries come in the order the depth test keeps them
                        // (`build::scan_key`): the first it refuses ends the cell.
                        for e in &self.entries[s0 as usize..(s0 + len) as usize] {
                            if !depth.keeps(e.depth as f64) {
                                break;
                            }
                            let q = DVec3::new(e.q[0] as f64, e.q[1] as f64, e.q[2] as f64);
                            let reach = e.rho as f64 + slack + self.q_pad;
                            let gap = (seg_lo - q).max(q - seg_hi).max_element();
                            if gap > (reach + box_pad) * (1.0 + REL_PAD) {
                                continue;
                            }
                            if distance_to_segment(q, qa, qb) <= reach {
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

    /// The boxes (relative to the cells' origin) that hold every entry the filter of a
    /// point light's query from `qa` to `qb` (`c2 = |qa − qb|²`, the filter's `slack`)
    /// can keep.
    ///
    /// The filter keeps entry `i` where the chord `[qa, qb]` passes within
    /// `ρ_i + slack + q_pad` of its (f32) `q_i`. Every point of the chord lies within the
    /// sagitta (`≤ slack`) of the arc, and the f32 `q_i` within `q_pad` of the exact one,
    /// so some point `z` of the arc lies within chord `ρ_i + δ` of `q_i`, with
    /// `δ = 2·slack + 3·q_pad` (and a margin for the distance's rounding): at an angle
    /// `∠(q_i, z) ≤ 2 asin((ρ_i + δ)/2) ≤ α_i + Δ`, `Δ = δ/√(1 − ((ρ_max + δ)/2)²)` (the
    /// derivative of `2 asin(x/2)` at its largest), `α_i = 2 asin(ρ_i/2)` the angle of
    /// the cap the entry's cells cover. The cap's point nearest `z` is then within `Δ`
    /// of the arc, so within the cap of half-angle `θ/2 + Δ` around the arc's midpoint
    /// (`θ = 2 asin(c/2)` the arc's angle): the boxes of that cap and the entry's share
    /// the cell of that point's image.
    fn arc_rects(&self, frame: &Frame, qa: DVec3, qb: DVec3, c2: f64, slack: f64) -> Result<Rects, Overflow> {
        let delta = 2.0 * slack + 3.0 * self.q_pad + 1e-12;
        let x = 0.5 * (self.rho_max + delta);
        if x >= 0.95 {
            return Err(Overflow);
        }
        let pad = delta / ((1.0 - x) * (1.0 + x)).sqrt() * (1.0 + REL_PAD);
        let Some(mid) = (qa + qb).try_normalize() else {
            return Err(Overflow);
        };
        let half = libm::asin((0.5 * c2.sqrt()).min(1.0));
        let alpha = half * (1.0 + REL_PAD) + pad + 1e-13;
        if alpha >= MAX_QUERY_ANGLE {
            return Err(Overflow);
        }
        Ok(point_rects(frame, mid, Cap::from_angle(alpha), self.origin2))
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
fn key(k: u64, ix: u64, iy: u64) -> u64 {
    (k << (2 * AXIS_BITS)) | (ix << AXIS_BITS) | iy
}

/// The cells of one ball. A box's larger side is at most its level's cell size `h`, so
/// it spans `≤ 1` cell width per axis, plus rounding: at most 3 cells per axis (2 in
/// exact arithmetic), 9 per box, and a cap has at most one box per octant.
struct Cells {
    keys: [u64; 72],
    len: usize,
}

impl Default for Cells {
    fn default() -> Cells {
        Cells { keys: [0; 72], len: 0 }
    }
}

impl Cells {
    #[inline]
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
pub(crate) mod tests;
