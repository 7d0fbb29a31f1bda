//! `render(..., workers=N)`: the render `kugel render SCENE --workers N` does, a
//! coordinator on a loopback port and `N` local `kugel-worker` processes
//! (`kugel_coordinator::local`). The one place the Python package calls the coordinator
//! library, through its path-based entry point, so that the workers see the scene as the
//! command line's workers do: as files.
//!
//! A scene read from a scene file is rendered from that file. A scene built in Python is
//! written to a temporary folder first: its `[image]`, `[camera]` and `[[light]]` tables as
//! given (a light's direction before its normalisation, which the reader repeats, so the
//! bits are the in-process scene's), and its particles as a CSV file of shortest
//! round-trip decimals, which read back to the same `f64`s. The worker binary is found as
//! the coordinator finds it: `$KUGEL_WORKER_BIN` (Python's `kugel.render` sets it from
//! `kugel-worker` on `PATH` when it is unset).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

use kugel_coordinator::local::{render_distributed_full, LocalOptions};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Image;
use kugel_shared::scene::Particle;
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
    let files = match &core.origin {
        Some(path) => SceneFiles::Given(path.clone()),
        None => {
            let header = core.header_toml()?;
            let scene = core.scene.clone();
            py.detach(move || SceneFiles::write(&header, &scene.particles))
                .map_err(|e| PyRuntimeError::new_err(format!("cannot write the scene for the workers: {e}")))?
        }
    };
    let settings = *settings;
    let opts = LocalOptions {
        workers,
        threads_per_worker: threads,
        tile_size,
        bvh,
        ..LocalOptions::default()
    };
    let r = crate::run::interruptible(py, cancel, move || {
        let r = render_distributed_full(files.path(), &settings, &opts);
        drop(files);
        r
    })?;
    r.map(|r| r.image)
        .map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))
}

/// The scene file the workers read, and the temporary folder that holds it if any.
enum SceneFiles {
    Given(PathBuf),
    /// The folder is removed when this is dropped, after the render.
    Written {
        _dir: tempfile::TempDir,
        scene: PathBuf,
    },
}

impl SceneFiles {
    fn path(&self) -> &Path {
        match self {
            SceneFiles::Given(p) => p,
            SceneFiles::Written { scene, .. } => scene,
        }
    }

    /// `scene.toml` (the header and a `[[particles]]` table) and `particles.csv`.
    fn write(header: &str, particles: &[Particle]) -> std::io::Result<SceneFiles> {
        let dir = tempfile::Builder::new().prefix("kugel-python-").tempdir()?;
        let csv = dir.path().join("particles.csv");
        let mut w = std::io::BufWriter::new(std::fs::File::create(&csv)?);
        writeln!(w, "x,y,z,radius,r,g,b,opacity")?;
        for p in particles {
            // `{:?}` is the shortest decimal that parses back to the same f64.
            let [x, y, z] = p.center;
            let [r, g, b] = p.color;
            writeln!(w, "{x:?},{y:?},{z:?},{:?},{r:?},{g:?},{b:?},{:?}", p.radius, p.opacity)?;
        }
        w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        let scene = dir.path().join("scene.toml");
        std::fs::write(&scene, format!("{header}\n[[particles]]\nfile = \"particles.csv\"\n"))?;
        Ok(SceneFiles::Written { _dir: dir, scene })
    }
}
