//! Where a particle's radius, colour and opacity come from.
//!
//! Precedence, first match wins, per value:
//!
//! 1. the file's per-particle value (a `radius` column, colour columns, alpha);
//! 2. `[particles.types]` for the particle's type string, exactly as written;
//! 3. the element table ([`super::elements`]), if the format is atomistic and the type
//!    is an element symbol (radius and colour only);
//! 4. the set's defaults (`radius`, `color`, `opacity` in `[[particles]]`);
//! 5. built in: colour [`DEFAULT_COLOR`], opacity [`DEFAULT_OPACITY`]. There is no built-in
//!    radius: a particle without one is an error that names what to add.
//!
//! An atomistic type that is neither an element symbol nor in `[particles.types]` is an
//! error (unknown element) when the particle would need the table for its radius or
//! colour; with a radius and colour from elsewhere it is not needed and not an error.

use std::collections::HashMap;
use std::path::Path;

use super::{elements, FormatError, Location, ParticleSetSpec};
use crate::scene::{validate_particle, Particle};

/// Colour of particles with none from anywhere else: white, linear RGB.
pub const DEFAULT_COLOR: [f64; 3] = [1.0, 1.0, 1.0];
/// Opacity `Θ_max` of particles with none from anywhere else.
pub const DEFAULT_OPACITY: f64 = 1.0;

/// Check the `[[particles]]` table's own values before reading the file.
pub(crate) fn validate_spec(spec: &ParticleSetSpec, path: &Path) -> Result<(), FormatError> {
    let bad = |message: String| FormatError::Spec {
        path: path.to_owned(),
        message,
    };
    let check = |what: &str, r: Option<f64>, c: Option<[f64; 3]>, o: Option<f64>| -> Result<(), FormatError> {
        if let Some(r) = r {
            if !(r > 0.0 && r.is_finite()) {
                return Err(bad(format!("{what}radius must be finite and > 0, got {r}")));
            }
        }
        if let Some(c) = c {
            if c.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
                return Err(bad(format!(
                    "{what}color must be finite and >= 0 in every channel, got {c:?}"
                )));
            }
        }
        if let Some(o) = o {
            if !(0.0..=1.0).contains(&o) {
                return Err(bad(format!("{what}opacity must be in [0, 1], got {o}")));
            }
        }
        Ok(())
    };
    check("", spec.radius, spec.color, spec.opacity)?;
    for (name, t) in &spec.types {
        check(&format!("types.{name}: "), t.radius, t.color, t.opacity)?;
    }
    Ok(())
}

/// The values a particle of one type gets when the file gives none (steps 2 to 5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct TypeDefaults {
    pub radius: Option<f64>,
    pub color: Option<[f64; 3]>,
    pub opacity: f64,
    /// The type is atomistic, not an element symbol and not in `[particles.types]`.
    pub unknown_element: bool,
}

/// What a file says about one particle; `None` where it says nothing.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct FileValues {
    pub radius: Option<f64>,
    pub color: Option<[f64; 3]>,
    pub opacity: Option<f64>,
}

/// The precedence rules for one set read from one file.
pub(crate) struct Resolver<'a> {
    pub path: &'a Path,
    spec: &'a ParticleSetSpec,
    atomistic: bool,
    untyped: TypeDefaults,
}

