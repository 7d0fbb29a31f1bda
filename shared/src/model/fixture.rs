//! A lit scene for the model's unit tests: spheres, their tree, the lights and their
//! grids, built as the renderer builds them.

use crate::bvh::{Bvh, BvhPreset};
use crate::geometry::Sphere;
use crate::lightgrid::LightGrid;
use crate::model::source::{LightKind, ModelLight, SourceScene};

pub(crate) struct LitFixture {
    pub spheres: Vec<Sphere>,
    pub bvh: Bvh,
    pub lights: Vec<ModelLight>,
    pub grids: Vec<Option<LightGrid>>,
}

impl LitFixture {
    /// `spheres` lit by one light of each kind in `kinds` (intensity `[1, 0.9, 0.8]`),
    /// each with its grid over the tree's bounds.
    pub fn new(spheres: Vec<Sphere>, kinds: &[LightKind]) -> LitFixture {
        let bvh = Bvh::build(&spheres, BvhPreset::default());
        let bounds = bvh.bounds().unwrap();
        let lights = kinds
            .iter()
            .map(|&kind| ModelLight {
                kind,
                intensity: [1.0, 0.9, 0.8],
            })
            .collect();
        let grids = kinds
            .iter()
            .map(|k| Some(LightGrid::build(&spheres, bounds, k)))
            .collect();
        LitFixture {
            spheres,
            bvh,
            lights,
            grids,
        }
    }

    /// The source scene over it: `walk_stop = 1e-6`, unit range and `L_scale`.
    pub fn source(&self) -> SourceScene<'_> {
        SourceScene {
            spheres: &self.spheres,
            bvh: &self.bvh,
            lights: &self.lights,
            grids: &self.grids,
            walk_stop: 1e-6,
            range: 1.0,
            l_scale: 1.0,
        }
    }
}
