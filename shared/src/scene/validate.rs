//! Validation of a scene's fields: finite values, the representable range of lengths
//! (MODEL.md §5, docs/MODEL.md §9.5), and errors that name the field to fix.

use super::*;

/// The representable range of lengths (MODEL.md §5, docs/MODEL.md §9.5): every length
/// and every squared length stays a normal f64, so that scaling a scene by a power of
/// two is exact. Radii and the camera's `look_at − eye` must be at least `MIN_LENGTH`;
/// coordinates, radii and view heights at most `MAX_LENGTH` in magnitude.
pub const MIN_LENGTH: f64 = 1.491_668_146_240_041_3e-154; // 2^-511
pub const MAX_LENGTH: f64 = 6.703_903_964_971_299e153; // 2^511
/// The largest ratio of the scene's largest length to its smallest radius (or to
/// `|look_at − eye|`): `2^500`, so that both fit the range together once the renderer
/// works in units of the scene's size.
pub const MAX_LENGTH_RATIO: f64 = 3.273_390_607_896_142e150; // 2^500

/// `|v|` without overflow or underflow of the squares.
fn length3(v: &[f64; 3]) -> f64 {
    let m = v.iter().fold(0.0f64, |a, x| a.max(x.abs()));
    if m == 0.0 || !m.is_finite() {
        return m;
    }
    let w = v.map(|x| x / m);
    m * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt()
}

fn in_range3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.abs() <= MAX_LENGTH)
}

/// The scene's lengths against the range the renderer keeps exact (docs/MODEL.md §9.5):
/// the smallest radius and `|look_at − eye|` must be within [`MAX_LENGTH_RATIO`] of the
/// largest length (of the camera, the point lights and the particles). Accumulated
/// particle by particle, so that a scene streamed past (the coordinator's scan) is
/// checked exactly as one loaded whole; the error names the particle.
pub struct LengthRange {
    largest: f64,
    smallest: Option<(u64, f64)>,
    count: u64,
}

impl LengthRange {
    pub fn new(camera: &CameraSpec, lights: &[Light]) -> LengthRange {
        let mut m = camera
            .eye
            .iter()
            .chain(&camera.look_at)
            .fold(0.0f64, |a, x| a.max(x.abs()));
        m = m.max(camera.view_height.unwrap_or(0.0));
        for l in lights {
            if let Light::Point { position, .. } = l {
                m = position.iter().fold(m, |a, x| a.max(x.abs()));
            }
        }
        LengthRange {
            largest: m,
            smallest: None,
            count: 0,
        }
    }

    /// Add the next particles, in scene order.
    pub fn add(&mut self, particles: &[Particle]) {
        for p in particles {
            self.largest = p.center.iter().fold(self.largest.max(p.radius), |a, x| a.max(x.abs()));
            if self.smallest.is_none_or(|(_, r)| p.radius < r) {
                self.smallest = Some((self.count, p.radius));
            }
            self.count += 1;
        }
    }

