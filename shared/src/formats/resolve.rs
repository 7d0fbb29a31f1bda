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
use std::sync::atomic::{AtomicI64, Ordering};

use super::{elements, FormatError, Location, ParticleSetSpec, Source};
use crate::colormap::{normalise, Colormap, Sampler};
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
    colormap(spec, path)?;
    for (field, by, range) in [
        ("color", &spec.color_by, spec.color_range),
        ("opacity", &spec.opacity_by, spec.opacity_range),
    ] {
        if let Some([lo, hi]) = range {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(bad(format!(
                    "{field}_range must be two finite numbers [lo, hi] with lo <= hi, got [{lo}, {hi}]"
                )));
            }
            if by.is_none() {
                return Err(bad(format!(
                    "{field}_range needs {field}_by = \"column\" (the column it applies to)"
                )));
            }
        }
        if by.as_deref().is_some_and(|c| c.trim().is_empty()) {
            return Err(bad(format!("{field}_by must name a column, got an empty string")));
        }
    }
    if spec.colormap.is_some() && spec.color_by.is_none() {
        return Err(bad(
            "colormap needs color_by = \"column\" (the column to colour by)".into()
        ));
    }
    Ok(())
}

/// The set's colour map (default viridis); an unknown name is an error listing the maps.
pub(crate) fn colormap(spec: &ParticleSetSpec, path: &Path) -> Result<Colormap, FormatError> {
    match &spec.colormap {
        None => Ok(Colormap::default()),
        Some(name) => Colormap::from_name(name).ok_or_else(|| FormatError::Spec {
            path: path.to_owned(),
            message: format!("unknown colormap \"{name}\"; expected one of {}", Colormap::names()),
        }),
    }
}

/// The data's range of the `color_by` and `opacity_by` columns (slots 0 and 1), gathered
/// while a file is read; order-independent, so parallel parsing gives the same range.
#[derive(Debug)]
pub struct RangeProbe {
    min: [AtomicI64; 2],
    max: [AtomicI64; 2],
}

/// A total order on finite f64 as i64 (the IEEE bits, negatives flipped), so that atomic
/// integer min/max compute the floating-point min/max.
fn ordered(v: f64) -> i64 {
    let b = v.to_bits() as i64;
    b ^ (((b >> 63) as u64) >> 1) as i64
}

fn unordered(k: i64) -> f64 {
    f64::from_bits((k ^ (((k >> 63) as u64) >> 1) as i64) as u64)
}

impl Default for RangeProbe {
    fn default() -> Self {
        RangeProbe {
            min: [AtomicI64::new(i64::MAX), AtomicI64::new(i64::MAX)],
            max: [AtomicI64::new(i64::MIN), AtomicI64::new(i64::MIN)],
        }
    }
}

impl RangeProbe {
    fn record(&self, slot: usize, v: f64) {
        let k = ordered(v);
        // Read first: after the first few particles the extremes rarely move, and a
        // shared cache line that is only read costs nothing across threads.
        if k < self.min[slot].load(Ordering::Relaxed) {
            self.min[slot].fetch_min(k, Ordering::Relaxed);
        }
        if k > self.max[slot].load(Ordering::Relaxed) {
            self.max[slot].fetch_max(k, Ordering::Relaxed);
        }
    }

    /// `[min, max]` of the values recorded in `slot`, or `None` if there were none.
    pub fn range(&self, slot: usize) -> Option<[f64; 2]> {
        let (lo, hi) = (
            self.min[slot].load(Ordering::Relaxed),
            self.max[slot].load(Ordering::Relaxed),
        );
        (lo <= hi).then(|| [unordered(lo), unordered(hi)])
    }
}

/// `color_by` and `opacity_by` as the resolver applies them.
struct Transfer {
    color: Option<(Sampler, [f64; 2])>,
    opacity: Option<[f64; 2]>,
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
    /// The values of the `color_by` and `opacity_by` columns.
    pub attr: [Option<f64>; 2],
}

/// The precedence rules for one set read from one file.
pub(crate) struct Resolver<'a> {
    pub path: &'a Path,
    spec: &'a ParticleSetSpec,
    atomistic: bool,
    untyped: TypeDefaults,
    transfer: Transfer,
    probe: Option<&'a RangeProbe>,
}

