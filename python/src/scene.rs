//! `SceneCore`: a validated [`Scene`] held for Python, from a scene file, from numpy arrays
//! or from a particle file, with the prepared scene (spheres, BVH, light grids) kept after
//! the first render so that later renders and probes of it skip the preparation.
//!
//! Image, camera and lights given from Python are checked by the scene file's own parser:
//! they are written as a TOML header and read back with [`Scene::from_toml_str`], so the
//! rules, the messages and the normalisation (a light's direction, MODEL.md §3) are those
//! of a scene file, and a scene built from arrays hashes as the same scene written as TOML.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};
use pyo3::prelude::*;
use serde::Serialize;

use kugel_shared::bvh::BvhPreset;
use kugel_shared::formats::FormatError;
use kugel_shared::render::PreparedScene;
use kugel_shared::scene::{CameraSpec, ImageSpec, Light, Particle, Projection, SceneError};
use kugel_shared::Scene;

use crate::arrays;

/// A scene and, once rendered, its preparation for one BVH preset.
#[pyclass(module = "kugel._kugel", frozen)]
pub struct SceneCore {
    pub scene: Arc<Scene>,
    /// The scene file it came from, which a distributed render reads.
    pub origin: Option<PathBuf>,
    /// For a scene built in Python: its `[image]`, `[camera]` and `[[light]]` tables as
    /// given, in TOML, for the scene files a distributed render writes.
    pub header: Option<String>,
    pub prepared: Mutex<Option<(BvhPreset, Arc<PreparedScene>)>>,
}

impl SceneCore {
    fn new(scene: Scene, origin: Option<PathBuf>, header: Option<String>) -> SceneCore {
        SceneCore {
            scene: Arc::new(scene),
            origin,
            header,
            prepared: Mutex::new(None),
        }
    }
}

