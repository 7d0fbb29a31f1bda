//! Break points of the source along a primary ray (MODEL.md §6): the values of `t` at
//! which the secondary ray from `x(t)` to a light is tangent to a sphere.

use glam::DVec3;

use super::source::LightKind;

/// The values of `t` in `(t_lo, t_hi)` at which the secondary ray from `o + t·d` to the
/// light is tangent to the sphere `(m, r)` at a point strictly between its start and
/// the light (MODEL.md §6's break points). Appends to `out`.
pub fn tangencies(o: DVec3, d: DVec3, light: &LightKind, m: DVec3, r: f64, t_lo: f64, t_hi: f64, out: &mut Vec<f64>) {
    let mut roots = [f64::NAN; 2];
    match *light {
        LightKind::Directional { to_light: l } => {
            // |q(t)⊥|² = r² with q(t) = o − M + t·d, ⊥ to l.
            let q0 = o - m;
            let dp = d - d.dot(l) * l;
            let qp = q0 - q0.dot(l) * l;
            solve_quadratic(
                dp.dot(dp),
                2.0 * qp.dot(dp),
                (qp.length() - r) * (qp.length() + r),
                &mut roots,
            );
            for t in roots {
                // The tangent point must lie ahead of x(t) along l.
                if t > t_lo && t < t_hi && (m - (o + t * d)).dot(l) > 0.0 {
                    out.push(t);
                }
            }
        }
        LightKind::Point { position: p } => {
            // With p = M − P and y(t) = x(t) − P split along p̂: the cone of lines through
            // P tangent to the sphere is (|p|² − r²)|y⊥|² = r² y∥².
            let pv = m - p;
            let pl = pv.length();
            if pl <= r {
                return;
            }
            let ph = pv / pl;
            let a_c = (pl - r) * (pl + r);
            let y0 = o - p;
            let (v0, v1) = (y0.dot(ph), d.dot(ph));
            let (u0, u1) = (y0 - v0 * ph, d - v1 * ph);
            let r2 = r * r;
            solve_quadratic(
                a_c * u1.dot(u1) - r2 * v1 * v1,
                2.0 * (a_c * u0.dot(u1) - r2 * v0 * v1),
                a_c * u0.dot(u0) - r2 * v0 * v0,
                &mut roots,
            );
            for t in roots {
                if !(t > t_lo && t < t_hi) {
                    continue;
                }
                // The foot of the perpendicular from M, λ along P → x(t), must be in (0, 1).
                let y = y0 + t * d;
                let lambda = pv.dot(y) / y.dot(y);
                if lambda > 0.0 && lambda < 1.0 {
                    out.push(t);
                }
            }
        }
    }
}

/// Real roots of `a t² + b t + c = 0` without cancellation; NaN where there are none.
fn solve_quadratic(a: f64, b: f64, c: f64, roots: &mut [f64; 2]) {
    *roots = [f64::NAN; 2];
    let scale = a.abs().max(b.abs()).max(c.abs());
    if scale.is_nan() || scale <= 0.0 || !scale.is_finite() {
        return;
    }
    if a.abs() <= 1e-14 * scale {
        if b != 0.0 {
            roots[0] = -c / b;
        }
        return;
    }
    let disc = b * b - 4.0 * a * c;
    if disc <= 0.0 {
        return;
    }
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    roots[0] = q / a;
    roots[1] = if q != 0.0 { c / q } else { f64::NAN };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tangency_of_directional_light() {
        // Primary ray along x at height 0, light straight up (+y); unit sphere at (0, 3, 0):
        // the vertical secondary rays touch it at x = ±1.
        let mut out = Vec::new();
        let light = LightKind::Directional { to_light: DVec3::Y };
        tangencies(
            DVec3::new(-5.0, 0.0, 0.0),
            DVec3::X,
            &light,
            DVec3::new(0.0, 3.0, 0.0),
            1.0,
            0.0,
            10.0,
            &mut out,
        );
        out.sort_by(f64::total_cmp);
        assert_eq!(out.len(), 2);
        assert!((out[0] - 4.0).abs() < 1e-12 && (out[1] - 6.0).abs() < 1e-12, "{out:?}");
    }

    #[test]
    fn tangency_of_point_light() {
        // Light at (0, 4, 0), unit sphere at (0, 2, 0): tangent lines from the light meet
        // y = 0 at |x| = 4 tan(asin(1/2)) = 4/√3.
        let mut out = Vec::new();
        let light = LightKind::Point {
            position: DVec3::new(0.0, 4.0, 0.0),
        };
        tangencies(
            DVec3::new(-5.0, 0.0, 0.0),
            DVec3::X,
            &light,
            DVec3::new(0.0, 2.0, 0.0),
            1.0,
            0.0,
            10.0,
            &mut out,
        );
        out.sort_by(f64::total_cmp);
        let x = 4.0 / 3f64.sqrt();
        assert_eq!(out.len(), 2, "{out:?}");
        assert!(
            (out[0] - (5.0 - x)).abs() < 1e-12 && (out[1] - (5.0 + x)).abs() < 1e-12,
            "{out:?}"
        );
    }
}
