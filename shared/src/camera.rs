//! The camera: primary rays for the fixed sample grid of MODEL.md §7.

use glam::DVec3;

use crate::scene::{CameraSpec, ImageSpec, Projection};

/// A ray `x(t) = origin + t · dir`, `|dir| = 1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: DVec3,
    pub dir: DVec3,
}

/// The camera frame, precomputed once per scene.
#[derive(Clone, Debug)]
pub struct Camera {
    projection: Projection,
    eye: DVec3,
    /// Forward `f`, right `r`, up `u` (MODEL.md §7).
    f: DVec3,
    r: DVec3,
    u: DVec3,
    /// Half extents `w`, `h` of the image plane at unit distance (perspective) or in
    /// world units (orthographic).
    half_w: f64,
    half_h: f64,
    width: f64,
    height: f64,
    samples_per_axis: u32,
    /// The eye's share of [`Camera::origin_uncertainty`] and
    /// [`Camera::direction_uncertainty`]: the same for every ray of the camera.
    eye_sideways: f64,
    kappa: f64,
}

impl Camera {
    /// Build the frame. The spec is assumed validated ([`crate::scene`]).
    pub fn new(spec: &CameraSpec, image: &ImageSpec) -> Camera {
        let eye = DVec3::from(spec.eye);
        let f = (DVec3::from(spec.look_at) - eye).normalize();
        let r = f.cross(DVec3::from(spec.up)).normalize();
        let u = r.cross(f);
        let half_h = match spec.projection {
            Projection::Perspective => libm::tan(spec.fov_y_deg.to_radians() / 2.0),
            Projection::Orthographic => spec.view_height.unwrap_or(1.0) / 2.0,
        };
        let half_w = half_h * image.width as f64 / image.height as f64;
        // Every orthographic ray runs along f: the parts of the eye's and of f's rounding
        // across it (docs/MODEL.md §9.1). Perspective rays start at the eye itself.
        let roundoff = crate::geometry::U;
        let (eye_sideways, kappa) = match spec.projection {
            Projection::Perspective => (0.0, 8.0 * roundoff),
            Projection::Orthographic => {
                // origin = eye + p_x r + p_y u: two products and two sums per
                // coordinate (2u of each term's size), in the Euclidean norm (√3 times
                // the largest coordinate's); only the part across the ray counts
                // (`sideways_bound`): an eye far out on the view axis moves the ray
                // along itself. f's coordinates are each within 2u|f_c| of the real
                // ones (one difference, the common factor 1/|v| along f itself, one
                // product), so only their parts across the ray count too, which
                // vanish on an axis.
                let e = eye.abs();
                (
                    4.0 * roundoff * sideways_bound(e, f).min(e.max_element()),
                    (4.0 * roundoff * sideways_bound(f.abs(), f)).min(8.0 * roundoff),
                )
            }
        };
        Camera {
            projection: spec.projection,
            eye,
            f,
            r,
            u,
            half_w,
            half_h,
            width: image.width as f64,
            height: image.height as f64,
            samples_per_axis: image.samples_per_axis,
            eye_sideways,
            kappa,
        }
    }

    /// Perspective or orthographic.
    pub fn projection(&self) -> Projection {
        self.projection
    }

    /// Samples per axis `s`: a pixel is the mean of `s²` samples.
    pub fn samples_per_axis(&self) -> u32 {
        self.samples_per_axis
    }

    /// The primary ray of sample `(a, b)` of pixel `(i, j)` (MODEL.md §7).
    pub fn sample_ray(&self, i: u32, j: u32, a: u32, b: u32) -> Ray {
        let s = self.samples_per_axis as f64;
        let x = i as f64 + (a as f64 + 0.5) / s;
        let y = j as f64 + (b as f64 + 0.5) / s;
        self.ray_at(x, y)
    }

    /// The primary ray through image coordinates `(x, y)` (pixels, from the top left).
    pub fn ray_at(&self, x: f64, y: f64) -> Ray {
        let px = (2.0 * x / self.width - 1.0) * self.half_w;
        let py = (1.0 - 2.0 * y / self.height) * self.half_h;
        match self.projection {
            Projection::Perspective => Ray {
                origin: self.eye,
                dir: (self.f + px * self.r + py * self.u).normalize(),
            },
            Projection::Orthographic => Ray {
                origin: self.eye + px * self.r + py * self.u,
                dir: self.f,
            },
        }
    }
}

impl Camera {
    /// A bound on how far the computed primary ray `ray` may lie from the real one of
    /// MODEL.md §7 near its origin, sideways (docs/MODEL.md §9.1): the rounding of the
    /// origin (`eye + p_x r + p_y u`) and of the frame. The direction's rounding, which
    /// grows with the distance, is [`Camera::direction_uncertainty`].
    pub fn origin_uncertainty(&self, ray: &Ray) -> f64 {
        match self.projection {
            Projection::Perspective => 0.0,
            // The eye's part (`Camera::new`), and the offsets' and the frame's (r, u
            // carry a few u of their own: normalize, cross).
            Projection::Orthographic => {
                self.eye_sideways + 16.0 * crate::geometry::U * (ray.origin - self.eye).abs().max_element()
            }
        }
    }