impl<'a> Resolver<'a> {
    /// `atomistic`: the format's types are element symbols (XYZ species, PDB elements,
    /// a LAMMPS `element` column), so step 3 applies.
    pub fn new(path: &'a Path, spec: &'a ParticleSetSpec, atomistic: bool) -> Resolver<'a> {
        let untyped = TypeDefaults {
            radius: spec.radius,
            color: spec.color,
            opacity: spec.opacity.unwrap_or(DEFAULT_OPACITY),
            unknown_element: false,
        };
        Resolver {
            path,
            spec,
            atomistic,
            untyped,
        }
    }

    /// Defaults for particles without a type.
    pub fn untyped(&self) -> TypeDefaults {
        self.untyped
    }

    /// Defaults for particles of type `name` (steps 2 to 5).
    pub fn for_type(&self, name: &str) -> TypeDefaults {
        let over = self.spec.types.get(name);
        let element = if self.atomistic { elements::lookup(name) } else { None };
        TypeDefaults {
            radius: over
                .and_then(|o| o.radius)
                .or(element.map(|e| e.vdw_radius))
                .or(self.spec.radius),
            color: over
                .and_then(|o| o.color)
                .or(element.map(|e| e.color_linear()))
                .or(self.spec.color),
            opacity: over
                .and_then(|o| o.opacity)
                .or(self.spec.opacity)
                .unwrap_or(DEFAULT_OPACITY),
            unknown_element: self.atomistic && element.is_none() && over.is_none(),
        }
    }

    /// Defaults for an MMPLD list: `[particles.types]` for `name` (the list's index), then
    /// the list's own global values from the file, then the set's defaults.
    pub fn for_list(&self, name: &str, list: FileValues) -> TypeDefaults {
        let over = self.spec.types.get(name);
        TypeDefaults {
            radius: over.and_then(|o| o.radius).or(list.radius).or(self.spec.radius),
            color: over.and_then(|o| o.color).or(list.color).or(self.spec.color),
            opacity: over
                .and_then(|o| o.opacity)
                .or(list.opacity)
                .or(self.spec.opacity)
                .unwrap_or(DEFAULT_OPACITY),
            unknown_element: false,
        }
    }

    /// Combine the file's values with the type's defaults, and validate the particle.
    /// `type_name` only feeds the error messages.
    pub fn finish(
        &self,
        center: [f64; 3],
        file: FileValues,
        d: &TypeDefaults,
        type_name: Option<&str>,
        at: Location,
    ) -> Result<Particle, FormatError> {
        let unknown = |what: &str| {
            let t = type_name.unwrap_or("?");
            FormatError::MissingValue {
                path: self.path.to_owned(),
                at,
                message: format!(
                    "unknown element \"{t}\" (not in the element table) and no {what} for it: add `\"{t}\" = {{ radius = ..., color = [r, g, b] }}` under [particles.types], or `{what} = ...` to the [[particles]] table"
                ),
            }
        };
        let radius = match file.radius.or(d.radius) {
            Some(r) => r,
            None if d.unknown_element => return Err(unknown("radius")),
            None => {
                let per_type = match type_name {
                    Some(t) => format!(", `\"{t}\" = {{ radius = ... }}` under [particles.types]"),
                    None => String::new(),
                };
                return Err(FormatError::MissingValue {
                    path: self.path.to_owned(),
                    at,
                    message: format!("particle has no radius: add a radius column to the file{per_type}, or `radius = ...` to the [[particles]] table"),
                });
            }
        };
        let color = match file.color.or(d.color) {
            Some(c) => c,
            None if d.unknown_element => return Err(unknown("color")),
            None => DEFAULT_COLOR,
        };
        let p = Particle {
            center,
            radius,
            color,
            opacity: file.opacity.unwrap_or(d.opacity),
        };
        validate_particle(&p).map_err(|message| FormatError::InvalidParticle {
            path: self.path.to_owned(),
            at,
            message,
        })?;
        Ok(p)
    }
}

/// Per-thread memo of [`Resolver::for_type`], keyed by the type's bytes, so the hot loop
/// does one hash lookup per particle and no allocation. Never iterated.
#[derive(Default)]
pub(crate) struct TypeCache {
    map: HashMap<Box<[u8]>, TypeDefaults>,
}

