//! Camera paths: the `[camera]` table with keyframes (`[[camera.key]]`) or an orbit
//! (`[camera.orbit]`), evaluated to one [`CameraSpec`] per frame (MODEL.md §7 then makes
//! the rays of that frame exactly as for a still camera).
//!
//! Keys are interpolated between consecutive keys `i`, `i+1` (frames `f_i < f_{i+1}`,
//! `Δ = f_{i+1} − f_i`, `u = (f − f_i) / Δ`):
//!
//! - `eye` and `look_at` by Catmull–Rom (cubic Hermite with the Catmull–Rom tangents for
//!   unevenly spaced keys, `m_i = (p_{i+1} − p_{i−1}) / (f_{i+1} − f_{i−1})`, one-sided
//!   at the first and last key): `p(u) = h00 p_i + h10 Δ m_i + h01 p_{i+1} + h11 Δ m_{i+1}`
//!   with `h00 = 2u³ − 3u² + 1`, `h10 = u³ − 2u² + u`, `h01 = −2u³ + 3u²`, `h11 = u³ − u²`;
//! - `up` by spherical linear interpolation of the keys' unit `up` vectors, so it turns
//!   the short way and never flips; keys whose `up`s are opposite are an error;
//! - `fov_y_deg` and `view_height` linearly.
//!
//! At a key's frame the key's values are returned unchanged (the path passes through its
//! keys exactly); before the first key and after the last the end keys hold. An orbit
//! puts the eye at `center + radius (cos θ e₁ + sin θ e₂)` with
//! `θ = start_deg + frame · degrees_per_frame` (degrees), where `e₁, e₂` span the plane
//! normal to `axis` (`e₂ = axis × e₁`, so positive degrees turn counter-clockwise seen
//! from the tip of `axis`); it looks at `center` with `up = axis`.
//!
//! Every frame's camera is validated like a still `[camera]`; an error names the frame.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::scene::{fixed, CameraSpec, Projection};

/// The `[camera]` table as written: a still camera, keyframes or an orbit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraTable {
    #[serde(default)]
    pub projection: Projection,
    /// Required for a still camera; not allowed with `[[camera.key]]`; with an orbit,
    /// optional: the eye's direction from `center` sets where the orbit starts.
    #[serde(default, deserialize_with = "fixed::optional")]
    pub eye: Option<[f64; 3]>,
    /// Required for a still camera; not allowed with keys or an orbit.
    #[serde(default, deserialize_with = "fixed::optional")]
    pub look_at: Option<[f64; 3]>,
    #[serde(default, deserialize_with = "fixed::optional")]
    pub up: Option<[f64; 3]>,
    #[serde(default)]
    pub fov_y_deg: Option<f64>,
    #[serde(default)]
    pub view_height: Option<f64>,
    /// `[[camera.key]]` tables.
    #[serde(default)]
    pub key: Vec<CameraKey>,
    /// `[camera.orbit]`.
    #[serde(default)]
    pub orbit: Option<Orbit>,
}

/// A `[[camera.key]]` table: where the camera is at one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraKey {
    /// `frame`: integer `>= 0`, required; keys in strictly increasing frame order.
    pub frame: u64,
    /// `eye`: `[x, y, z]`, required. World units.
    #[serde(deserialize_with = "fixed::exact")]
    pub eye: [f64; 3],
    /// `look_at`: `[x, y, z]`, required; `!= eye`.
    #[serde(deserialize_with = "fixed::exact")]
    pub look_at: [f64; 3],
    /// `up`: `[x, y, z]`, default: `[camera] up`, else `[0, 1, 0]`.
    #[serde(default, deserialize_with = "fixed::optional")]
    pub up: Option<[f64; 3]>,
    /// `fov_y_deg`: default: `[camera] fov_y_deg`, else 30.
    #[serde(default)]
    pub fov_y_deg: Option<f64>,
    /// `view_height`: orthographic only; default: `[camera] view_height`.
    #[serde(default)]
    pub view_height: Option<f64>,
}

