//! The element table: van der Waals radii and CPK-style colours for types that are
//! element symbols (XYZ species, PDB elements, a LAMMPS `element` column).
//!
//! Radii are van der Waals radii in ångström, from, in order of preference:
//!
//! - A. Bondi, "van der Waals Volumes and Radii", J. Phys. Chem. 68 (1964) 441–451,
//!   doi:10.1021/j100785a001 (the radii most molecular viewers use: H 1.20, C 1.70,
//!   N 1.55, O 1.52, ...);
//! - M. Mantina, A. C. Chamberlin, R. Valero, C. J. Cramer, D. G. Truhlar, "Consistent van
//!   der Waals Radii for the Whole Main Group", J. Phys. Chem. A 113 (2009) 5806–5812,
//!   doi:10.1021/jp8111556, for the main-group elements Bondi lacks (Be, B, Al, Ca, Ge, Rb,
//!   Sr, Sb, Cs, Ba, Bi, Po, At, Rn);
//! - S. Alvarez, "A cartography of the van der Waals territories", Dalton Trans. 42 (2013)
//!   8617–8636, doi:10.1039/C3DT50599E, for the transition metals Bondi lacks.
//!
//! Each entry records which. Colours are Jmol's CPK scheme (jmol.sourceforge.net/jscolors),
//! given there as sRGB hex and converted here to the linear RGB the renderer works in.
//! The lanthanides after La and the actinides other than U are absent: give them in
//! `[particles.types]`. Radii are in ångström, so a scene of an atomistic file is in
//! ångström too; `[particles.types]` overrides any entry.

/// Which paper an entry's radius comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// Bondi 1964.
    Bondi,
    /// Mantina et al. 2009.
    Mantina,
    /// Alvarez 2013.
    Alvarez,
}

/// One element.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Element {
    /// Atomic number.
    pub z: u8,
    /// Symbol, capitalised as usual (`Cl`).
    pub symbol: &'static str,
    /// Van der Waals radius, ångström.
    pub vdw_radius: f64,
    pub source: Source,
    /// Jmol colour, sRGB `0xRRGGBB`.
    pub srgb: u32,
}

impl Element {
    /// The colour in linear RGB, each channel in `[0, 1]`: the sRGB transfer function
    /// inverted, `c ≤ 0.04045 ? c/12.92 : ((c + 0.055)/1.055)^2.4`.
    pub fn color_linear(&self) -> [f64; 3] {
        let ch = |shift: u32| {
            let c = ((self.srgb >> shift) & 0xff) as f64 / 255.0;
            if c <= 0.04045 {
                c / 12.92
            } else {
                ((c + 0.055) / 1.055).powf(2.4)
            }
        };
        [ch(16), ch(8), ch(0)]
    }
}

