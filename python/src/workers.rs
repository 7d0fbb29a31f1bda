//! `render(..., workers=N)`: the render `kugel render --workers N` does, a coordinator on
//! a loopback port and `N` local `kugel-worker` processes (`kugel_coordinator::local`).
//! The one place the Python package calls the coordinator library.
//!
//! The worker binary is found as the coordinator finds it: `$KUGEL_WORKER_BIN`, which
//! Python's `kugel.render` sets from `kugel-worker` on `PATH` when it is unset.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

use kugel_coordinator::local::{render_scene_distributed, LocalOptions};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Image;
use kugel_shared::settings::RenderSettings;

use crate::scene::SceneCore;

/// Render with `workers` local worker processes of `threads` threads each (default: the
/// cores shared among them). Ctrl-C raises `KeyboardInterrupt` at once; the coordinator
/// has no cancel hook, so its workers finish the render in the background and exit.
pub fn render(
    py: Python<'_>,
    core: &SceneCore,
    settings: &RenderSettings,
    bvh: BvhPreset,
    workers: usize,
    threads: Option<usize>,
    tile_size: u32,
    cancel: &Arc<AtomicBool>,
) -> PyResult<Image> {
    let scene = (*core.scene).clone();
    let path = core.origin.clone().unwrap_or_default();
    let settings = *settings;
    let opts = LocalOptions {
        workers,
        threads_per_worker: threads,
        tile_size,
        bvh,
        ..LocalOptions::default()
    };
    let r = crate::run::interruptible(py, cancel, move || {
        render_scene_distributed(scene, &path, &settings, &opts)
    })?;
    r.map(|r| r.image)
        .map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))
}
