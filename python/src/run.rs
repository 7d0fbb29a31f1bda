//! `render` and `probe`: the scene prepared (once per BVH preset, then kept), rendered
//! with the GIL released, the calling thread woken every 50 ms to let Python handle a
//! signal: Ctrl-C sets the cancel flag, no new tile starts, and `KeyboardInterrupt` is
//! raised once the tiles under way are done.
//!
//! The settings are the command line's (`kugel_coordinator::cli::SettingsArgs`) applied
//! to the scene's `[render]` table, and the render calls the functions `kugel render
//! --in-process` and `kugel probe` call, so the pixels, the image hash and the probe
//! record are the CLI's (MODEL.md §8).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use kugel_coordinator::cli::SettingsArgs;
use kugel_shared::bvh::BvhPreset;
use kugel_shared::render::PreparedScene;
use kugel_shared::settings::{FrontK, RenderSettings};
use kugel_shared::Scene;

use crate::image::ImageCore;
use crate::scene::SceneCore;

/// How often the waiting thread takes the GIL back to check for signals.
const POLL: Duration = Duration::from_millis(50);

/// Run `work` on its own thread while this one waits without the GIL, checking for
/// signals every [`POLL`]. On a signal (Ctrl-C: `KeyboardInterrupt`) `cancel` is set and
/// the error returned at once; the thread is left to see the flag and end on its own.
pub(crate) fn interruptible<T: Send + 'static>(
    py: Python<'_>,
    cancel: &Arc<AtomicBool>,
    work: impl FnOnce() -> T + Send + 'static,
) -> PyResult<T> {
    let (tx, rx) = mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("kugel-render".into())
        .spawn(move || {
            let _ = tx.send(work());
        })
        .map_err(|e| PyRuntimeError::new_err(format!("cannot start the render thread: {e}")))?;
    let mut rx = rx;
    loop {
        // A receiver is not `Sync`: it goes into the GIL-free closure and comes back.
        let (received, back) = py.detach(move || (rx.recv_timeout(POLL), rx));
        rx = back;
        match received {
            Ok(v) => {
                let _ = handle.join();
                return Ok(v);
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                if let Err(e) = py.check_signals() {
                    cancel.store(true, Ordering::Relaxed);
                    return Err(e);
                }
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                let message = match handle.join() {
                    Err(p) => p
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default(),
                    Ok(()) => String::new(),
                };
                return Err(PyRuntimeError::new_err(format!(
                    "the renderer stopped unexpectedly (a bug: please report it with the scene): {message}"
                )));
            }
        }
    }
}

/// `threads` within `1..=1024` (or `None`), in this process or per worker.
fn check_threads(threads: Option<usize>) -> PyResult<()> {
    let max = kugel_shared::scheduler::MAX_THREADS as usize;
    match threads {
        Some(0) => Err(PyValueError::new_err(
            "threads must be at least 1 (or None for all cores)",
        )),
        Some(t) if t > max => Err(PyValueError::new_err(format!(
            "threads={t}: at most {max} rendering threads (or None for all cores)"
        ))),
        _ => Ok(()),
    }
}

/// A rayon pool of `threads` threads (default: all cores).
fn pool(threads: Option<usize>) -> PyResult<Arc<rayon::ThreadPool>> {
    check_threads(threads)?;
    kugel_coordinator::cli::thread_pool(threads)
        .map(Arc::new)
        .map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))
}

/// The render options Python passes (a dict), before they are checked.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
pub struct Options<'py> {
    accuracy: Option<String>,
    front_k: Option<Bound<'py, PyAny>>,
    quadrature: Option<String>,
    quadrature_nodes: Option<u32>,
    tolerance: Option<f64>,
    bvh: String,
}