impl TypeCache {
    pub fn get(&mut self, resolver: &Resolver<'_>, name: &[u8]) -> TypeDefaults {
        if let Some(d) = self.map.get(name) {
            return *d;
        }
        let d = resolver.for_type(&String::from_utf8_lossy(name));
        self.map.insert(name.into(), d);
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::test_util::spec;
    use crate::formats::TypeOverride;

    fn set() -> ParticleSetSpec {
        let mut s = spec(Path::new("f"));
        s.radius = Some(0.5);
        s.color = Some([0.2, 0.2, 0.2]);
        s.opacity = Some(0.3);
        s.types.insert(
            "O".into(),
            TypeOverride {
                radius: Some(9.0),
                color: None,
                opacity: Some(0.9),
            },
        );
        s
    }

    #[test]
    fn file_beats_types_beats_elements_beats_defaults() {
        let s = set();
        let r = Resolver::new(Path::new("f"), &s, true);
        let at = Location::Line(1);
        // O: radius and opacity from [particles.types], colour from the element table.
        let d = r.for_type("O");
        let p = r.finish([0.0; 3], FileValues::default(), &d, Some("O"), at).unwrap();
        assert_eq!(p.radius, 9.0);
        assert_eq!(p.opacity, 0.9);
        assert_eq!(p.color, elements::lookup("O").unwrap().color_linear());
        // The file's radius wins over everything.
        let file = FileValues {
            radius: Some(2.0),
            color: Some([1.0, 0.0, 0.0]),
            opacity: Some(0.1),
        };
        let p = r.finish([0.0; 3], file, &d, Some("O"), at).unwrap();
        assert_eq!((p.radius, p.color, p.opacity), (2.0, [1.0, 0.0, 0.0], 0.1));
        // C: radius from the element table, opacity from the set.
        let p = r
            .finish([0.0; 3], FileValues::default(), &r.for_type("C"), Some("C"), at)
            .unwrap();
        assert_eq!(p.radius, elements::lookup("C").unwrap().vdw_radius);
        assert_eq!(p.opacity, 0.3);
        // Not atomistic: the element table is not consulted.
        let r = Resolver::new(Path::new("f"), &s, false);
        let p = r
            .finish([0.0; 3], FileValues::default(), &r.for_type("C"), Some("C"), at)
            .unwrap();
        assert_eq!((p.radius, p.color), (0.5, [0.2, 0.2, 0.2]));
    }

    #[test]
    fn no_radius_names_the_fix() {
        let s = spec(Path::new("f"));
        let r = Resolver::new(Path::new("run.dump"), &s, false);
        let e = r
            .finish(
                [0.0; 3],
                FileValues::default(),
                &r.for_type("2"),
                Some("2"),
                Location::Line(10),
            )
            .unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("run.dump") && m.contains("line 10") && m.contains("radius"),
            "{m}"
        );
        let r = Resolver::new(Path::new("a.xyz"), &s, true);
        let e = r
            .finish(
                [0.0; 3],
                FileValues::default(),
                &r.for_type("Qq"),
                Some("Qq"),
                Location::Line(3),
            )
            .unwrap_err();
        assert!(e.to_string().contains("unknown element \"Qq\""), "{e}");
    }

    #[test]
    fn invalid_values_are_rejected() {
        let s = spec(Path::new("f"));
        let r = Resolver::new(Path::new("f"), &s, false);
        let file = FileValues {
            radius: Some(-1.0),
            ..FileValues::default()
        };
        let e = r
            .finish([0.0; 3], file, &r.untyped(), None, Location::Byte(7))
            .unwrap_err();
        assert!(
            matches!(
                e,
                FormatError::InvalidParticle {
                    at: Location::Byte(7),
                    ..
                }
            ),
            "{e}"
        );
        let e = r.finish(
            [f64::NAN, 0.0, 0.0],
            FileValues {
                radius: Some(1.0),
                ..FileValues::default()
            },
            &r.untyped(),
            None,
            Location::Byte(7),
        );
        assert!(e.is_err());
        let mut bad = spec(Path::new("f"));
        bad.opacity = Some(2.0);
        assert!(matches!(
            validate_spec(&bad, Path::new("f")),
            Err(FormatError::Spec { .. })
        ));
    }
}