impl<'a> Resolver<'a> {
    /// `atomistic`: the format's types are element symbols (XYZ species, PDB elements,
    /// a LAMMPS `element` column), so step 3 applies. `src` says whether this read only
    /// gathers the attribute columns' range ([`RangeProbe`]).
    pub fn new(src: &Source<'a>, path: &'a Path, spec: &'a ParticleSetSpec, atomistic: bool) -> Resolver<'a> {
        let untyped = TypeDefaults {
            radius: spec.radius,
            color: spec.color,
            opacity: spec.opacity.unwrap_or(DEFAULT_OPACITY),
            unknown_element: false,
        };
        // The spec was validated (validate_spec), so the map name is known. While
        // probing the range is not known yet: any range serves, the colours are discarded.
        let map = spec
            .colormap
            .as_deref()
            .and_then(Colormap::from_name)
            .unwrap_or_default();
        let transfer = Transfer {
            color: spec
                .color_by
                .as_ref()
                .map(|_| (Sampler::new(map), spec.color_range.unwrap_or([0.0, 1.0]))),
            opacity: spec
                .opacity_by
                .as_ref()
                .map(|_| spec.opacity_range.unwrap_or([0.0, 1.0])),
        };
        Resolver {
            path,
            spec,
            atomistic,
            untyped,
            transfer,
            probe: src.probe,
        }
    }

    /// The value of attribute `slot` (0 `color_by`, 1 `opacity_by`) of one particle:
    /// present and finite, else an error naming the column.
    fn attribute(&self, file: &FileValues, slot: usize, at: Location) -> Result<f64, FormatError> {
        let (field, column) = match slot {
            0 => ("color_by", self.spec.color_by.as_deref()),
            _ => ("opacity_by", self.spec.opacity_by.as_deref()),
        };
        let column = column.unwrap_or("?");
        let v = file.attr[slot].ok_or_else(|| FormatError::MissingValue {
            path: self.path.to_owned(),
            at,
            message: format!("particle has no value for {field} = \"{column}\""),
        })?;
        if !v.is_finite() {
            return Err(FormatError::InvalidParticle {
                path: self.path.to_owned(),
                at,
                message: format!("{field} = \"{column}\": value {v} is not finite"),
            });
        }
        if let Some(p) = self.probe {
            p.record(slot, v);
        }
        Ok(v)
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
        let color = match (&self.transfer.color, file.color.or(d.color)) {
            // color_by wins over every other colour (MODEL.md §1: C is linear RGB).
            (Some((map, [lo, hi])), _) => map.at(normalise(self.attribute(&file, 0, at)?, *lo, *hi)),
            (None, Some(c)) => c,
            (None, None) if d.unknown_element => return Err(unknown("color")),
            (None, None) => DEFAULT_COLOR,
        };
        let opacity = match self.transfer.opacity {
            // The linear transfer Θ = (v − lo) / (hi − lo), clamped to [0, 1].
            Some([lo, hi]) => normalise(self.attribute(&file, 1, at)?, lo, hi),
            None => file.opacity.unwrap_or(d.opacity),
        };
        let p = Particle {
            center,
            radius,
            color,
            opacity,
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
        let r = Resolver::new(&Source::in_memory(b""), Path::new("f"), &s, true);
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
            attr: [None, None],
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
        let r = Resolver::new(&Source::in_memory(b""), Path::new("f"), &s, false);
        let p = r
            .finish([0.0; 3], FileValues::default(), &r.for_type("C"), Some("C"), at)
            .unwrap();
        assert_eq!((p.radius, p.color), (0.5, [0.2, 0.2, 0.2]));
    }

    #[test]
    fn no_radius_names_the_fix() {
        let s = spec(Path::new("f"));
        let r = Resolver::new(&Source::in_memory(b""), Path::new("run.dump"), &s, false);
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
        let r = Resolver::new(&Source::in_memory(b""), Path::new("a.xyz"), &s, true);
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
        let r = Resolver::new(&Source::in_memory(b""), Path::new("f"), &s, false);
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
