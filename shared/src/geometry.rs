//! Exact f64 ray–sphere chords and the spheres the renderer works with.
//!
//! The chord end points use the formulation of Haines et al., "Precision Improvements
//! for Ray/Sphere Intersection" (Ray Tracing Gems, ch. 7): the discriminant is computed
//! from the perpendicular offset of the centre, so it stays accurate for grazing rays
//! and for spheres far from the ray origin. The end points are the midpoint ∓ the
//! half-length: the bound on them is absolute (docs/MODEL.md §9.1), and Haines's near
//! root `c / q`, accurate relative to its own size, bought nothing that bound uses at
//! the price of a division per chord.

use glam::DVec3;

use crate::scene::Particle;

/// A particle as the renderer sees it: with its extinction coefficient precomputed.
/// 64 bytes, one cache line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    pub center: DVec3,
    pub radius: f64,
    /// `σ = −ln(1 − Θ) / (2r)` (MODEL.md §1, seed eq. 9); `+∞` for an opaque particle.
    pub sigma: f64,
    pub color: [f64; 3],
}

impl Sphere {
    /// Convert a validated particle.
    pub fn from_particle(p: &Particle) -> Sphere {
        Sphere {
            center: DVec3::from(p.center),
            radius: p.radius,
            sigma: sigma(p.opacity, p.radius),
            color: p.color,
        }
    }

    /// `Θ = 1`: the limit of MODEL.md §5, a case of its own.
    #[inline]
    pub fn is_opaque(&self) -> bool {
        self.sigma == f64::INFINITY
    }
}

/// The extinction coefficient `σ = −log1p(−Θ) / (2r)` (MODEL.md §1).
///
/// `Θ = 0` gives 0, `Θ = 1` gives `+∞`; for `Θ` just below 1 (`1 − 1e-12`) `log1p` keeps
/// every digit `1 − Θ` still has.
pub fn sigma(opacity: f64, radius: f64) -> f64 {
    -libm::log1p(-opacity) / (2.0 * radius)
}

/// The unit roundoff of f64, `u = 2^-53`: every correctly rounded operation has a
/// relative error of at most `u` (docs/MODEL.md §9, the error bound).
pub const U: f64 = f64::EPSILON / 2.0;

/// A ray–sphere chord as its midpoint parameter and half-length (docs/MODEL.md §9.1).
///
/// `t_in`, `t_out` are the end points, the midpoint ∓ the half-length; `half` is the
/// half-length taken straight from the discriminant, so `2·half` keeps every digit even
/// where the end points are large and nearly equal (a small sphere far from the ray
/// origin). `err` bounds the error of each end point against the real-number ray (both
/// rounding and the ray's lateral uncertainty `λ`): `|t̃ − t| ≤ err`, and
/// `|2·half − ℓ| ≤ 2·err`.
///
/// A near miss (the computed ray passes outside the ball, but within `λ` of it, or a
/// chord too short for its end points to differ) comes back with `half = 0`,
/// `t_in = t_out` and `err` the half-length the real ray might have.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub t_in: f64,
    pub t_out: f64,
    pub half: f64,
    pub err: f64,
}

/// The rare path of [`chord_hit`]: outside the ball, but maybe within `lam` of it. A
/// near miss: the real ray may cross a chord of half-length up to `√ddisc`.
#[cold]
#[inline(never)]
fn near_miss(b: f64, l_len: f64, radius: f64, lam: f64, ddisc: f64) -> Option<Hit> {
    if l_len - radius >= lam {
        return None;
    }
    Some(Hit {
        t_in: -b,
        t_out: -b,
        half: 0.0,
        err: ddisc.sqrt(),
    })
}

/// The parameters `t_in < t_out` at which the ray `o + t·d` (`|d| = 1`) enters and
/// leaves the open ball, or `None` where it misses or only touches (chord length 0, which
/// sees nothing of the sphere: MODEL.md §5).
#[inline]
pub fn chord(origin: DVec3, dir: DVec3, center: DVec3, radius: f64) -> Option<(f64, f64)> {
    match chord_hit(origin, dir, center, radius, 0.0) {
        Some(h) if h.half > 0.0 => Some((h.t_in, h.t_out)),
        _ => None,
    }
}