/// The table, by atomic number.
#[rustfmt::skip]
pub const ELEMENTS: &[Element] = &[
    Element { z: 1, symbol: "H", vdw_radius: 1.20, source: Source::Bondi, srgb: 0xFFFFFF },
    Element { z: 2, symbol: "He", vdw_radius: 1.40, source: Source::Bondi, srgb: 0xD9FFFF },
    Element { z: 3, symbol: "Li", vdw_radius: 1.82, source: Source::Bondi, srgb: 0xCC80FF },
    Element { z: 4, symbol: "Be", vdw_radius: 1.53, source: Source::Mantina, srgb: 0xC2FF00 },
    Element { z: 5, symbol: "B", vdw_radius: 1.92, source: Source::Mantina, srgb: 0xFFB5B5 },
    Element { z: 6, symbol: "C", vdw_radius: 1.70, source: Source::Bondi, srgb: 0x909090 },
    Element { z: 7, symbol: "N", vdw_radius: 1.55, source: Source::Bondi, srgb: 0x3050F8 },
    Element { z: 8, symbol: "O", vdw_radius: 1.52, source: Source::Bondi, srgb: 0xFF0D0D },
    Element { z: 9, symbol: "F", vdw_radius: 1.47, source: Source::Bondi, srgb: 0x90E050 },
    Element { z: 10, symbol: "Ne", vdw_radius: 1.54, source: Source::Bondi, srgb: 0xB3E3F5 },
    Element { z: 11, symbol: "Na", vdw_radius: 2.27, source: Source::Bondi, srgb: 0xAB5CF2 },
    Element { z: 12, symbol: "Mg", vdw_radius: 1.73, source: Source::Bondi, srgb: 0x8AFF00 },
    Element { z: 13, symbol: "Al", vdw_radius: 1.84, source: Source::Mantina, srgb: 0xBFA6A6 },
    Element { z: 14, symbol: "Si", vdw_radius: 2.10, source: Source::Bondi, srgb: 0xF0C8A0 },
    Element { z: 15, symbol: "P", vdw_radius: 1.80, source: Source::Bondi, srgb: 0xFF8000 },
    Element { z: 16, symbol: "S", vdw_radius: 1.80, source: Source::Bondi, srgb: 0xFFFF30 },
    Element { z: 17, symbol: "Cl", vdw_radius: 1.75, source: Source::Bondi, srgb: 0x1FF01F },
    Element { z: 18, symbol: "Ar", vdw_radius: 1.88, source: Source::Bondi, srgb: 0x80D1E3 },
    Element { z: 19, symbol: "K", vdw_radius: 2.75, source: Source::Bondi, srgb: 0x8F40D4 },
    Element { z: 20, symbol: "Ca", vdw_radius: 2.31, source: Source::Mantina, srgb: 0x3DFF00 },
    Element { z: 21, symbol: "Sc", vdw_radius: 2.58, source: Source::Alvarez, srgb: 0xE6E6E6 },
    Element { z: 22, symbol: "Ti", vdw_radius: 2.46, source: Source::Alvarez, srgb: 0xBFC2C7 },
    Element { z: 23, symbol: "V", vdw_radius: 2.42, source: Source::Alvarez, srgb: 0xA6A6AB },
    Element { z: 24, symbol: "Cr", vdw_radius: 2.45, source: Source::Alvarez, srgb: 0x8A99C7 },
    Element { z: 25, symbol: "Mn", vdw_radius: 2.45, source: Source::Alvarez, srgb: 0x9C7AC7 },
    Element { z: 26, symbol: "Fe", vdw_radius: 2.44, source: Source::Alvarez, srgb: 0xE06633 },
    Element { z: 27, symbol: "Co", vdw_radius: 2.40, source: Source::Alvarez, srgb: 0xF090A0 },
    Element { z: 28, symbol: "Ni", vdw_radius: 1.63, source: Source::Bondi, srgb: 0x50D050 },
    Element { z: 29, symbol: "Cu", vdw_radius: 1.40, source: Source::Bondi, srgb: 0xC88033 },
    Element { z: 30, symbol: "Zn", vdw_radius: 1.39, source: Source::Bondi, srgb: 0x7D80B0 },
    Element { z: 31, symbol: "Ga", vdw_radius: 1.87, source: Source::Bondi, srgb: 0xC28F8F },
    Element { z: 32, symbol: "Ge", vdw_radius: 2.11, source: Source::Mantina, srgb: 0x668F8F },
    Element { z: 33, symbol: "As", vdw_radius: 1.85, source: Source::Bondi, srgb: 0xBD80E3 },
    Element { z: 34, symbol: "Se", vdw_radius: 1.90, source: Source::Bondi, srgb: 0xFFA100 },
    Element { z: 35, symbol: "Br", vdw_radius: 1.85, source: Source::Bondi, srgb: 0xA62929 },
    Element { z: 36, symbol: "Kr", vdw_radius: 2.02, source: Source::Bondi, srgb: 0x5CB8D1 },
    Element { z: 37, symbol: "Rb", vdw_radius: 3.03, source: Source::Mantina, srgb: 0x702EB0 },
    Element { z: 38, symbol: "Sr", vdw_radius: 2.49, source: Source::Mantina, srgb: 0x00FF00 },
    Element { z: 39, symbol: "Y", vdw_radius: 2.75, source: Source::Alvarez, srgb: 0x94FFFF },
    Element { z: 40, symbol: "Zr", vdw_radius: 2.52, source: Source::Alvarez, srgb: 0x94E0E0 },
    Element { z: 41, symbol: "Nb", vdw_radius: 2.56, source: Source::Alvarez, srgb: 0x73C2C9 },
    Element { z: 42, symbol: "Mo", vdw_radius: 2.45, source: Source::Alvarez, srgb: 0x54B5B5 },
    Element { z: 43, symbol: "Tc", vdw_radius: 2.44, source: Source::Alvarez, srgb: 0x3B9E9E },
    Element { z: 44, symbol: "Ru", vdw_radius: 2.46, source: Source::Alvarez, srgb: 0x248F8F },
    Element { z: 45, symbol: "Rh", vdw_radius: 2.44, source: Source::Alvarez, srgb: 0x0A7D8C },
    Element { z: 46, symbol: "Pd", vdw_radius: 1.63, source: Source::Bondi, srgb: 0x006985 },
    Element { z: 47, symbol: "Ag", vdw_radius: 1.72, source: Source::Bondi, srgb: 0xC0C0C0 },
    Element { z: 48, symbol: "Cd", vdw_radius: 1.58, source: Source::Bondi, srgb: 0xFFD98F },
    Element { z: 49, symbol: "In", vdw_radius: 1.93, source: Source::Bondi, srgb: 0xA67573 },
    Element { z: 50, symbol: "Sn", vdw_radius: 2.17, source: Source::Bondi, srgb: 0x668080 },
    Element { z: 51, symbol: "Sb", vdw_radius: 2.06, source: Source::Mantina, srgb: 0x9E63B5 },
    Element { z: 52, symbol: "Te", vdw_radius: 2.06, source: Source::Bondi, srgb: 0xD47A00 },
    Element { z: 53, symbol: "I", vdw_radius: 1.98, source: Source::Bondi, srgb: 0x940094 },
    Element { z: 54, symbol: "Xe", vdw_radius: 2.16, source: Source::Bondi, srgb: 0x429EB0 },
    Element { z: 55, symbol: "Cs", vdw_radius: 3.43, source: Source::Mantina, srgb: 0x57178F },
    Element { z: 56, symbol: "Ba", vdw_radius: 2.68, source: Source::Mantina, srgb: 0x00C900 },
    Element { z: 57, symbol: "La", vdw_radius: 2.98, source: Source::Alvarez, srgb: 0x70D4FF },
    Element { z: 72, symbol: "Hf", vdw_radius: 2.63, source: Source::Alvarez, srgb: 0x4DC2FF },
    Element { z: 73, symbol: "Ta", vdw_radius: 2.53, source: Source::Alvarez, srgb: 0x4DA6FF },
    Element { z: 74, symbol: "W", vdw_radius: 2.57, source: Source::Alvarez, srgb: 0x2194D6 },
    Element { z: 75, symbol: "Re", vdw_radius: 2.49, source: Source::Alvarez, srgb: 0x267DAB },
    Element { z: 76, symbol: "Os", vdw_radius: 2.48, source: Source::Alvarez, srgb: 0x266696 },
    Element { z: 77, symbol: "Ir", vdw_radius: 2.41, source: Source::Alvarez, srgb: 0x175487 },
    Element { z: 78, symbol: "Pt", vdw_radius: 1.72, source: Source::Bondi, srgb: 0xD0D0E0 },
    Element { z: 79, symbol: "Au", vdw_radius: 1.66, source: Source::Bondi, srgb: 0xFFD123 },
    Element { z: 80, symbol: "Hg", vdw_radius: 1.55, source: Source::Bondi, srgb: 0xB8B8D0 },
    Element { z: 81, symbol: "Tl", vdw_radius: 1.96, source: Source::Bondi, srgb: 0xA6544D },
    Element { z: 82, symbol: "Pb", vdw_radius: 2.02, source: Source::Bondi, srgb: 0x575961 },
    Element { z: 83, symbol: "Bi", vdw_radius: 2.07, source: Source::Mantina, srgb: 0x9E4FB5 },
    Element { z: 84, symbol: "Po", vdw_radius: 1.97, source: Source::Mantina, srgb: 0xAB5C00 },
    Element { z: 85, symbol: "At", vdw_radius: 2.02, source: Source::Mantina, srgb: 0x754F45 },
    Element { z: 86, symbol: "Rn", vdw_radius: 2.20, source: Source::Mantina, srgb: 0x428296 },
    Element { z: 92, symbol: "U", vdw_radius: 1.86, source: Source::Bondi, srgb: 0x008FFF },
];

