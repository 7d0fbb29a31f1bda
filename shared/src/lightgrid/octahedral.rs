//! The octahedral map of unit directions onto the square `[-1, 1]²`, and conservative
//! boxes for the image of a spherical cap: the 2-D view of a point light's grid.
//!
//! The map (Praun and Hoppe 2003, "Spherical parametrization and remeshing"; Engelhardt
//! and Dachsbacher 2008, "Octahedron environment maps") sends the unit vector `v` in the
//! octant of signs `n = (s_x, s_y, s_z)` to `(a, b) = (v_x, v_y)/(n·v)`, its central
//! projection onto the octahedron face `n·v = 1` seen from above; the lower half
//! (`s_z < 0`) is then folded outwards, `(a, b) ↦ (s_x(1 − |b|), s_y(1 − |a|))`. It is
//! continuous, but not conformal, and a small cap that crosses an octant boundary maps to
//! two or more pieces (across the equator's folds and at the poles, pieces far apart in
//! the square).
//!
//! A cap `{w : ∠(w, q) ≤ α}` is bounded octant by octant:
//!
//! 1. It meets the octant `O = {v : s_e v_e ≥ 0}` iff `max_{v∈O, |v|=1} v·q = |Π_O(q)| ≥
//!    cos α`, where `Π_O(q)` (the componentwise clamp of `q` to `O`) is the projection onto
//!    the convex cone `O`.
//! 2. If the cone `C = {v : v·q ≥ |v| cos α}` lies in `n·v > 0` (`A = n·q > √3 sin α`), the
//!    exact range of `a = e·v/n·v` over `C` (`e` a coordinate axis) is `[t₁, t₂]`, the roots
//!    of `(tA − B)² = sin²α |t n − e|²`, `B = e·q` (the half-spaces `(t n − e)·v ≥ 0` that
//!    contain `C` are those whose normal is within `π/2 − α` of `q`):
//!
//!    ```text
//!    t²(A² − 3s²) − 2t(AB − s² n·e) + (B² − s²) = 0,   s = sin α,
//!    discriminant/4 = s² (|(n × e) × q|² − 2s²)        (no cancellation).
//!    ```
//!
//!    Otherwise (also for `α ≥ π/2`, where the cone is not convex) the whole quadrant
//!    `a, b ∈ [0, 1]·sign` bounds it.
//! 3. The box is clipped to the octant's quadrant (`cap ∩ O` maps into it) and folded if
//!    `s_z < 0` (an affine map of each quadrant: boxes stay boxes).
//!
//! Every box is padded well beyond its rounding (the roots carry a few ulps over `A² − 3s²`,
//! which step 2 keeps at least 1e-3).

use glam::{DVec2, DVec3};

/// An axis-aligned box of the square.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub lo: DVec2,
    pub hi: DVec2,
}

impl Rect {
    /// The larger side.
    pub fn size(&self) -> f64 {
        (self.hi - self.lo).max_element()
    }
}

/// The boxes of one cap: at most one per octant.
#[derive(Clone, Copy, Debug)]
pub struct Rects {
    rects: [Rect; 8],
    len: usize,
}

impl Default for Rects {
    fn default() -> Rects {
        Rects {
            rects: [Rect {
                lo: DVec2::ZERO,
                hi: DVec2::ZERO,
            }; 8],
            len: 0,
        }
    }
}

impl Rects {
    /// One box.
    pub fn one(r: Rect) -> Rects {
        let mut out = Rects::default();
        out.push(r);
        out
    }

    fn push(&mut self, r: Rect) {
        self.rects[self.len] = r;
        self.len += 1;
    }

    pub fn as_slice(&self) -> &[Rect] {
        &self.rects[..self.len]
    }

    /// Move every box by `d`.
    pub fn shift(&mut self, d: DVec2) {
        for r in &mut self.rects[..self.len] {
            r.lo += d;
            r.hi += d;
        }
    }
}

/// An orthonormal frame in which the view's central direction is `(1, 1, 1)/√3`, the
/// middle of the first face: a point light outside the scene then sees all of it in one
/// face as long as it subtends less than 2·35.26° (the angle from a face's centre to its
/// edges is `asin(1/√3)`), with no pieces and the least distortion.
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    rows: [DVec3; 3],
}

