//! Exact f64 ray–sphere chords and the spheres the renderer works with.
//!
//! The chord end points use the formulation of Haines et al., "Precision Improvements
//! for Ray/Sphere Intersection" (Ray Tracing Gems, ch. 7): the discriminant is computed
//! from the perpendicular offset of the centre, so it stays accurate for grazing rays
//! and for spheres far from the ray origin, and the near root comes from `c / q` so no
//! digits cancel.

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

/// The parameters `t_in < t_out` at which the ray `o + t·d` (`|d| = 1`) enters and
/// leaves the open ball, or `None` where it misses or only touches (chord length 0, which
/// sees nothing of the sphere: MODEL.md §5).
#[inline]
pub fn chord(origin: DVec3, dir: DVec3, center: DVec3, radius: f64) -> Option<(f64, f64)> {
    // Offset of the origin from the centre, and the ray parameter of closest approach.
    let f = origin - center;
    let b = f.dot(dir);
    // Perpendicular offset of the centre from the ray: r² − |l|² is the discriminant.
    let l = f - b * dir;
    // Quick rejection well clear of the surface; the precise test below decides near it.
    let l2 = l.length_squared();
    if l2 > radius * radius * (1.0 + 1e-9) {
        return None;
    }
    let l_len = l2.sqrt();
    if l_len >= radius {
        return None;
    }
    let disc = (radius - l_len) * (radius + l_len);
    let f_len = f.length();
    let c = (f_len - radius) * (f_len + radius);
    // q has the sign of −b so that −b and ∓√disc never cancel.
    let q = if b > 0.0 { -b - disc.sqrt() } else { -b + disc.sqrt() };
    let (t0, t1) = (c / q, q);
    let (t_in, t_out) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
    if t_in < t_out {
        Some((t_in, t_out))
    } else {
        None
    }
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
        // A unit sphere at 1e6 seen from 1e6 + 10: the chord is exactly [9, 11] up to
        // the rounding of the 1e6 offsets.
        let c = DVec3::splat(1e6);
        let (a, b) = chord(c + DVec3::new(0.0, 0.0, 10.0), DVec3::NEG_Z, c, 1.0).unwrap();
        assert!((a - 9.0).abs() < 1e-9 && (b - 11.0).abs() < 1e-9, "{a} {b}");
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
        let s = sigma(1.0 - 1e-12, 1.0);
        assert!((s - 12.0 * std::f64::consts::LN_10 / 2.0).abs() < 1e-3);
    }
}