    /// Refuse a scene whose lengths lie too far apart, naming the particle or the field.
    pub fn check(&self, camera: &CameraSpec) -> Result<(), String> {
        let m = self.largest;
        if let Some((i, r)) = self.smallest {
            if m / r > MAX_LENGTH_RATIO {
                return Err(format!(
                    "particle {i}: radius {r:e} is more than 2^500 (3.3e150) times smaller than the scene's largest length {m:e}; lengths that far apart cannot be kept exact together"
                ));
            }
        }
        let f = [
            camera.look_at[0] - camera.eye[0],
            camera.look_at[1] - camera.eye[1],
            camera.look_at[2] - camera.eye[2],
        ];
        if m / length3(&f) > MAX_LENGTH_RATIO {
            return Err(format!(
                "[camera] look_at - eye is {:e} long, more than 2^500 times smaller than the scene's largest length {m:e}",
                length3(&f)
            ));
        }
        Ok(())
    }
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

pub(super) fn validate_image(im: &ImageSpec) -> Result<(), String> {
    if im.width == 0 || im.height == 0 {
        return Err(format!(
            "[image] width and height must be >= 1, got {} x {}",
            im.width, im.height
        ));
    }
    if !(1..=64).contains(&im.samples_per_axis) {
        return Err(format!(
            "[image] samples_per_axis must be in 1..=64, got {}",
            im.samples_per_axis
        ));
    }
    validate_color("[image] background", &im.background)
}

pub(crate) fn validate_camera(c: &CameraSpec) -> Result<(), String> {
    for (name, v) in [("eye", &c.eye), ("look_at", &c.look_at), ("up", &c.up)] {
        if !finite3(v) {
            return Err(format!("[camera] {name} must be finite, got {v:?}"));
        }
    }
    for (name, v) in [("eye", &c.eye), ("look_at", &c.look_at)] {
        if !in_range3(v) {
            return Err(format!(
                "[camera] {name} {v:?} is outside the representable range: every coordinate must be at most {MAX_LENGTH:e} (2^511) in magnitude"
            ));
        }
    }
    let f = [
        c.look_at[0] - c.eye[0],
        c.look_at[1] - c.eye[1],
        c.look_at[2] - c.eye[2],
    ];
    // Lengths and the cross product on vectors scaled to unit size: no square under-
    // or overflows, whatever the units.
    let fl = length3(&f);
    if fl == 0.0 {
        return Err("[camera] look_at must differ from eye".into());
    }
    if fl < MIN_LENGTH {
        return Err(format!(
            "[camera] look_at - eye is {fl:e} long, below the representable range ({MIN_LENGTH:e}, 2^-511: its square must be a normal f64)"
        ));
    }
    let ul = length3(&c.up);
    if ul == 0.0 {
        return Err(format!("[camera] up {:?} must be non-zero", c.up));
    }
    let (f, u) = (f.map(|x| x / fl), c.up.map(|x| x / ul));
    let cross = [
        f[1] * u[2] - f[2] * u[1],
        f[2] * u[0] - f[0] * u[2],
        f[0] * u[1] - f[1] * u[0],
    ];
    let cl = length3(&cross);
    if !(cl > 1e-12) {
        return Err(format!(
            "[camera] up {u:?} must be non-zero and not parallel to look_at - eye"
        ));
    }
    match c.projection {
        Projection::Perspective => {
            if !(c.fov_y_deg > 0.0 && c.fov_y_deg < 180.0) {
                return Err(format!("[camera] fov_y_deg must be in (0, 180), got {}", c.fov_y_deg));
            }
        }
        Projection::Orthographic => match c.view_height {
            Some(h) if h.is_finite() && (MIN_LENGTH..=MAX_LENGTH).contains(&h) => {}
            Some(h) if h.is_finite() && h > 0.0 => {
                return Err(format!(
                    "[camera] view_height {h:e} is outside the representable range [{MIN_LENGTH:e}, {MAX_LENGTH:e}] (2^-511 to 2^511)"
                ))
            }
            Some(h) => return Err(format!("[camera] view_height must be finite and > 0, got {h}")),
            None => {
                return Err(
                    "[camera] projection = \"orthographic\" needs view_height (world-space image height)".into(),
                )
            }
        },
    }
    Ok(())
}

/// The largest colour, light intensity or background channel. The image is stored as
/// f32 (at most 3.4e38), and every pixel's radiance and bound are sums of these inputs
/// (docs/MODEL.md §5, §9): below 1e30 both fit with room to spare, where 1e308 made an
/// image of infinities with an infinite bound.
pub const MAX_RADIANCE: f64 = 1e30;

fn validate_color(name: &str, c: &[f64; 3]) -> Result<(), String> {
    if !finite3(c) || c.iter().any(|&x| x < 0.0) {
        return Err(format!("{name} must be finite and >= 0 in every channel, got {c:?}"));
    }
    if c.iter().any(|&x| x > MAX_RADIANCE) {
        return Err(format!(
            "{name} {c:?} is too large: every channel must be at most {MAX_RADIANCE:e}, since the image is stored as f32; scale the colours and intensities down together (the image scales with them)"
        ));
    }
    Ok(())
}

pub(super) fn validate_light(l: &Light) -> Result<Light, String> {
    match l {
        Light::Directional { direction, intensity } => {
            validate_color("intensity", intensity)?;
            let n = (direction[0] * direction[0] + direction[1] * direction[1] + direction[2] * direction[2]).sqrt();
            if !finite3(direction) || !(n > 0.0) || !n.is_finite() {
                return Err(format!("direction must be finite and non-zero, got {direction:?}"));
            }
            Ok(Light::Directional {
                direction: [direction[0] / n, direction[1] / n, direction[2] / n],
                intensity: *intensity,
            })
        }
        Light::Point { position, intensity } => {
            validate_color("intensity", intensity)?;
            if !finite3(position) {
                return Err(format!("position must be finite, got {position:?}"));
            }
            if !in_range3(position) {
                return Err(format!(
                    "position {position:?} is outside the representable range: every coordinate must be at most {MAX_LENGTH:e} (2^511) in magnitude"
                ));
            }
            Ok(l.clone())
        }
    }
}

/// Check one particle's values; the message names the field. Used by every format.
pub fn validate_particle(p: &Particle) -> Result<(), String> {
    if !finite3(&p.center) {
        return Err(format!("center must be finite, got {:?}", p.center));
    }
    if !(p.radius > 0.0 && p.radius.is_finite()) {
        return Err(format!("radius must be finite and > 0, got {}", p.radius));
    }
    if !in_range3(&p.center) {
        return Err(format!(
            "center {:?} is outside the representable range: every coordinate must be at most {MAX_LENGTH:e} (2^511) in magnitude",
            p.center
        ));
    }
    if !(MIN_LENGTH..=MAX_LENGTH).contains(&p.radius) {
        return Err(format!(
            "radius {:e} is outside the representable range [{MIN_LENGTH:e}, {MAX_LENGTH:e}] (2^-511 to 2^511: its square must be a normal f64)",
            p.radius
        ));
    }
    validate_color("color", &p.color)?;
    if !(0.0..=1.0).contains(&p.opacity) {
        return Err(format!("opacity must be in [0, 1], got {}", p.opacity));
    }
    Ok(())
}

pub(super) fn validate_render(r: &RenderSpec) -> Result<(), String> {
    if let Some(n) = r.quadrature_nodes {
        if !(1..=1024).contains(&n) {
            return Err(format!("[render] quadrature_nodes must be in 1..=1024, got {n}"));
        }
    }
    if let Some(t) = r.tolerance {
        if !(1e-12..1.0).contains(&t) {
            return Err(format!("[render] tolerance must be in [1e-12, 1), got {t}"));
        }
    }
    Ok(())
}