    /// A bound on how far sideways the computed direction of a primary ray takes it
    /// from the real one, per unit of distance (docs/MODEL.md §9.1). Generically `8u`:
    /// the normalization's and the frame's rounding. An orthographic ray's direction is
    /// the forward axis `f`, and only the parts of its rounding across the ray count:
    /// `min(8u, 4u·Σ_c |f_c|·s_c)` (`sideways_bound`), which vanishes on an axis.
    pub fn direction_uncertainty(&self) -> f64 {
        self.kappa
    }
}

/// `Σ_c e_c·s_c`, rounded up: a bound on how far sideways of `dir` an error vector of
/// coordinates at most `e_c` (`e ≥ 0`) reaches, since `|P e| ≤ Σ_c e_c |P x̂_c|` (triangle
/// inequality) with `P = I − d̂d̂ᵀ` the projection across the ray. `s_c = |P x̂_c|` is the
/// length of axis `c` across the ray, `√((d_a² + d_b²)/|d|²)` over the other two
/// coordinates `a`, `b`: sums of squares with a relative rounding of a few u and no
/// cancellation, so an axis along the ray counts exactly 0.
pub fn sideways_bound(e: DVec3, dir: DVec3) -> f64 {
    let u = crate::geometry::U;
    let q = dir * dir;
    let n2 = q.x + q.y + q.z;
    let s = |a: f64, b: f64| ((a + b) / n2).sqrt();
    (e.x * s(q.y, q.z) + e.y * s(q.x, q.z) + e.z * s(q.x, q.y)) * (1.0 + 16.0 * u)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(projection: Projection) -> (CameraSpec, ImageSpec) {
        (
            CameraSpec {
                projection,
                eye: [0.0, 0.0, 10.0],
                look_at: [0.0, 0.0, 0.0],
                up: [0.0, 1.0, 0.0],
                fov_y_deg: 90.0,
                view_height: Some(4.0),
            },
            ImageSpec {
                width: 4,
                height: 2,
                samples_per_axis: 1,
                background: [0.0; 3],
            },
        )
    }

    #[test]
    fn centre_of_image_looks_at_target() {
        let (c, im) = spec(Projection::Perspective);
        let cam = Camera::new(&c, &im);
        let ray = cam.ray_at(2.0, 1.0);
        assert!((ray.dir - DVec3::new(0.0, 0.0, -1.0)).length() < 1e-15);
    }

    #[test]
    fn top_left_corner_is_up_and_left() {
        let (c, im) = spec(Projection::Perspective);
        let cam = Camera::new(&c, &im);
        // fov 90°: h = 1, w = 2 at the corner (0, 0): direction ∝ (-2, 1, -1).
        let ray = cam.ray_at(0.0, 0.0);
        assert!((ray.dir - DVec3::new(-2.0, 1.0, -1.0).normalize()).length() < 1e-15);
    }

    #[test]
    fn orthographic_offsets_the_origin() {
        let (c, im) = spec(Projection::Orthographic);
        let cam = Camera::new(&c, &im);
        let ray = cam.ray_at(4.0, 2.0);
        // Bottom right: p_x = w = 4, p_y = -h = -2.
        assert_eq!(ray.dir, DVec3::new(0.0, 0.0, -1.0));
        assert!((ray.origin - DVec3::new(4.0, -2.0, 10.0)).length() < 1e-15);
    }

    #[test]
    fn sideways_bound_is_zero_along_an_axis_and_covers_every_error_vector() {
        // Along the ray: nothing across it.
        assert_eq!(sideways_bound(DVec3::new(0.0, 0.0, 3e6), DVec3::NEG_Z), 0.0);
        assert_eq!(
            sideways_bound(DVec3::new(1.0, 0.0, 0.0), DVec3::NEG_Z),
            1.0 + 16.0 * crate::geometry::U
        );
        // Every corner of the error box, for directions all over the sphere: the part
        // across the ray, computed directly, never exceeds the bound.
        let mut unit = crate::lightgrid::tests::lcg(0x2545_f491_4f6c_dd1d);
        let mut next = move || unit() * 2.0 - 1.0;
        for _ in 0..2000 {
            let d = DVec3::new(next(), next(), next()).normalize();
            let e = DVec3::new(next().abs(), next().abs(), next().abs());
            let bound = sideways_bound(e, d);
            for corner in 0..8 {
                let sign = |k: u32| if corner & (1 << k) == 0 { 1.0 } else { -1.0 };
                let v = DVec3::new(sign(0) * e.x, sign(1) * e.y, sign(2) * e.z);
                let across = (v - v.dot(d) * d).length();
                assert!(across <= bound, "d {d:?} e {e:?}: {across:e} > {bound:e}");
            }
            // And it is never looser than the three coordinates' sum.
            assert!(bound <= (e.x + e.y + e.z) * (1.0 + 16.0 * crate::geometry::U));
        }
    }
}
