//! Colour maps for `color_by`: a scalar per particle becomes a linear-RGB colour `C`.
//!
//! The maps are the published definitions as the `colorgrad` crate ships them (viridis,
//! magma, inferno, plasma, cividis, turbo, and the diverging ColorBrewer maps); none are
//! typed in here. They are defined in sRGB, the space their authors made perceptually
//! uniform, while a particle's colour `C` is linear RGB (MODEL.md §1), so every sample
//! is decoded with the sRGB transfer function of IEC 61966-2-1:
//!
//! `c_lin = c / 12.92` for `c <= 0.04045`, else `((c + 0.055) / 1.055)^2.4`.
//!
//! A value `v` with range `[lo, hi]` maps to `t = (v − lo) / (hi − lo)` clamped to
//! `[0, 1]` (values outside the range get the end colours); a zero-width range maps
//! every value to `t = 0`. Everything here is a pure function of its inputs, so colours
//! are the same on every machine (the crate works in IEEE f32; the decode uses `libm`).

use std::fmt;

use colorgrad::Gradient;
use serde::{Deserialize, Serialize};

/// A named colour map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Colormap {
    /// Perceptually uniform, dark blue to yellow (matplotlib's default).
    #[default]
    Viridis,
    /// Perceptually uniform, black to light yellow through purple and orange.
    Magma,
    /// Perceptually uniform, black to pale yellow through red.
    Inferno,
    /// Perceptually uniform, blue to yellow through magenta.
    Plasma,
    /// Perceptually uniform and readable with colour-vision deficiency, blue to yellow.
    Cividis,
    /// Google's improved rainbow: high contrast, not perceptually uniform.
    Turbo,
    /// Diverging red – white – blue (ColorBrewer RdBu), for signed data around a centre.
    RdBu,
    /// Diverging ColorBrewer Spectral: red – yellow – blue.
    Spectral,
    /// Diverging ColorBrewer BrBG: brown – white – blue-green.
    BrBg,
    /// Diverging ColorBrewer PuOr: orange – white – purple.
    PuOr,
    /// Sequential white to black.
    Greys,
}

impl Colormap {
    pub const ALL: [Colormap; 11] = [
        Colormap::Viridis,
        Colormap::Magma,
        Colormap::Inferno,
        Colormap::Plasma,
        Colormap::Cividis,
        Colormap::Turbo,
        Colormap::RdBu,
        Colormap::Spectral,
        Colormap::BrBg,
        Colormap::PuOr,
        Colormap::Greys,
    ];

    /// The name as written in `colormap = "..."`.
    pub fn name(self) -> &'static str {
        match self {
            Colormap::Viridis => "viridis",
            Colormap::Magma => "magma",
            Colormap::Inferno => "inferno",
            Colormap::Plasma => "plasma",
            Colormap::Cividis => "cividis",
            Colormap::Turbo => "turbo",
            Colormap::RdBu => "rd-bu",
            Colormap::Spectral => "spectral",
            Colormap::BrBg => "br-bg",
            Colormap::PuOr => "pu-or",
            Colormap::Greys => "greys",
        }
    }

    /// Parse a `colormap` value (case-insensitive; `rdbu` and `rd_bu` as well as `rd-bu`).
    pub fn from_name(name: &str) -> Option<Colormap> {
        let want: String = name
            .chars()
            .filter(|c| !matches!(c, '-' | '_'))
            .flat_map(char::to_lowercase)
            .collect();
        Colormap::ALL.into_iter().find(|m| m.name().replace('-', "") == want)
    }

    /// The list of names, for error messages.
    pub fn names() -> String {
        Colormap::ALL.map(|m| format!("\"{}\"", m.name())).join(", ")
    }

    fn gradient(self) -> Box<dyn Gradient + Send + Sync> {
        use colorgrad::preset;
        match self {
            Colormap::Viridis => Box::new(preset::viridis()),
            Colormap::Magma => Box::new(preset::magma()),
            Colormap::Inferno => Box::new(preset::inferno()),
            Colormap::Plasma => Box::new(preset::plasma()),
            Colormap::Cividis => Box::new(preset::cividis()),
            Colormap::Turbo => Box::new(preset::turbo()),
            Colormap::RdBu => Box::new(preset::rd_bu()),
            Colormap::Spectral => Box::new(preset::spectral()),
            Colormap::BrBg => Box::new(preset::br_bg()),
            Colormap::PuOr => Box::new(preset::pu_or()),
            Colormap::Greys => Box::new(preset::greys()),
        }
    }
}