/// Look an element up by symbol, ignoring case (`CL`, `cl` and `Cl` are chlorine), with
/// surrounding whitespace ignored. Anything else (`CA1`, `Xx`, `1`) is `None`.
pub fn lookup(symbol: &str) -> Option<&'static Element> {
    let s = symbol.trim();
    if s.is_empty() || s.len() > 2 {
        return None;
    }
    ELEMENTS.iter().find(|e| e.symbol.eq_ignore_ascii_case(s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_sorted_unique_and_plausible() {
        for w in ELEMENTS.windows(2) {
            assert!(w[0].z < w[1].z, "{} before {}", w[0].symbol, w[1].symbol);
        }
        for e in ELEMENTS {
            assert!((1.0..3.5).contains(&e.vdw_radius), "{}", e.symbol);
            assert!(e.color_linear().iter().all(|c| (0.0..=1.0).contains(c)));
        }
    }

    #[test]
    fn lookup_ignores_case_and_rejects_non_elements() {
        assert_eq!(lookup("CL").unwrap().z, 17);
        assert_eq!(lookup(" o ").unwrap().vdw_radius, 1.52);
        assert_eq!(lookup("C").unwrap().source, Source::Bondi);
        assert!(lookup("Xx").is_none());
        assert!(lookup("1").is_none());
        assert!(lookup("CA1").is_none());
        assert_eq!(lookup("H").unwrap().color_linear(), [1.0, 1.0, 1.0]);
    }
}