/// The settings: the scene's `[render]` table with the given overrides, as `kugel render`
/// applies its options; the BVH preset (speed only, never pixels).
fn settings(scene: &Scene, o: &Options<'_>) -> PyResult<(RenderSettings, BvhPreset)> {
    let bad = |e: String| PyValueError::new_err(e);
    let front_k = match &o.front_k {
        None => None,
        Some(v) => Some(if let Ok(k) = v.extract::<i64>() {
            if k < 0 {
                return Err(bad(format!("front_k must be \"all\" or an integer >= 0, got {k}")));
            }
            FrontK::First(k as u64)
        } else if let Ok(s) = v.extract::<String>() {
            s.parse()
                .map_err(|_| bad(format!("front_k must be \"all\" or an integer >= 0, got {s:?}")))?
        } else {
            return Err(bad("front_k must be \"all\" or an integer >= 0".into()));
        }),
    };
    if let Some(n) = o.quadrature_nodes {
        if !(1..=1024).contains(&n) {
            return Err(bad(format!("quadrature_nodes must be in 1..=1024, got {n}")));
        }
    }
    if let Some(t) = o.tolerance {
        if !(1e-12..1.0).contains(&t) {
            return Err(bad(format!("tolerance must be in [1e-12, 1), got {t}")));
        }
    }
    let args = SettingsArgs {
        accuracy: o.accuracy.as_deref().map(str::parse).transpose().map_err(bad)?,
        front_k,
        quadrature: o.quadrature.as_deref().map(str::parse).transpose().map_err(bad)?,
        quadrature_nodes: o.quadrature_nodes,
        tolerance: o.tolerance,
        bvh: bvh_preset(&o.bvh)?,
    };
    let s = args.settings(scene).map_err(|e| bad(format!("{e:#}")))?;
    Ok((s, args.bvh))
}

fn bvh_preset(name: &str) -> PyResult<BvhPreset> {
    name.parse().map_err(|_| {
        PyValueError::new_err(format!(
            "bvh must be fastest, very-fast, fast, medium or slow, got {name:?}"
        ))
    })
}

/// The prepared scene for `preset`: the kept one, or a new one (kept for next time).
/// Returns it and the seconds its preparation took (0 when kept).
fn prepared(
    py: Python<'_>,
    core: &SceneCore,
    preset: BvhPreset,
    pool: &Arc<rayon::ThreadPool>,
    cancel: &Arc<AtomicBool>,
) -> PyResult<(Arc<PreparedScene>, f64)> {
    if let Some((p, prep)) = core.prepared.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
        if *p == preset {
            return Ok((prep.clone(), 0.0));
        }
    }
    let scene = core.scene.clone();
    let pool = pool.clone();
    let t0 = Instant::now();
    // The BVH build cannot stop half-way: on Ctrl-C it is left to finish in the
    // background and dropped, and the interrupt is raised at once.
    let prep = interruptible(py, cancel, move || {
        Arc::new(pool.install(|| PreparedScene::new((*scene).clone(), preset)))
    })?;
    let seconds = t0.elapsed().as_secs_f64();
    *core.prepared.lock().unwrap_or_else(|p| p.into_inner()) = Some((preset, prep.clone()));
    Ok((prep, seconds))
}

/// What `render` returns to Python's `kugel.Result`.
#[pyclass(module = "kugel._kugel", frozen)]
pub struct Rendered {
    #[pyo3(get)]
    image: Py<ImageCore>,
    /// Preparation plus rendering, as `kugel render`'s "rendered in" figure.
    #[pyo3(get)]
    seconds: f64,
    /// The part of `seconds` spent preparing (spheres, BVH, light grids); 0 when kept.
    #[pyo3(get)]
    prepare_seconds: f64,
    /// `Effects` and the settings, as JSON (the probe record's `effects` and `settings`).
    #[pyo3(get)]
    effects_json: String,
    #[pyo3(get)]
    settings_json: String,
    /// `None`, or the number of worker processes.
    #[pyo3(get)]
    workers: Option<usize>,
}