/// The `[camera.orbit]` table: the eye circles `center` around `axis`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Orbit {
    /// `center` (or `centre`): `[x, y, z]`, required. The point circled and looked at.
    #[serde(alias = "centre", deserialize_with = "fixed::exact")]
    pub center: [f64; 3],
    /// `axis`: `[x, y, z]`, default `[0, 1, 0]`, non-zero. Also the camera's `up`.
    #[serde(default, deserialize_with = "fixed::optional")]
    pub axis: Option<[f64; 3]>,
    /// `radius`: float `> 0`, required. Distance of the eye from the axis through `center`.
    pub radius: f64,
    /// `degrees_per_frame`: float, required, finite. The turn per frame.
    pub degrees_per_frame: f64,
    /// `start_deg`: float, default 0. The angle at frame 0, from `e₁`.
    #[serde(default)]
    pub start_deg: f64,
}

/// A camera that moves: keys or an orbit, with the still fields they share.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraPath {
    base: CameraSpec,
    motion: Motion,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
enum Motion {
    Keys(Vec<CameraSpec>, Vec<u64>),
    Orbit {
        center: [f64; 3],
        axis: [f64; 3],
        e1: [f64; 3],
        e2: [f64; 3],
        radius: f64,
        degrees_per_frame: f64,
        start_deg: f64,
    },
}

