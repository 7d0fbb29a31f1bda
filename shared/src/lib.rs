//! Kugel's library: everything the `kugel` coordinator and the `kugel-worker` share.
//!
//! The optical model is fixed in `MODEL.md` (the project's contract, kept beside the
//! repository in `../shared/MODEL.md`); the modules below cite its sections.
//!
//! - [`scene`]: the scene file (TOML), validated, with particles from inline tables or
//!   from particle files ([`formats`]).
//! - [`camera`]: primary rays and the fixed sample grid (MODEL.md §7).
//! - [`bvh`]: the bounding-volume hierarchy, a conservative filter (the only module that
//!   imports obvhs).
//! - [`geometry`]: exact f64 ray–sphere chords.
//! - [`model`]: the emission–absorption model (MODEL.md §1–5).
//! - [`quadrature`]: Gauss–Legendre, Gauss–Kronrod and Riemann rules (MODEL.md §6).
//! - [`render`]: `render_tile`, pure and synchronous.
//! - [`image`]: tiles, images, EXR and PNG output written atomically.
//! - [`settings`]: accuracy presets and render settings.
//! - [`api`]: entry points for embedding: a cancellable whole-image render, the probe record.

// Channel loops `for c in 0..3` index several arrays at once; iterators would hide the
// symmetry of the formulas. Shading functions take the symbols of MODEL.md as arguments.
// `!(x > 0.0)` is meant: it rejects NaN as well, which `x <= 0.0` would let through.
#![allow(
    clippy::needless_range_loop,
    clippy::too_many_arguments,
    clippy::neg_cmp_op_on_partial_ord
)]

pub mod api;
pub mod bvh;
pub mod camera;
pub mod formats;
pub mod geometry;
pub mod image;
pub mod lightgrid;
pub mod model;
pub mod protocol;
pub mod quadrature;
pub mod render;
pub mod scene;
pub mod scheduler;
pub mod settings;

pub use render::{render_tile, PreparedScene};
pub use scene::Scene;
pub use settings::RenderSettings;

/// The renderer's version, recorded in manifests so that a result names what made it.
pub const RENDERER_VERSION: &str = env!("CARGO_PKG_VERSION");
