//! Kugel's library: everything the `kugel` coordinator and the `kugel-worker` share.
//!
//! The optical model is fixed in `docs/MODEL.md` (the equations the code implements and
//! what the error bound covers); the modules below cite its sections.
//!
//! - [`scene`]: the scene file (TOML), validated, with particles from inline tables or
//!   from particle files ([`formats`]).
//! - [`camera`]: primary rays and the fixed sample grid (MODEL.md §7).
//! - [`camera_path`]: `[[camera.key]]` and `[camera.orbit]`, a camera per frame.
//! - [`colormap`]: colour maps for `color_by`, decoded from sRGB to linear RGB.
//! - [`animation`]: frame `n` of a scene as a still scene, and the plan of a `--frames` run.
//! - [`bvh`]: the bounding-volume hierarchy, a conservative filter (the only module that
//!   imports obvhs).
//! - [`geometry`]: exact f64 ray–sphere chords.
//! - [`model`]: the emission–absorption model (MODEL.md §1–5): `medium`, `source`,
//!   `candidates`, `breaks`.
//! - [`quadrature`]: Gauss–Legendre, Gauss–Kronrod and Riemann rules (MODEL.md §6).
//! - [`render`]: `render_tile`, pure and synchronous: `prepare`, `integrate`, and the
//!   error bound of docs/MODEL.md §9.
//! - [`image`]: tiles, images, EXR and PNG output written atomically.
//! - [`settings`]: accuracy presets and render settings.
//! - [`content`]: BLAKE3 file digests with verifiable chunks; [`scene_source`]: a scene
//!   as its content-addressed files, and the coordinator's streaming scan of them.
//! - [`api`]: entry points for embedding: a cancellable whole-image render, the probe record.

// Channel loops `for c in 0..3` index several arrays at once; iterators would hide the
// symmetry of the formulas. Shading functions take the symbols of MODEL.md as arguments.
// `!(x > 0.0)` is meant: it rejects NaN as well, which `x <= 0.0` would let through.
#![allow(
    clippy::needless_range_loop,
    clippy::too_many_arguments,
    clippy::neg_cmp_op_on_partial_ord
)]

pub mod animation;
pub mod api;
pub mod bvh;
pub mod camera;
pub mod camera_path;
pub mod colormap;
pub mod content;
pub mod formats;
pub mod geometry;
pub mod image;
pub mod lightgrid;
pub mod model;
pub mod quadrature;
pub mod render;
pub mod scene;
pub mod scene_source;
pub mod scheduler;
pub mod settings;

pub use render::{render_tile, PreparedScene};
pub use scene::Scene;
pub use settings::RenderSettings;

/// The renderer's version, recorded in manifests so that a result names what made it.
pub const RENDERER_VERSION: &str = env!("CARGO_PKG_VERSION");