impl Frame {
    /// The frame for central direction `c` (any non-zero vector; `+z` if it is zero or
    /// not finite). The rows are `c/√3 + √(2/3)(cos θ_k a + sin θ_k b)` for
    /// `θ_k = 0, 2π/3, 4π/3` and `(c, a, b)` orthonormal: unit and pairwise orthogonal
    /// (`1/3 + (2/3) cos(2π/3) = 0`).
    pub fn towards(c: DVec3) -> Frame {
        let c = c.try_normalize().unwrap_or(DVec3::Z);
        let (a, b) = c.any_orthonormal_pair();
        let k = (2.0f64 / 3.0).sqrt();
        let third = c / 3.0f64.sqrt();
        // cos and sin of 2π/3 and 4π/3, as constants (no platform trigonometry).
        let half_sqrt3 = 0.75f64.sqrt();
        let rows = [
            third + k * a,
            third + k * (-0.5 * a + half_sqrt3 * b),
            third + k * (-0.5 * a - half_sqrt3 * b),
        ];
        Frame { rows }
    }

    /// `v` in frame coordinates.
    #[inline]
    pub fn apply(&self, v: DVec3) -> DVec3 {
        DVec3::new(self.rows[0].dot(v), self.rows[1].dot(v), self.rows[2].dot(v))
    }

    /// The world vector of frame coordinates `v` (the rows are orthonormal).
    #[cfg(test)]
    pub fn unapply(&self, v: DVec3) -> DVec3 {
        self.rows[0] * v.x + self.rows[1] * v.y + self.rows[2] * v.z
    }
}

