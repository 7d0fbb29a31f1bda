//! How the tree is built: the build presets (effort against the tree's quality) and the
//! clustering of large scenes (spheres per tree primitive). Neither changes a pixel.

use obvhs::BvhBuildParams;
use serde::{Deserialize, Serialize};

/// How much effort goes into building the tree. Changes speed, never pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BvhPreset {
    /// One sphere per leaf, no optimisation: quickest to build.
    Fastest,
    /// obvhs' `fast_build`: good trees in little time (the default).
    #[default]
    Fast,
    /// obvhs' `medium_build`.
    Medium,
    /// obvhs' `slow_build`: best trees, for renders that run for hours.
    Slow,
    /// obvhs' `very_fast_build`: `fast` with a narrower PLOC search and less
    /// reinsertion.
    VeryFast,
}

impl BvhPreset {
    pub const ALL: [BvhPreset; 5] = [
        BvhPreset::Fastest,
        BvhPreset::VeryFast,
        BvhPreset::Fast,
        BvhPreset::Medium,
        BvhPreset::Slow,
    ];

    /// obvhs's parameters for this preset (before [`super::binary::leaf_params`] adapts
    /// them to clusters).
    pub(super) fn params(self) -> BvhBuildParams {
        match self {
            BvhPreset::Fastest => BvhBuildParams::fastest_build(),
            BvhPreset::VeryFast => BvhBuildParams::very_fast_build(),
            BvhPreset::Fast => BvhBuildParams::fast_build(),
            BvhPreset::Medium => BvhBuildParams::medium_build(),
            BvhPreset::Slow => BvhBuildParams::slow_build(),
        }
    }
}

impl std::str::FromStr for BvhPreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fastest" => Ok(BvhPreset::Fastest),
            "very-fast" => Ok(BvhPreset::VeryFast),
            "fast" => Ok(BvhPreset::Fast),
            "medium" => Ok(BvhPreset::Medium),
            "slow" => Ok(BvhPreset::Slow),
            _ => Err(format!(
                "BVH preset must be fastest, very-fast, fast, medium or slow, got {s:?}"
            )),
        }
    }
}

/// Scenes with more spheres than this are built over clusters of 4 (see [`Bvh::build`]).
pub const CLUSTER_4_ABOVE: usize = 65_536;

/// Scenes with more spheres than this are built over clusters of 8 (see [`Bvh::build`]).
pub const CLUSTER_8_ABOVE: usize = 4_000_000;

/// The spheres per tree primitive for a scene of `n` spheres (see [`Bvh::build`]).
pub fn cluster_for(n: usize) -> usize {
    if n > CLUSTER_8_ABOVE {
        8
    } else if n > CLUSTER_4_ABOVE {
        4
    } else {
        1
    }
}