impl CameraTable {
    /// The still camera, or the path and its camera at frame 0. `validate` checks one
    /// still camera and returns a message naming the field.
    pub fn resolve(
        &self,
        validate: impl Fn(&CameraSpec) -> Result<(), String>,
    ) -> Result<(CameraSpec, Option<CameraPath>), String> {
        let up = self.up.unwrap_or([0.0, 1.0, 0.0]);
        let fov = self.fov_y_deg.unwrap_or(30.0);
        let still = |eye, look_at| CameraSpec {
            projection: self.projection,
            eye,
            look_at,
            up,
            fov_y_deg: fov,
            view_height: self.view_height,
        };
        if !self.key.is_empty() && self.orbit.is_some() {
            return Err("[camera] has both [[camera.key]] and [camera.orbit]: give one".into());
        }
        if !self.key.is_empty() {
            if self.eye.is_some() || self.look_at.is_some() {
                return Err("[camera] eye and look_at come from the [[camera.key]] tables when there are keys: remove them from [camera]".into());
            }
            let mut specs: Vec<CameraSpec> = Vec::with_capacity(self.key.len());
            let mut frames = Vec::with_capacity(self.key.len());
            for (i, k) in self.key.iter().enumerate() {
                if let Some(&prev) = frames.last() {
                    if k.frame <= prev {
                        return Err(format!(
                            "[[camera.key]] {i}: frame {} must be greater than the previous key's frame {prev}",
                            k.frame
                        ));
                    }
                }
                let spec = CameraSpec {
                    projection: self.projection,
                    eye: k.eye,
                    look_at: k.look_at,
                    up: k.up.unwrap_or(up),
                    fov_y_deg: k.fov_y_deg.unwrap_or(fov),
                    view_height: k.view_height.or(self.view_height),
                };
                validate(&spec).map_err(|m| format!("[[camera.key]] {i} (frame {}): {m}", k.frame))?;
                if let Some(prev) = specs.last() {
                    let (a, b) = (unit(prev.up), unit(spec.up));
                    if a.dot(b) < -1.0 + 1e-12 {
                        return Err(format!(
                            "[[camera.key]] {i} (frame {}): up is opposite to the previous key's up; the turn between them is ambiguous, add a key in between",
                            k.frame
                        ));
                    }
                }
                specs.push(spec);
                frames.push(k.frame);
            }
            let path = CameraPath {
                base: specs[0].clone(),
                motion: Motion::Keys(specs, frames),
            };
            let first = path.at(0);
            return Ok((first, Some(path)));
        }
        if let Some(o) = &self.orbit {
            if self.look_at.is_some() {
                return Err("[camera] look_at is the orbit's center with [camera.orbit]: remove it".into());
            }
            let axis = o.axis.unwrap_or([0.0, 1.0, 0.0]);
            let a = DVec3::from(axis);
            if !a.is_finite() || a.length() == 0.0 {
                return Err(format!("[camera.orbit] axis must be finite and non-zero, got {axis:?}"));
            }
            if !DVec3::from(o.center).is_finite() {
                return Err(format!("[camera.orbit] center must be finite, got {:?}", o.center));
            }
            if !(o.radius > 0.0 && o.radius.is_finite()) {
                return Err(format!(
                    "[camera.orbit] radius must be finite and > 0, got {}",
                    o.radius
                ));
            }
            if !o.degrees_per_frame.is_finite() || !o.start_deg.is_finite() {
                return Err("[camera.orbit] degrees_per_frame and start_deg must be finite".into());
            }
            let a = a.normalize();
            // e₁: towards [camera] eye if given, else the world axis least aligned with `axis`.
            let towards = match self.eye {
                Some(eye) => DVec3::from(eye) - DVec3::from(o.center),
                None => {
                    let m = a.abs();
                    if m.x <= m.y && m.x <= m.z {
                        DVec3::X
                    } else if m.y <= m.z {
                        DVec3::Y
                    } else {
                        DVec3::Z
                    }
                }
            };
            let e1 = towards - a * towards.dot(a);
            if !(e1.length() > 1e-12 * towards.length().max(1.0)) || !e1.is_finite() {
                return Err("[camera] eye must not lie on the orbit's axis through center".into());
            }
            let e1 = e1.normalize();
            let e2 = a.cross(e1);
            let path = CameraPath {
                base: still(o.center, o.center),
                motion: Motion::Orbit {
                    center: o.center,
                    axis: a.to_array(),
                    e1: e1.to_array(),
                    e2: e2.to_array(),
                    radius: o.radius,
                    degrees_per_frame: o.degrees_per_frame,
                    start_deg: o.start_deg,
                },
            };
            let first = path.at(0);
            validate(&first).map_err(|m| format!("[camera.orbit] at frame 0: {m}"))?;
            return Ok((first, Some(path)));
        }
        match (self.eye, self.look_at) {
            (Some(eye), Some(look_at)) => Ok((still(eye, look_at), None)),
            _ => Err("[camera] needs eye and look_at (or [[camera.key]] tables, or [camera.orbit])".into()),
        }
    }
}

fn unit(v: [f64; 3]) -> DVec3 {
    DVec3::from(v).normalize()
}

impl CameraPath {
    /// The last key's frame (keys), or `None` (an orbit has no end).
    pub fn last_key_frame(&self) -> Option<u64> {
        match &self.motion {
            Motion::Keys(_, frames) => frames.last().copied(),
            Motion::Orbit { .. } => None,
        }
    }

    /// Frames for one full turn of an orbit: `ceil(360 / |degrees_per_frame|)`.
    pub fn turn_frames(&self) -> Option<u64> {
        match &self.motion {
            Motion::Orbit { degrees_per_frame, .. } if *degrees_per_frame != 0.0 => {
                Some((360.0 / degrees_per_frame.abs()).ceil().min(1e9) as u64)
            }
            _ => None,
        }
    }

    /// The camera at `frame` (not validated; see the module doc).
    pub fn at(&self, frame: u64) -> CameraSpec {
        match &self.motion {
            Motion::Keys(keys, frames) => keys_at(keys, frames, frame),
            Motion::Orbit {
                center,
                axis,
                e1,
                e2,
                radius,
                degrees_per_frame,
                start_deg,
            } => {
                let theta = (start_deg + frame as f64 * degrees_per_frame).to_radians();
                let (s, c) = (libm::sin(theta), libm::cos(theta));
                let eye = DVec3::from(*center) + *radius * (c * DVec3::from(*e1) + s * DVec3::from(*e2));
                CameraSpec {
                    eye: eye.to_array(),
                    look_at: *center,
                    up: *axis,
                    ..self.base.clone()
                }
            }
        }
    }
}