/// `+1` for `x ≥ 0`, else `−1`: the octant a point on a boundary is given to.
#[cfg(test)]
fn sign(x: f64) -> f64 {
    if x >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

/// The octahedral map of the unit vector `v` (frame coordinates) into `[-1, 1]²`. The
/// grid itself needs only the boxes of caps ([`cap_rects`]); the tests check those
/// against this.
#[cfg(test)]
pub fn encode(v: DVec3) -> DVec2 {
    let n1 = v.x.abs() + v.y.abs() + v.z.abs();
    let (a, b) = (v.x / n1, v.y / n1);
    if v.z >= 0.0 {
        DVec2::new(a, b)
    } else {
        DVec2::new(sign(a) * (1.0 - b.abs()), sign(b) * (1.0 - a.abs()))
    }
}

/// Where the quadratic of step 2 is too flat, the whole quadrant is used instead.
const MIN_DEN: f64 = 1e-3;
/// Outward padding of every box, in the square's units (its coordinates are at most 1:
/// their rounding is below 2.3e-16).
const ABS_PAD: f64 = 1e-15;

/// A cap of the unit sphere, `{w : ∠(w, q) ≤ α}`, by `sin α` and `cos α`.
#[derive(Clone, Copy, Debug)]
pub struct Cap {
    pub sin: f64,
    pub cos: f64,
}

impl Cap {
    /// The cap of half-angle `alpha` (radians, `≥ 0`).
    pub fn from_angle(alpha: f64) -> Cap {
        Cap {
            sin: libm::sin(alpha),
            cos: libm::cos(alpha),
        }
    }

    /// The cap of chordal radius `rho = 2 sin(α/2)` (`≥ 0`; from 2 on, the whole
    /// sphere): `cos α = 1 − ρ²/2`, `sin α = ρ √(1 − ρ²/4)`, no trigonometry.
    pub fn from_chord(rho: f64) -> Cap {
        let h = (0.5 * rho).min(1.0);
        Cap {
            sin: 2.0 * h * ((1.0 - h) * (1.0 + h)).sqrt(),
            cos: 1.0 - 2.0 * h * h,
        }
    }
}

/// The boxes covering the image of the cap `cap` around the unit vector `q` (both in
/// frame coordinates): one per octant it meets (see the module documentation; from
/// `α = π/2` on, where the cone is not convex, whole quadrants).
pub fn cap_rects(q: DVec3, cap: Cap, out: &mut Rects) {
    *out = Rects::default();
    let Cap { sin: s, cos: c } = cap;
    let convex = c > 0.0;
    let sqrt3 = 3.0f64.sqrt();
    // A convex cap whose angle to each coordinate plane, asin(|q_e|), passes α lies in
    // the octant of q alone (the common case, away from the edges).
    let inside = convex && q.abs().min_element() > s * (1.0 + 1e-12) + 1e-15;
    let own = usize::from(q.x < 0.0) | usize::from(q.y < 0.0) << 1 | usize::from(q.z < 0.0) << 2;
    for oct in 0..8 {
        if inside && oct != own {
            continue;
        }
        let n = DVec3::new(
            if oct & 1 == 0 { 1.0 } else { -1.0 },
            if oct & 2 == 0 { 1.0 } else { -1.0 },
            if oct & 4 == 0 { 1.0 } else { -1.0 },
        );
        // 1. Does the cap meet the octant? |Π_O(q)| against cos α, padded.
        let proj = (q * n).max(DVec3::ZERO).length();
        if proj < c * (1.0 - 1e-12) - 1e-12 {
            continue;
        }
        // 2. The range of each face coordinate over the cone, or the quadrant.
        let a_n = n.dot(q);
        let den = (a_n - sqrt3 * s) * (a_n + sqrt3 * s);
        let range = |axis: usize| -> (f64, f64) {
            let quadrant = if n[axis] > 0.0 { (0.0, 1.0) } else { (-1.0, 0.0) };
            if !(convex && a_n > 0.0 && den > MIN_DEN) {
                return quadrant;
            }
            let (t1, t2) = face_range(q, n, axis, a_n, s, den);
            (t1.max(quadrant.0), t2.min(quadrant.1))
        };
        let (a, b) = (range(0), range(1));
        if a.0 > a.1 || b.0 > b.1 {
            continue;
        }
        // 3. Fold the lower half: p = (s_x(1 − |b|), s_y(1 − |a|)) = (s_x − k b, s_y − k a)
        // with k = s_x s_y (a has the sign s_x, b the sign s_y), affine per quadrant.
        let (x, y) = if n.z > 0.0 {
            (a, b)
        } else {
            let k = n.x * n.y;
            let fold = |sign: f64, r: (f64, f64)| {
                let (u, v) = (sign - k * r.0, sign - k * r.1);
                (u.min(v), u.max(v))
            };
            (fold(n.x, b), fold(n.y, a))
        };
        out.push(Rect {
            lo: DVec2::new(x.0, y.0) - ABS_PAD,
            hi: DVec2::new(x.1, y.1) + ABS_PAD,
        });
    }
}

/// Step 2 of the module documentation: `[t₁, t₂]`, the range of `e·v/n·v` over the cone
/// of half-angle `asin(s)` around `q`, `e` the axis `axis`, padded; `a_n = n·q`,
/// `den = A² − 3s² > MIN_DEN`.
fn face_range(q: DVec3, n: DVec3, axis: usize, a_n: f64, s: f64, den: f64) -> (f64, f64) {
    let e = if axis == 0 { DVec3::X } else { DVec3::Y };
    let b = q[axis];
    let p = a_n * b - s * s * n[axis];
    // |(n × e) × q|² − |n × e|² s², with |n × e|² = 2; at least 2(A²/3 − s²) = (2/3)·den > 0
    // since q is within acos(A/√3) of n/√3, so ∠(q, n × e) ≥ π/2 − acos(A/√3).
    let g = n.cross(e).cross(q).length_squared() - 2.0 * s * s;
    let root = s * g.max(0.0).sqrt();
    // The root of larger magnitude without cancellation, the other from the product of
    // the roots, (B² − s²)/den.
    let big = (p + if p >= 0.0 { root } else { -root }) / den;
    let small = if big != 0.0 {
        (b - s) * (b + s) / (den * big)
    } else {
        0.0
    };
    let (t1, t2) = (big.min(small), big.max(small));
    // A few ulps of t over den, padded a thousandfold.
    let pad = |t: f64| 1e-12 * (1.0 + t.abs()) / den;
    (t1 - pad(t1), t2 + pad(t2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightgrid::tests::lcg;

    fn contains(r: &Rects, p: DVec2) -> bool {
        r.as_slice()
            .iter()
            .any(|b| p.x >= b.lo.x && p.x <= b.hi.x && p.y >= b.lo.y && p.y <= b.hi.y)
    }

    /// A point of the cap of half-angle `alpha` around `q`: at angle `f·alpha` from it,
    /// turned by `phi`.
    fn cap_point(q: DVec3, alpha: f64, f: f64, phi: f64) -> DVec3 {
        let (a, b) = q.any_orthonormal_pair();
        let t = f * alpha;
        (q * t.cos() + (a * phi.cos() + b * phi.sin()) * t.sin()).normalize()
    }

    #[test]
    fn encode_is_continuous_and_fills_the_square() {
        // The poles, the equator's vertices and the folded edges.
        assert_eq!(encode(DVec3::Z), DVec2::ZERO);
        assert_eq!(encode(DVec3::X), DVec2::new(1.0, 0.0));
        assert_eq!(encode(-DVec3::Z).abs(), DVec2::ONE);
        let mut r = lcg(3);
        for _ in 0..10_000 {
            let v = DVec3::new(r() * 2.0 - 1.0, r() * 2.0 - 1.0, r() * 2.0 - 1.0).normalize();
            let p = encode(v);
            assert!(p.abs().max_element() <= 1.0, "{v} maps to {p}");
            // Upper half inside the diamond |a| + |b| ≤ 1, lower half outside.
            let l1 = p.x.abs() + p.y.abs();
            assert!(if v.z >= 0.0 {
                l1 <= 1.0 + 1e-15
            } else {
                l1 >= 1.0 - 1e-15
            });
        }
    }

    #[test]
    fn caps_by_chord_and_by_angle_agree() {
        for alpha in [0.0, 1e-12, 1e-6, 0.3, 1.0, 1.5, 2.0, 3.0] {
            let (a, b) = (Cap::from_chord(2.0 * (alpha / 2.0f64).sin()), Cap::from_angle(alpha));
            assert!((a.sin - b.sin).abs() <= 1e-15 * (1.0 + b.sin) && (a.cos - b.cos).abs() <= 1e-15);
        }
        let all = Cap::from_chord(2.5);
        assert_eq!((all.sin, all.cos), (0.0, -1.0));
    }

    #[test]
    fn frame_is_orthonormal_and_centres_its_direction() {
        for c in [DVec3::new(0.3, -2.0, 0.7), DVec3::Z, -DVec3::X, DVec3::ZERO] {
            let f = Frame::towards(c);
            for i in 0..3 {
                for j in 0..3 {
                    let d = f.rows[i].dot(f.rows[j]);
                    assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-15);
                }
            }
            let want = DVec3::ONE / 3.0f64.sqrt();
            let got = f.apply(c.try_normalize().unwrap_or(DVec3::Z));
            assert!((got - want).length() < 1e-15, "{c}: {got}");
            assert!((encode(got) - DVec2::splat(1.0 / 3.0)).length() < 1e-15);
        }
    }

    /// Every point of a cap maps into one of its boxes: random caps of every size, and
    /// caps centred near the octant boundaries, the poles and the equator's vertices.
    #[test]
    fn cap_images_lie_in_their_boxes() {
        let mut r = lcg(7);
        let mut rects = Rects::default();
        let specials = [
            DVec3::Z,
            -DVec3::Z,
            DVec3::X,
            -DVec3::Y,
            DVec3::new(1.0, 1.0, 0.0),
            DVec3::new(0.0, -1.0, -1.0),
            DVec3::new(1.0, 1.0, 1.0),
        ];
        for k in 0..4000 {
            let base = if k % 2 == 0 {
                specials[k / 2 % specials.len()]
            } else {
                DVec3::new(r() * 2.0 - 1.0, r() * 2.0 - 1.0, r() * 2.0 - 1.0)
            };
            // Near the special points: within 1e-6 or 1e-3 of them.
            let jitter = [1e-9, 1e-6, 1e-3, 0.3][k % 4];
            let q = (base.normalize() + jitter * DVec3::new(r() - 0.5, r() - 0.5, r() - 0.5)).normalize();
            let alpha = [1e-9, 1e-6, 1e-3, 0.05, 0.5, 1.5][k % 6] * (0.5 + r());
            let alpha = alpha.min(1.55);
            cap_rects(q, Cap::from_angle(alpha), &mut rects);
            assert!(!rects.as_slice().is_empty());
            for m in 0..200 {
                // The rim (f = 1) most of all.
                let f = if m % 2 == 0 { 1.0 } else { r() };
                let w = cap_point(q, alpha, f, r() * std::f64::consts::TAU);
                let p = encode(w);
                assert!(
                    contains(&rects, p),
                    "cap {q} α {alpha:e}: {w} maps to {p}, not in {:?}",
                    rects.as_slice()
                );
            }
        }
    }

    /// The boxes of a small cap inside a face are tight: within a few percent of the
    /// image's own extent (sampled).
    #[test]
    fn small_cap_boxes_are_tight() {
        let mut r = lcg(11);
        let mut rects = Rects::default();
        for _ in 0..200 {
            let q = DVec3::new(0.2 + r(), 0.2 + r(), 0.2 + r()).normalize();
            let alpha = 1e-4;
            cap_rects(q, Cap::from_angle(alpha), &mut rects);
            assert_eq!(rects.as_slice().len(), 1, "one face: one box");
            let b = rects.as_slice()[0];
            let (mut lo, mut hi) = (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY));
            for m in 0..720 {
                let p = encode(cap_point(q, alpha, 1.0, m as f64 / 720.0 * std::f64::consts::TAU));
                lo = lo.min(p);
                hi = hi.max(p);
            }
            let (want, got) = (hi - lo, b.hi - b.lo);
            assert!(
                got.x <= want.x * 1.01 && got.y <= want.y * 1.01,
                "box {got} against the image's {want}"
            );
        }
    }
}