/// Render the scene: in this process, or (with `workers`) as `kugel render --workers N`
/// does, a coordinator on a loopback port and `N` `kugel-worker` processes.
#[pyfunction]
#[pyo3(signature = (scene, options, threads=None, workers=None, tile_size=32))]
pub fn render(
    py: Python<'_>,
    scene: &Bound<'_, SceneCore>,
    options: Options<'_>,
    threads: Option<usize>,
    workers: Option<usize>,
    tile_size: u32,
) -> PyResult<Rendered> {
    let core = scene.get();
    let (settings, preset) = settings(&core.scene, &options)?;
    if tile_size == 0 {
        return Err(PyValueError::new_err("tile_size must be at least 1"));
    }
    check_threads(threads)?;
    if let Some(n) = workers.filter(|&n| n > kugel_coordinator::local::MAX_LOCAL_WORKERS) {
        return Err(PyValueError::new_err(format!(
            "workers={n}: at most {} local worker processes",
            kugel_coordinator::local::MAX_LOCAL_WORKERS
        )));
    }
    // The image is held whole in this process, as `kugel render` holds it.
    let image = &core.scene.image;
    kugel_coordinator::limits::check_image_memory(image.width, image.height)
        .map_err(|e| PyValueError::new_err(kugel_shared::api::error_text(e.as_ref())))?;
    let cancel = Arc::new(AtomicBool::new(false));
    let (image, seconds, prepare_seconds, effects) = match workers {
        None => {
            let pool = pool(threads)?;
            let t0 = Instant::now();
            let (prep, prepare_seconds) = prepared(py, core, preset, &pool, &cancel)?;
            let effects = prep.effects(&settings);
            let flag = cancel.clone();
            let image = interruptible(py, &cancel, move || {
                pool.install(|| kugel_shared::api::render_image_cancellable(&prep, &settings, tile_size, &flag, &|| {}))
            })?;
            let image = image.ok_or_else(|| PyRuntimeError::new_err("the render was cancelled"))?;
            (image, t0.elapsed().as_secs_f64(), prepare_seconds, effects)
        }
        Some(n) => {
            if n == 0 {
                return Err(PyValueError::new_err(
                    "workers must be at least 1 (or None to render in this process)",
                ));
            }
            let effects = kugel_shared::render::Effects::of_scene(&core.scene, &settings);
            let t0 = Instant::now();
            let image = crate::workers::render(py, core, &settings, preset, n, threads, tile_size, &cancel)?;
            (image, t0.elapsed().as_secs_f64(), 0.0, effects)
        }
    };
    let json = |r: serde_json::Result<String>| r.expect("effects and settings serialize to JSON");
    Ok(Rendered {
        image: Py::new(py, ImageCore::new(image))?,
        seconds,
        prepare_seconds,
        effects_json: json(serde_json::to_string(&effects)),
        settings_json: json(serde_json::to_string(&settings)),
        workers,
    })
}

/// One pixel, as `kugel probe` prints it (a JSON string).
#[pyfunction]
#[pyo3(signature = (scene, x, y, options, threads=None))]
pub fn probe(
    py: Python<'_>,
    scene: &Bound<'_, SceneCore>,
    x: i64,
    y: i64,
    options: Options<'_>,
    threads: Option<usize>,
) -> PyResult<String> {
    let core = scene.get();
    let (settings, preset) = settings(&core.scene, &options)?;
    let (w, h) = (core.scene.image.width, core.scene.image.height);
    if !(0..w as i64).contains(&x) || !(0..h as i64).contains(&y) {
        return Err(PyValueError::new_err(format!(
            "pixel ({x}, {y}) is outside the {w}x{h} image: x must be in [0, width) and y in [0, height)"
        )));
    }
    let pool = pool(threads)?;
    let cancel = Arc::new(AtomicBool::new(false));
    let (prep, _) = prepared(py, core, preset, &pool, &cancel)?;
    let (x, y) = (x as u32, y as u32);
    let record = interruptible(py, &cancel, move || {
        kugel_shared::api::probe_record(&prep, &settings, x, y)
    })?;
    record.map(|r| r.to_string()).map_err(PyValueError::new_err)
}