/// The chord of the ray `o + t·d` (`|d| = 1`) through the open ball, with its error
/// (docs/MODEL.md §9.1). `lam0` bounds the ray's lateral uncertainty at its origin
/// (how far the computed ray may lie from the real one there); the direction's own
/// rounding adds `8u` per unit of distance.
///
/// `None`: a clean miss (also the tangent ray, which sees nothing: MODEL.md §5). A hit
/// with `half = 0`: a near miss, see [`Hit`].
#[inline(always)]
pub fn chord_hit(origin: DVec3, dir: DVec3, center: DVec3, radius: f64, lam0: f64) -> Option<Hit> {
    // Offset of the origin from the centre, and the ray parameter of closest approach.
    let f = origin - center;
    let b = f.dot(dir);
    // Perpendicular offset of the centre from the ray: r² − |l|² is the discriminant.
    let l = f - b * dir;
    let l2 = l.length_squared();
    chord_hit_from(b, l2, radius, lam0)
}

/// The rest of [`chord_hit`] from `b = (o − M)·d` and `|l|²`, computed as it computes them
/// (`model::batch` computes them for several rays at once).
#[inline(always)]
pub fn chord_hit_from(b: f64, l2: f64, radius: f64, lam0: f64) -> Option<Hit> {
    // Quick rejection well clear of the surface, as cheap as without the uncertainty:
    // with lam0 ≤ 1e-10·r and |b| ≤ 1e5·r the uncertainty below is under 2e-10·r, inside
    // the 1e-9 margin (which is 5e-10·r wide), so no near miss is lost. Otherwise, and
    // near the surface, the precise tests below decide.
    if l2 > radius * radius * (1.0 + 1e-9) && lam0 <= 1e-10 * radius && b.abs() <= 1e5 * radius {
        return None;
    }
    // The lateral uncertainty here: the origin's, the direction's over the distance, and
    // the rounding of f and l (each a few u of |f| ≤ |b| + r).
    let lam = lam0 + 8.0 * U * (b.abs() + radius);
    let reach = radius + lam;
    if l2 > reach * reach * (1.0 + 1e-9) {
        return None;
    }
    let r2 = radius * radius;
    // How far the real ray's disc = r² − |l|² may differ: |l| moves by up to lam (|l|
    // itself is needed only for this bound and a near miss).
    let l_len = l2.sqrt();
    let ddisc = lam * (2.0 * l_len + lam) + 4.0 * U * r2;
    if l2 >= r2 {
        return near_miss(b, l_len, radius, lam, ddisc);
    }
    // disc straight from |l|², so that the half-length does not wait for √|l|²: within
    // 2u·|l|² + 2u·r² ≤ 4u·r² of r² − |l̃|² (the rounding of r·r, of |l̃|² and of the
    // difference), as (r − |l|)(r + |l|) from √|l|² was.
    let disc = r2 - l2;
    let half = disc.sqrt();
    // The end points as midpoint ∓ half-length: each within its bound below in absolute
    // terms, which is all the bound claims (no division for the nearer root).
    let (t_in, t_out) = (-b - half, -b + half);
    // |√a − √b| ≤ min(√|a − b|, |a − b| / √a): the half-length's error; the end points
    // add the rounding of the midpoint −b = −f·d (4u|f|, with |f| = √(b² + |l|²) below
    // |b| + r up to the rounding) and of their own size.
    let e_half = if disc > ddisc { ddisc / half } else { ddisc.sqrt() };
    let f_len = (b.abs() + radius) * (1.0 + 4.0 * U);
    let err = e_half + 4.0 * U * (f_len + t_in.abs().max(t_out.abs()));
    if !(t_in < t_out) {
        // A chord too short for its end points to differ (|b| ≫ half): a near miss whose
        // real half-length is at most half + err. Not finite (NaN input): no chord.
        return (half + err < f64::INFINITY).then_some(Hit {
            t_in: -b,
            t_out: -b,
            half: 0.0,
            err: half + err,
        });
    }
    Some(Hit { t_in, t_out, half, err })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chord_through_centre_has_length_two_r() {
        let (a, b) = chord(DVec3::new(0.0, 0.0, 10.0), DVec3::NEG_Z, DVec3::ZERO, 1.0).unwrap();
        assert_eq!((a, b), (9.0, 11.0));
    }

    #[test]
    fn tangent_ray_sees_nothing() {
        assert_eq!(chord(DVec3::new(1.0, 0.0, 10.0), DVec3::NEG_Z, DVec3::ZERO, 1.0), None);
    }

    #[test]
    fn origin_inside_gives_negative_entry() {
        let (a, b) = chord(DVec3::ZERO, DVec3::X, DVec3::ZERO, 2.0).unwrap();
        assert_eq!((a, b), (-2.0, 2.0));
    }

    #[test]
    fn far_from_origin_keeps_digits() {
        // A sphere of radius 1e-6 seen from 3e6 away, off-centre by half its radius: the
        // end points near 3e6 are 4.7e-10 apart at best, the half-length comes from the
        // discriminant and keeps its digits: √(1 − 1/4)·1e-6.
        let (r, y) = (1e-6, 0.5e-6);
        let h = chord_hit(DVec3::new(0.0, y, 3e6), DVec3::NEG_Z, DVec3::ZERO, r, 0.0).unwrap();
        let want = 0.75f64.sqrt() * r;
        assert!(((h.half - want) / want).abs() < 4.0 * U, "{} vs {want}", h.half);
        // The end points near 3e6 are only known to a few 1e-10 (their own rounding and
        // the direction's over the distance): the bound says so, and stays small.
        assert!(h.err > 4.0 * U * 3e6 && h.err < 1e-2 * h.half, "err {:e}", h.err);
        // Not the centred case: the same ray along a generic direction, from far away.
        let d = DVec3::new(1.0, 2.0, 3.0).normalize();
        let off = DVec3::new(2.0, -1.0, 0.0).normalize() * y;
        let o = off - 3e6 * d;
        let h = chord_hit(o, d, DVec3::ZERO, r, 0.0).unwrap();
        // The computed origin lies within u·3e6 of the intended one: the impact
        // parameter, and with it the half-length, is known to that; err must cover it.
        let lateral = 4.0 * U * 3e6;
        let slack = (y + lateral) * (y + lateral) - y * y;
        assert!((h.half - want).abs() <= slack / h.half + h.err, "{} vs {want}", h.half);
    }

    #[test]
    fn a_chord_too_short_for_its_end_points_is_a_near_miss() {
        // Radius 1e-9 seen from 1e6 away, 1e-6 of the radius inside its rim: the real
        // half-length, about 1.4e-12, is far below half a step of f64 at 1e6 (5.8e-11),
        // so −b − h and −b + h round to the same number. A near miss whose error covers
        // the real chord, not a clean miss.
        let (r, y) = (1e-9, 1e-9 * (1.0 - 1e-6));
        let h = chord_hit(DVec3::new(0.0, y, 1e6), DVec3::NEG_Z, DVec3::ZERO, r, 0.0).unwrap();
        let real = ((r - y) * (r + y)).sqrt();
        assert!(real > 1e-12 && real < 2e-12, "{real:e}");
        assert_eq!((h.half, h.t_in, h.t_out), (0.0, 1e6, 1e6));
        assert!(h.err >= real, "err {:e} below the real half-length {real:e}", h.err);
        // A NaN origin gives no chord at all.
        assert_eq!(
            chord_hit(DVec3::splat(f64::NAN), DVec3::NEG_Z, DVec3::ZERO, r, 0.0),
            None
        );
    }

    #[test]
    fn grazing_chord_is_accurate() {
        // Offset 1 − 1e-10 from the centre: half-chord sqrt(1 − (1 − 1e-10)²) ≈ 1.41421e-5.
        let y = 1.0 - 1e-10;
        let (a, b) = chord(DVec3::new(-100.0, y, 0.0), DVec3::X, DVec3::ZERO, 1.0).unwrap();
        let half = ((1.0 - y) * (1.0 + y)).sqrt();
        assert!(
            ((b - a) / 2.0 - half).abs() < 1e-12 * 100.0,
            "{} vs {half}",
            (b - a) / 2.0
        );
    }

    #[test]
    fn sigma_limits() {
        assert_eq!(sigma(0.0, 1.0), 0.0);
        assert_eq!(sigma(1.0, 1.0), f64::INFINITY);
        // Θ = 1e-17: 1 − Θ rounds to 1, so ln(1 − Θ) would give 0; log1p keeps Θ/2r.
        let s = sigma(1e-17, 1.0);
        assert!(((s - 5e-18) / 5e-18).abs() < 4.0 * U, "{s:e}");
        // 1 − Θ = 2^-40 exactly: σ = 40·ln 2 / 2 to the last digits.
        let s = sigma(1.0 - 2f64.powi(-40), 1.0);
        assert!(((s - 20.0 * std::f64::consts::LN_2) / s).abs() < 4.0 * U, "{s}");
    }
}