/// A scene error as the Python exception that fits it: a missing scene or particle
/// file is `FileNotFoundError`, another read error `OSError`, everything else `ValueError`.
pub fn scene_error(e: SceneError) -> PyErr {
    match &e {
        SceneError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(e.to_string())
        }
        SceneError::Io { .. } => PyOSError::new_err(e.to_string()),
        SceneError::Format {
            source: FormatError::Io { source, .. },
            ..
        } if source.kind() == std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// The `[image]`, `[camera]` and `[[light]]` tables of a scene file, and optionally one
/// `[[particles]]` table.
#[derive(Serialize)]
struct Header {
    image: ImageSpec,
    camera: CameraSpec,
    light: Vec<Light>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    particles: Vec<toml::Table>,
}

/// Where errors in Python-built scenes say they come from.
const ORIGIN: &str = "kugel.Scene";

impl Header {
    /// The tables as scene-file text.
    fn to_toml(&self) -> PyResult<String> {
        toml::to_string(self).map_err(|e| PyValueError::new_err(format!("{ORIGIN}: {e}")))
    }

    /// Validate through the scene file's parser; particle files are read relative to the
    /// current folder. Holds no Python objects, so it runs without the GIL.
    fn parse(&self) -> PyResult<Scene> {
        let text = self.to_toml()?;
        Scene::from_toml_str(&text, Path::new(ORIGIN), Path::new(".")).map_err(scene_error)
    }
}

/// A camera from Python's `kugel.Camera` fields.
#[derive(FromPyObject)]
pub struct CameraArgs {
    projection: String,
    eye: [f64; 3],
    look_at: [f64; 3],
    up: [f64; 3],
    fov_y_deg: f64,
    view_height: Option<f64>,
}

impl CameraArgs {
    fn spec(&self) -> PyResult<CameraSpec> {
        let projection = match self.projection.as_str() {
            "perspective" => Projection::Perspective,
            "orthographic" => Projection::Orthographic,
            p => {
                return Err(PyValueError::new_err(format!(
                    "camera: projection must be \"perspective\" or \"orthographic\", got {p:?}"
                )))
            }
        };
        Ok(CameraSpec {
            projection,
            eye: self.eye,
            look_at: self.look_at,
            up: self.up,
            fov_y_deg: self.fov_y_deg,
            view_height: self.view_height,
        })
    }
}

/// A light from Python's `kugel.Light`: `(kind, direction or position, intensity)`.
fn light(kind: &str, v: [f64; 3], intensity: [f64; 3]) -> PyResult<Light> {
    match kind {
        "directional" => Ok(Light::Directional {
            direction: v,
            intensity,
        }),
        "point" => Ok(Light::Point { position: v, intensity }),
        k => Err(PyValueError::new_err(format!(
            "lights: kind must be \"directional\" or \"point\", got {k:?}"
        ))),
    }
}

/// A perspective camera on the `+z` side of the particles' bounding box, looking down
/// `−z` at its centre, far enough for the whole bounding sphere to fit both the vertical
/// and the horizontal field of view (with 5 % to spare).
fn fit_camera(particles: &[Particle], width: u32, height: u32, fov_y_deg: f64) -> CameraSpec {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in particles {
        for k in 0..3 {
            lo[k] = lo[k].min(p.center[k] - p.radius);
            hi[k] = hi[k].max(p.center[k] + p.radius);
        }
    }
    let (center, radius) = if particles.is_empty() {
        ([0.0; 3], 1.0)
    } else {
        let c = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
        let d = [0, 1, 2].map(|k| hi[k] - lo[k]);
        (c, 0.5 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
    };
    let half_y = (fov_y_deg.to_radians() / 2.0).tan();
    let half_x = half_y * width as f64 / height as f64;
    let half = half_y.min(half_x);
    // The sphere fits a cone of half-angle atan(half) at distance radius / sin(atan(half)).
    let distance = 1.05 * radius * (1.0 + half * half).sqrt() / half;
    CameraSpec {
        projection: Projection::Perspective,
        eye: [center[0], center[1], center[2] + distance],
        look_at: center,
        up: [0.0, 1.0, 0.0],
        fov_y_deg,
        view_height: None,
    }
}

/// The `[image]` table, as Python gives it (a dict).
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
pub struct ImageArgs {
    width: u32,
    height: u32,
    samples_per_axis: u32,
    background: [f64; 3],
}

impl ImageArgs {
    fn spec(&self) -> ImageSpec {
        ImageSpec {
            width: self.width,
            height: self.height,
            samples_per_axis: self.samples_per_axis,
            background: self.background,
        }
    }
}

fn lights(list: Vec<(String, [f64; 3], [f64; 3])>) -> PyResult<Vec<Light>> {
    list.iter().map(|(k, v, e)| light(k, *v, *e)).collect()
}

/// Header, camera (given, or fitted to `particles`) and particles into one scene; the
/// scene and its header's text.
fn assemble(
    image: &ImageArgs,
    camera: Option<CameraArgs>,
    light_list: Vec<(String, [f64; 3], [f64; 3])>,
    particles: Vec<Particle>,
) -> PyResult<(Scene, String)> {
    let image = image.spec();
    let camera = match camera {
        Some(c) => c.spec()?,
        None => {
            // The fit needs a valid image size; the parser reports a bad one below.
            let (w, h) = (image.width.max(1), image.height.max(1));
            fit_camera(&particles, w, h, 30.0)
        }
    };
    let header = Header {
        image,
        camera,
        light: lights(light_list)?,
        particles: Vec::new(),
    };
    let mut scene = header.parse()?;
    scene.particles = particles;
    Ok((scene, header.to_toml()?))
}

impl SceneCore {
    /// The header of a scene built in Python (see [`SceneCore::header`]).
    pub fn header_toml(&self) -> PyResult<String> {
        self.header
            .clone()
            .ok_or_else(|| PyValueError::new_err("this scene has no header of its own (it came from a scene file)"))
    }
}

#[pymethods]
impl SceneCore {
    /// Read and validate a scene file (TOML); particle files are read relative to it.
    #[staticmethod]
    fn from_toml(py: Python<'_>, path: PathBuf) -> PyResult<SceneCore> {
        let scene = py.detach(|| Scene::load(&path)).map_err(scene_error)?;
        // Absolute, so that a later distributed render finds it whatever the folder then.
        let path = std::fs::canonicalize(&path).unwrap_or(path);
        Ok(SceneCore::new(scene, Some(path), None))
    }

    /// A scene from numpy arrays (see `kugel.Scene`).
    #[staticmethod]
    #[pyo3(signature = (image, camera, lights, centers, radii, colors, opacities))]
    fn from_arrays(
        py: Python<'_>,
        image: ImageArgs,
        camera: Option<CameraArgs>,
        lights: Vec<(String, [f64; 3], [f64; 3])>,
        centers: &Bound<'_, PyAny>,
        radii: &Bound<'_, PyAny>,
        colors: &Bound<'_, PyAny>,
        opacities: &Bound<'_, PyAny>,
    ) -> PyResult<SceneCore> {
        let centers = arrays::vec3_input("centers", centers, false)?;
        let radii = arrays::scalar_input("radii", radii)?;
        let colors = arrays::vec3_input("colors", colors, true)?;
        let opacities = arrays::scalar_input("opacities", opacities)?;
        let particles = arrays::particles(py, &centers, &radii, &colors, &opacities)?;
        let (scene, header) = assemble(&image, camera, lights, particles)?;
        Ok(SceneCore::new(scene, None, Some(header)))
    }

    /// A scene from one particle file: `set` holds the `[[particles]]` table's fields
    /// (`file`, `format`, `frame`, `radius`, `color`, `opacity`, `types`).
    #[staticmethod]
    #[pyo3(signature = (image, camera, lights, set))]
    fn from_file(
        py: Python<'_>,
        image: ImageArgs,
        camera: Option<CameraArgs>,
        lights: Vec<(String, [f64; 3], [f64; 3])>,
        set: &Bound<'_, pyo3::types::PyDict>,
    ) -> PyResult<SceneCore> {
        let table = particles_table(set)?;
        // Read the particles under a placeholder camera: the real one may be fitted to them.
        let placeholder = CameraSpec {
            projection: Projection::Perspective,
            eye: [0.0, 0.0, 1.0],
            look_at: [0.0; 3],
            up: [0.0, 1.0, 0.0],
            fov_y_deg: 30.0,
            view_height: None,
        };
        let header = Header {
            image: image.spec(),
            camera: placeholder,
            light: Vec::new(),
            particles: vec![table],
        };
        let loaded = py.detach(|| header.parse())?;
        let (scene, header) = assemble(&image, camera, lights, loaded.particles)?;
        Ok(SceneCore::new(scene, None, Some(header)))
    }

    /// Number of particles, `Θ = 0` ones included (they are dropped when rendering).
    fn __len__(&self) -> usize {
        self.scene.particles.len()
    }

    #[getter]
    fn width(&self) -> u32 {
        self.scene.image.width
    }

    #[getter]
    fn height(&self) -> u32 {
        self.scene.image.height
    }

    #[getter]
    fn samples_per_axis(&self) -> u32 {
        self.scene.image.samples_per_axis
    }

    #[getter]
    fn light_count(&self) -> usize {
        self.scene.lights.len()
    }

    /// The camera as a dict of `kugel.Camera`'s fields.
    fn camera<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let c = &self.scene.camera;
        let d = pyo3::types::PyDict::new(py);
        d.set_item(
            "projection",
            match c.projection {
                Projection::Perspective => "perspective",
                Projection::Orthographic => "orthographic",
            },
        )?;
        d.set_item("eye", c.eye)?;
        d.set_item("look_at", c.look_at)?;
        d.set_item("up", c.up)?;
        d.set_item("fov_y_deg", c.fov_y_deg)?;
        d.set_item("view_height", c.view_height)?;
        Ok(d)
    }

    /// BLAKE3 of everything in the scene that can change a pixel (hex).
    fn content_hash(&self, py: Python<'_>) -> String {
        let scene = self.scene.clone();
        py.detach(move || scene.content_hash().to_hex().to_string())
    }

    /// Forget the prepared scene (spheres, BVH, light grids) to free its memory.
    fn release_prepared(&self) {
        *self.prepared.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
}

/// The `[[particles]]` table from Python's keyword arguments; `None` values are left out
/// (the scene file's defaults apply), everything else is checked by the scene's parser.
fn particles_table(set: &Bound<'_, pyo3::types::PyDict>) -> PyResult<toml::Table> {
    let mut t = toml::Table::new();
    for (k, v) in set.iter() {
        let key: String = k.extract()?;
        if v.is_none() {
            continue;
        }
        let value = match key.as_str() {
            "file" => toml::Value::String(v.extract::<PathBuf>()?.display().to_string()),
            "format" => toml::Value::String(v.extract()?),
            "frame" => toml::Value::Integer(v.extract::<u32>()? as i64),
            "radius" | "opacity" => toml::Value::Float(v.extract()?),
            "color" => toml::Value::try_from(v.extract::<[f64; 3]>()?).map_err(value_error)?,
            "types" => {
                let types: std::collections::BTreeMap<String, std::collections::BTreeMap<String, TypeValue>> =
                    v.extract()?;
                toml::Value::try_from(types).map_err(value_error)?
            }
            other => {
                return Err(PyValueError::new_err(format!("unknown particle-set field {other:?}")));
            }
        };
        t.insert(key, value);
    }
    Ok(t)
}

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A `[particles.types]` value: a radius or opacity, or a colour.
#[derive(FromPyObject, Serialize)]
#[serde(untagged)]
enum TypeValue {
    Color([f64; 3]),
    Number(f64),
}