fn keys_at(keys: &[CameraSpec], frames: &[u64], frame: u64) -> CameraSpec {
    // Hold the ends; return a key itself at its frame (exact pass-through).
    if frame <= frames[0] {
        return keys[0].clone();
    }
    let last = frames.len() - 1;
    if frame >= frames[last] {
        return keys[last].clone();
    }
    let i = frames.partition_point(|&f| f <= frame) - 1;
    if frames[i] == frame {
        return keys[i].clone();
    }
    let f = |k: usize| frames[k] as f64;
    let delta = f(i + 1) - f(i);
    let u = (frame as f64 - f(i)) / delta;
    let (u2, u3) = (u * u, u * u * u);
    let (h00, h10, h01, h11) = (
        2.0 * u3 - 3.0 * u2 + 1.0,
        u3 - 2.0 * u2 + u,
        -2.0 * u3 + 3.0 * u2,
        u3 - u2,
    );
    // Catmull–Rom tangent at key k, in world units per frame.
    let tangent = |k: usize, p: &dyn Fn(usize) -> DVec3| {
        let (a, b) = (k.saturating_sub(1), (k + 1).min(last));
        (p(b) - p(a)) / (f(b) - f(a))
    };
    let hermite = |p: &dyn Fn(usize) -> DVec3| {
        h00 * p(i) + h10 * delta * tangent(i, p) + h01 * p(i + 1) + h11 * delta * tangent(i + 1, p)
    };
    let eye = hermite(&|k| DVec3::from(keys[k].eye));
    let look_at = hermite(&|k| DVec3::from(keys[k].look_at));
    let up = slerp(unit(keys[i].up), unit(keys[i + 1].up), u);
    let lerp = |a: f64, b: f64| a + (b - a) * u;
    CameraSpec {
        projection: keys[i].projection,
        eye: eye.to_array(),
        look_at: look_at.to_array(),
        up: up.to_array(),
        fov_y_deg: lerp(keys[i].fov_y_deg, keys[i + 1].fov_y_deg),
        view_height: match (keys[i].view_height, keys[i + 1].view_height) {
            (Some(a), Some(b)) => Some(lerp(a, b)),
            (a, b) => a.or(b),
        },
    }
}

