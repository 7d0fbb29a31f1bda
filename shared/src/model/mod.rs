//! The emission–absorption model along one ray (MODEL.md §1–5), by concept:
//!
//! - [`medium`]: chords, the sweep into pieces of constant medium, opaque clipping and
//!   the closed form of §2 (MODEL.md §1, §2, §5).
//! - [`source`]: lights, `L_j(x)` along secondary rays, `S(x)` and `S_opaque` (§3, §5).
//! - [`batch`]: the secondary rays of one rule application, collected together (§3).
//! - [`candidates`]: which spheres secondary rays from a span may cross (§3, §6).
//! - [`shadow`]: the sweep of a secondary ray, each piece summed afresh, and its stop
//!   (§1, §2).
//! - [`breaks`]: the tangency break points of the source (§6).
//! - [`opacity`]: `Θ = 1 − e^{−τ}` of a piece, in plain IEEE arithmetic (§2).

pub mod batch;
pub mod breaks;
pub mod candidates;
#[cfg(test)]
pub(crate) mod fixture;
pub mod medium;
pub mod opacity;
pub mod shadow;
pub mod source;

pub use breaks::tangencies;
pub use candidates::{LightCandidates, GRID_CANDIDATE_LIMIT, REGION_CANDIDATE_LIMIT};
pub use medium::{
    clip_and_cut, clip_and_cut_between, mean_color, simple_radiance, sort_chords, Chord, OpaqueHit, Piece, Sweep,
};
pub use opacity::opacity;
pub use source::{LightKind, LitScratch, ModelLight, SourceScene, SourceScratch};
