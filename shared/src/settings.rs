//! Render settings: the accuracy presets and the choices that change pixels.
//!
//! A pixel is a function of the scene, these settings and the pixel alone (MODEL.md §8).
//! Settings that only change speed (threads, tile size, BVH preset) are not here.

use serde::{Deserialize, Serialize};

use crate::scene::RenderSpec;

/// The accuracy preset: a normalised error target `|I − I_exact| / L_scale` per channel
/// per sample (MODEL.md §6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Accuracy {
    /// 1e-2: for looking around.
    Preview,
    /// 1e-4: indistinguishable from `reference` in an 8-bit or 16-bit image.
    #[default]
    Default,
    /// 1e-6: the ground truth of MODEL.md §6.
    Reference,
}

impl Accuracy {
    /// The normalised error target of this preset.
    pub fn tolerance(self) -> f64 {
        match self {
            Accuracy::Preview => 1e-2,
            Accuracy::Default => 1e-4,
            Accuracy::Reference => 1e-6,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Accuracy::Preview => "preview",
            Accuracy::Default => "default",
            Accuracy::Reference => "reference",
        }
    }
}

impl std::str::FromStr for Accuracy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "preview" => Ok(Accuracy::Preview),
            "default" => Ok(Accuracy::Default),
            "reference" => Ok(Accuracy::Reference),
            _ => Err(format!("accuracy must be preview, default or reference, got {s:?}")),
        }
    }
}

/// How many of the particles a primary ray crosses use the extended source (MODEL.md §4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum FrontK {
    /// Every particle: the exact model.
    #[default]
    All,
    /// The first `k` particles by chord entry; the rest use the simple source.
    First(u64),
}

impl FrontK {
    /// The number of extended particles as a count; `All` is `usize::MAX`, so that
    /// `First(k)` with `k >=` the number of crossed particles takes the same path and
    /// gives the bit-identical result.
    pub fn count(self) -> usize {
        match self {
            FrontK::All => usize::MAX,
            FrontK::First(k) => usize::try_from(k).unwrap_or(usize::MAX),
        }
    }
}

impl<'de> Deserialize<'de> for FrontKField {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        crate::scene::deserialize_front_k(d).map(FrontKField)
    }
}

/// `front_k` as written in a scene file: `"all"` or an integer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct FrontKField(pub FrontK);

impl std::str::FromStr for FrontK {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "all" {
            return Ok(FrontK::All);
        }
        s.parse::<u64>()
            .map(FrontK::First)
            .map_err(|_| format!("front-k must be \"all\" or an integer >= 0, got {s:?}"))
    }
}

/// The quadrature rule for the primary integral (MODEL.md §6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum QuadratureMethod {
    /// Adaptive Gauss–Kronrod at the accuracy preset's tolerance.
    #[default]
    Auto,
    /// Adaptive Gauss–Kronrod (7/15 points) between break points, to `tolerance`.
    Adaptive,
    /// Fixed `quadrature_nodes`-point Gauss–Legendre between break points.
    Gauss,
    /// The seed's Riemann sum (eq. 13): `quadrature_nodes` equal steps per piece.
    Riemann,
}

impl QuadratureMethod {
    pub fn name(self) -> &'static str {
        match self {
            QuadratureMethod::Auto => "auto",
            QuadratureMethod::Adaptive => "adaptive",
            QuadratureMethod::Gauss => "gauss",
            QuadratureMethod::Riemann => "riemann",
        }
    }
}

impl std::str::FromStr for QuadratureMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(QuadratureMethod::Auto),
            "adaptive" => Ok(QuadratureMethod::Adaptive),
            "gauss" => Ok(QuadratureMethod::Gauss),
            "riemann" => Ok(QuadratureMethod::Riemann),
            _ => Err(format!(
                "quadrature must be auto, adaptive, gauss or riemann, got {s:?}"
            )),
        }
    }
}

/// Everything besides the scene that determines a pixel's value.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RenderSettings {
    pub accuracy: Accuracy,
    pub front_k: FrontK,
    pub quadrature: QuadratureMethod,
    /// Nodes per interval (`gauss`) or per piece (`riemann`), `1 ..= 1024`.
    pub quadrature_nodes: u32,
    /// The normalised error target used by `auto` and `adaptive`.
    pub tolerance: f64,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings::from_spec(&RenderSpec::default())
    }
}

impl RenderSettings {
    /// Settings from a scene's `[render]` table, with the documented defaults.
    pub fn from_spec(spec: &RenderSpec) -> RenderSettings {
        let accuracy = spec.accuracy.unwrap_or_default();
        RenderSettings {
            accuracy,
            front_k: spec.front_k.map(|f| f.0).unwrap_or_default(),
            quadrature: spec.quadrature.unwrap_or_default(),
            quadrature_nodes: spec.quadrature_nodes.unwrap_or(16),
            tolerance: spec.tolerance.unwrap_or(accuracy.tolerance()),
        }
    }

    /// Change the accuracy preset; the tolerance follows it.
    pub fn with_accuracy(mut self, accuracy: Accuracy) -> RenderSettings {
        self.accuracy = accuracy;
        self.tolerance = accuracy.tolerance();
        self
    }

    /// The tolerance the quadrature aims for: the preset's for `auto`, `tolerance` for
    /// `adaptive`.
    pub fn effective_tolerance(&self) -> f64 {
        match self.quadrature {
            QuadratureMethod::Auto => self.accuracy.tolerance(),
            _ => self.tolerance,
        }
    }
}