/// Spherical linear interpolation of unit vectors `a`, `b` (not opposite).
fn slerp(a: DVec3, b: DVec3, u: f64) -> DVec3 {
    let cos = a.dot(b).clamp(-1.0, 1.0);
    let omega = libm::acos(cos);
    if omega < 1e-9 {
        return (a + (b - a) * u).normalize();
    }
    let s = libm::sin(omega);
    (libm::sin((1.0 - u) * omega) / s) * a + (libm::sin(u * omega) / s) * b
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> CameraTable {
        toml::from_str(text).unwrap()
    }

    fn ok(_: &CameraSpec) -> Result<(), String> {
        Ok(())
    }

    const KEYS: &str = r#"
        fov_y_deg = 40
        [[key]]
        frame = 0
        eye = [0, 0, 10]
        look_at = [0, 0, 0]
        [[key]]
        frame = 10
        eye = [10, 0, 0]
        look_at = [0, 1, 0]
        up = [0, 0, 1]
        fov_y_deg = 20
        [[key]]
        frame = 25
        eye = [0, 5, -10]
        look_at = [0, 0, 0]
    "#;

    #[test]
    fn keys_are_passed_exactly() {
        let t = table(KEYS);
        let (first, path) = t.resolve(ok).unwrap();
        let path = path.unwrap();
        assert_eq!(first.eye, [0.0, 0.0, 10.0]);
        for (i, k) in t.key.iter().enumerate() {
            let c = path.at(k.frame);
            assert_eq!((c.eye, c.look_at), (k.eye, k.look_at), "key {i}");
        }
        assert_eq!(path.at(10).fov_y_deg, 20.0);
        assert_eq!(path.at(10).up, [0.0, 0.0, 1.0]);
        // Ends hold.
        assert_eq!(path.at(100).eye, [0.0, 5.0, -10.0]);
        assert_eq!(path.last_key_frame(), Some(25));
    }

    #[test]
    fn interpolation_is_smooth_and_up_turns_without_flipping() {
        let (_, path) = table(KEYS).resolve(ok).unwrap();
        let path = path.unwrap();
        let mut prev_up = DVec3::from(path.at(0).up);
        let mut prev_eye = DVec3::from(path.at(0).eye);
        for f in 1..=25 {
            let c = path.at(f);
            let up = DVec3::from(c.up);
            assert!((up.length() - 1.0).abs() < 1e-12);
            // Up turns by a small angle per frame (no flip), the eye moves continuously.
            assert!(up.dot(prev_up) > 0.9, "frame {f}");
            let eye = DVec3::from(c.eye);
            assert!((eye - prev_eye).length() < 3.0, "frame {f}");
            prev_up = up;
            prev_eye = eye;
        }
        // The fov is linear between keys 0 (40) and 1 (20).
        assert!((path.at(5).fov_y_deg - 30.0).abs() < 1e-12);
    }

    #[test]
    fn orbit_circles_the_center() {
        let t = table(
            "fov_y_deg = 35\n[orbit]\ncentre = [1, 2, 3]\naxis = [0, 0, 2]\nradius = 5\ndegrees_per_frame = 90\n",
        );
        let (first, path) = t.resolve(ok).unwrap();
        let path = path.unwrap();
        assert_eq!(first.look_at, [1.0, 2.0, 3.0]);
        assert_eq!(path.turn_frames(), Some(4));
        for f in 0..8 {
            let c = path.at(f);
            let d = DVec3::from(c.eye) - DVec3::from([1.0, 2.0, 3.0]);
            assert!((d.length() - 5.0).abs() < 1e-12 && d.z.abs() < 1e-12, "{f}: {d}");
            assert_eq!(c.up, [0.0, 0.0, 1.0]);
            assert_eq!(c.fov_y_deg, 35.0);
        }
        // A quarter turn counter-clockwise about +z: e₁ = x, so frame 1 is at +y.
        let d = DVec3::from(path.at(1).eye) - DVec3::from([1.0, 2.0, 3.0]);
        assert!((d - DVec3::new(0.0, 5.0, 0.0)).length() < 1e-12, "{d}");
    }

    #[test]
    fn bad_paths_name_the_fix() {
        for (text, want) in [
            ("[[key]]\nframe = 3\neye = [0,0,1]\nlook_at = [0,0,0]\n[[key]]\nframe = 3\neye = [0,0,2]\nlook_at = [0,0,0]\n", "greater than"),
            ("eye = [0,0,1]\n[[key]]\nframe = 0\neye = [0,0,1]\nlook_at = [0,0,0]\n", "remove them"),
            ("[[key]]\nframe = 0\neye = [0,0,1]\nlook_at = [0,0,0]\n[[key]]\nframe = 5\neye = [0,0,2]\nlook_at = [0,0,0]\nup = [0,-1,0]\n", "opposite"),
            ("[orbit]\ncenter = [0,0,0]\nradius = 0\ndegrees_per_frame = 1\n", "radius"),
            ("[orbit]\ncenter = [0,0,0]\naxis = [0,0,0]\nradius = 1\ndegrees_per_frame = 1\n", "axis"),
            ("up = [0,1,0]\n", "needs eye and look_at"),
        ] {
            let e = table(text).resolve(ok).unwrap_err();
            assert!(e.contains(want), "{text}: {e}");
        }
    }
}
