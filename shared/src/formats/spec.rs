//! The `[[particles]]` table of a scene: which file, which frame, and the defaults and
//! per-type overrides for what the file does not give (docs/FORMATS.md).

use super::*;

/// A `[[particles]]` table: one particle set read from a file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ParticleSetSpec {
    /// `file`: path, required; relative paths start at the scene file's folder.
    pub file: PathBuf,
    /// `format`: string, optional: `"xyz"`, `"lammps-dump"`, `"pdb"`, `"csv"`, `"ply"` or
    /// `"mmpld"` (see [`Format::from_name`] for the aliases). Default: inferred from the
    /// extension, else from the first bytes of the file.
    #[serde(default)]
    pub format: Option<String>,
    /// `radius`: float `> 0`, world units, optional. Radius for particles that get none
    /// from the file, `[particles.types]` or the element table. Limitations: a particle
    /// with no radius from anywhere is an error.
    #[serde(default)]
    pub radius: Option<f64>,
    /// `color`: `[r, g, b]`, linear RGB, each `>= 0`, default `[1, 1, 1]`.
    #[serde(default, deserialize_with = "crate::scene::fixed::optional")]
    pub color: Option<[f64; 3]>,
    /// `opacity`: float in `[0, 1]`, default 1. `Θ_max` for particles whose file gives no
    /// alpha or opacity.
    #[serde(default)]
    pub opacity: Option<f64>,
    /// `frame`: integer `>= 0`, default 0. Which frame of a multi-frame file (XYZ, LAMMPS,
    /// PDB `MODEL`s, MMPLD); an error for single-frame formats unless 0.
    #[serde(default)]
    pub frame: Option<usize>,
    /// `color_by`: string, optional. Colour every particle by this numeric column of the
    /// file (a LAMMPS dump column such as `c_pe` or `vx`, an extended-XYZ property such
    /// as `energy` or `force[2]`, a CSV column, a PLY vertex property, or `intensity` for
    /// MMPLD lists with intensity colours) through `colormap`. Wins over every other
    /// source of colour. Limitations: a column the file lacks is an error that lists the
    /// columns it has (`kugel info` lists them too); PDB files offer none.
    #[serde(default)]
    pub color_by: Option<String>,
    /// `colormap`: string, default `"viridis"`. One of the names in
    /// [`crate::colormap::Colormap`]: `viridis`, `magma`, `inferno`, `plasma`, `cividis`,
    /// `turbo`, the diverging `rd-bu`, `spectral`, `br-bg`, `pu-or`, and `greys`. Maps are
    /// defined in sRGB and decoded to linear RGB.
    #[serde(default)]
    pub colormap: Option<String>,
    /// `color_range`: `[lo, hi]`, finite, `lo <= hi`, optional. The values that get the
    /// map's two ends; values outside get the end colours. Default: the data's range
    /// (over all frames rendered, for `kugel render --frames`), printed by `kugel render`.
    #[serde(default, deserialize_with = "crate::scene::fixed::optional")]
    pub color_range: Option<[f64; 2]>,
    /// `opacity_by`: string, optional. Set `Θ_max` of every particle from this numeric
    /// column by the linear transfer `Θ = (v − lo) / (hi − lo)` clamped to `[0, 1]`
    /// (`opacity_range`). Wins over every other source of opacity.
    #[serde(default)]
    pub opacity_by: Option<String>,
    /// `opacity_range`: `[lo, hi]`, finite, `lo <= hi`, optional. `lo` maps to `Θ = 0`,
    /// `hi` to `Θ = 1`. Default: the data's range, as for `color_range`.
    #[serde(default, deserialize_with = "crate::scene::fixed::optional")]
    pub opacity_range: Option<[f64; 2]>,
    /// `[particles.types]`: per type or element overrides, keyed by the file's type
    /// string exactly as written (`1`, `O`, `Fe`).
    #[serde(default)]
    pub types: BTreeMap<String, TypeOverride>,
    /// Not a scene field: where `frame` starts in the file, when an animation knows it
    /// ([`describe`] finds it), so that reading frame 99 does not walk frames 0 to 98.
    /// Only used if its `index` is `frame`; particles are the same either way.
    #[serde(skip)]
    pub seek: Option<FrameSeek>,
}

/// Where one frame of a text trajectory (LAMMPS dump, XYZ) starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct FrameSeek {
    /// The frame's index in the file.
    pub index: usize,
    /// Byte offset of the frame's first line.
    pub byte: usize,
    /// That line's number (1-based), for error messages.
    pub line: u64,
}

impl FrameSeek {
    /// The starting point for reading frame `frame`: this seek if it is that frame's.
    pub(crate) fn for_frame(seek: Option<FrameSeek>, frame: usize, len: usize) -> FrameSeek {
        match seek {
            Some(s) if s.index == frame && s.byte <= len => s,
            _ => FrameSeek {
                index: 0,
                byte: 0,
                line: 1,
            },
        }
    }
}

impl ParticleSetSpec {
    /// The columns `color_by` and `opacity_by` name, in that order.
    pub fn attribute_columns(&self) -> [Option<&str>; 2] {
        [self.color_by.as_deref(), self.opacity_by.as_deref()]
    }
}

/// Per-type values in `[particles.types]`; each overrides the element table and the
/// set's defaults, and is overridden by the file's per-particle value.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TypeOverride {
    /// `radius`: float `> 0`, world units.
    #[serde(default)]
    pub radius: Option<f64>,
    /// `color`: `[r, g, b]`, linear RGB, each `>= 0`.
    #[serde(default, deserialize_with = "crate::scene::fixed::optional")]
    pub color: Option<[f64; 3]>,
    /// `opacity`: float in `[0, 1]`.
    #[serde(default)]
    pub opacity: Option<f64>,
}