impl fmt::Display for Colormap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Decode one sRGB-encoded channel in `[0, 1]` to linear light (IEC 61966-2-1).
pub fn srgb_to_linear(c: f64) -> f64 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        libm::pow((c + 0.055) / 1.055, 2.4)
    }
}

/// The normalised position `t ∈ [0, 1]` of `v` in `[lo, hi]`, clamped; 0 if `hi == lo`.
pub fn normalise(v: f64, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        ((v - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// A colour map ready to sample: the crate's gradient, built once.
pub struct Sampler {
    pub map: Colormap,
    g: Box<dyn Gradient + Send + Sync>,
}

impl fmt::Debug for Sampler {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Sampler").field("map", &self.map).finish()
    }
}

impl Sampler {
    pub fn new(map: Colormap) -> Sampler {
        Sampler { map, g: map.gradient() }
    }

    /// The linear-RGB colour at `t ∈ [0, 1]` (clamped; NaN gives the low end).
    pub fn at(&self, t: f64) -> [f64; 3] {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        let c = self.g.at(t as f32);
        [c.r, c.g, c.b].map(|x| srgb_to_linear((x as f64).clamp(0.0, 1.0)))
    }

    /// The map's sRGB colour at `t` as 8-bit values (for colour bars).
    pub fn srgb8(&self, t: f64) -> [u8; 3] {
        let c = self.g.at(t.clamp(0.0, 1.0) as f32);
        [c.r, c.g, c.b].map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_decode_matches_the_standard() {
        assert_eq!(srgb_to_linear(0.0), 0.0);
        assert!((srgb_to_linear(1.0) - 1.0).abs() < 1e-15);
        // Mid grey 0.5 (sRGB) is 0.2140 linear; the linear segment meets the curve at 0.04045.
        assert!((srgb_to_linear(0.5) - 0.214_041_140_482_232_54).abs() < 1e-12);
        assert!((srgb_to_linear(0.04045) - 0.04045 / 12.92).abs() < 1e-15);
    }

    #[test]
    fn viridis_ends_are_the_published_colours() {
        // viridis starts at #440154 and ends at #fee825 (the stops colorgrad ships).
        let lut = Sampler::new(Colormap::Viridis);
        let dec = |hex: [u8; 3]| hex.map(|b| srgb_to_linear(b as f64 / 255.0));
        for (got, want) in [
            (lut.at(0.0), dec([0x44, 0x01, 0x54])),
            (lut.at(1.0), dec([0xfe, 0xe8, 0x25])),
        ] {
            for c in 0..3 {
                assert!((got[c] - want[c]).abs() < 1e-6, "{got:?} vs {want:?}");
            }
        }
        assert_eq!(lut.srgb8(0.0), [0x44, 0x01, 0x54]);
    }

    #[test]
    fn every_map_clamps_outside_the_unit_interval() {
        for m in Colormap::ALL {
            let s = Sampler::new(m);
            assert_eq!(s.at(-3.0), s.at(0.0), "{m}");
            assert_eq!(s.at(7.0), s.at(1.0), "{m}");
            assert_eq!(s.at(f64::NAN), s.at(0.0), "{m}");
            assert!(s.at(0.5).iter().all(|c| (0.0..=1.0).contains(c)), "{m}");
        }
    }

    #[test]
    fn names_round_trip() {
        for m in Colormap::ALL {
            assert_eq!(Colormap::from_name(m.name()), Some(m));
        }
        assert_eq!(Colormap::from_name("RdBu"), Some(Colormap::RdBu));
        assert_eq!(Colormap::from_name("rd_bu"), Some(Colormap::RdBu));
        assert_eq!(Colormap::from_name("jet"), None);
    }

    #[test]
    fn normalise_clamps_and_handles_a_point_range() {
        assert_eq!(normalise(5.0, 0.0, 10.0), 0.5);
        assert_eq!(normalise(-5.0, 0.0, 10.0), 0.0);
        assert_eq!(normalise(50.0, 0.0, 10.0), 1.0);
        assert_eq!(normalise(3.0, 3.0, 3.0), 0.0);
    }
}
