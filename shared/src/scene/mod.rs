//! The scene file: a TOML description of image, camera, lights and particles, validated.
//!
//! Every field is documented where it is defined (type, default, units, limitations),
//! and the README's table is generated from the same words. Unknown keys are errors, so a
//! misspelt field never silently falls back to its default. Particles come inline
//! (`[[particle]]`) or from particle files (`[[particles]]`, see [`crate::formats`]).
//!
//! Validation happens once, here: everything past this module may assume finite
//! coordinates, `radius > 0`, colours `>= 0` and `opacity ∈ [0, 1]`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer, Serialize};

use crate::formats;
use crate::settings::{Accuracy, FrontK, QuadratureMethod};

pub mod fixed;
mod hash;
mod validate;

pub use hash::ContentHasher;
pub(crate) use validate::validate_camera;
use validate::{validate_image, validate_light, validate_render};
pub use validate::{validate_particle, LengthRange, MAX_LENGTH, MAX_LENGTH_RATIO, MIN_LENGTH};

/// One particle: a sphere of homogeneous emitting and absorbing gas (MODEL.md §1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Particle {
    /// Centre `M`, world units.
    pub center: [f64; 3],
    /// Radius `r > 0`, world units.
    pub radius: f64,
    /// Colour `C`, linear RGB, each channel `>= 0`.
    pub color: [f64; 3],
    /// Maximum opacity `Θ ∈ [0, 1]`: the opacity seen by a ray through the centre.
    pub opacity: f64,
}

/// The `[image]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSpec {
    /// `width`: integer, required. Image width in pixels, `>= 1`.
    pub width: u32,
    /// `height`: integer, required. Image height in pixels, `>= 1`.
    pub height: u32,
    /// `samples_per_axis`: integer, default 1. A fixed `s × s` grid of samples per
    /// pixel (MODEL.md §7); `1 ..= 64`.
    #[serde(default = "one")]
    pub samples_per_axis: u32,
    /// `background`: `[r, g, b]`, default black. `I_B`, the radiance behind
    /// everything, linear RGB, each channel `>= 0`.
    #[serde(default, deserialize_with = "fixed::exact")]
    pub background: [f64; 3],
}

fn one() -> u32 {
    1
}

/// `projection` in the `[camera]` table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    /// A pinhole camera at `eye` with vertical field of view `fov_y_deg`.
    #[default]
    Perspective,
    /// Parallel rays along the view direction; the image is `view_height` tall.
    Orthographic,
}

/// The `[camera]` table (MODEL.md §7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// `projection`: `"perspective"` (default) or `"orthographic"`.
    #[serde(default)]
    pub projection: Projection,
    /// `eye`: `[x, y, z]`, required. Camera position, world units.
    #[serde(deserialize_with = "fixed::exact")]
    pub eye: [f64; 3],
    /// `look_at`: `[x, y, z]`, required. A point the camera looks at; `!= eye`.
    #[serde(deserialize_with = "fixed::exact")]
    pub look_at: [f64; 3],
    /// `up`: `[x, y, z]`, default `[0, 1, 0]`. Must not be parallel to the view direction.
    #[serde(default = "default_up", deserialize_with = "fixed::exact")]
    pub up: [f64; 3],
    /// `fov_y_deg`: float, default 30. Perspective only: vertical field of view in
    /// degrees, in `(0, 180)`.
    #[serde(default = "default_fov")]
    pub fov_y_deg: f64,
    /// `view_height`: float. Orthographic only, and required there: world-space height
    /// of the image, `> 0`.
    #[serde(default)]
    pub view_height: Option<f64>,
}

fn default_up() -> [f64; 3] {
    [0.0, 1.0, 0.0]
}

fn default_fov() -> f64 {
    30.0
}

/// A `[[light]]` table (MODEL.md §3). There is no distance fall-off.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Light {
    /// `kind = "directional"`: light from infinitely far away.
    Directional {
        /// `direction`: `[x, y, z]`, required, non-zero. The direction the light
        /// *travels* (so `[0, -1, 0]` shines downwards); normalised on load.
        #[serde(deserialize_with = "fixed::exact")]
        direction: [f64; 3],
        /// `intensity`: `[r, g, b]`, default `[1, 1, 1]`. `E`, linear RGB, `>= 0`.
        #[serde(default = "white", deserialize_with = "fixed::exact")]
        intensity: [f64; 3],
    },
    /// `kind = "point"`: light from one point, equally in all directions.
    Point {
        /// `position`: `[x, y, z]`, required. World units; may lie inside a particle.
        #[serde(deserialize_with = "fixed::exact")]
        position: [f64; 3],
        /// `intensity`: `[r, g, b]`, default `[1, 1, 1]`. `E`, linear RGB, `>= 0`.
        #[serde(default = "white", deserialize_with = "fixed::exact")]
        intensity: [f64; 3],
    },
}

impl Light {
    /// The light's intensity `E` (linear RGB).
    pub fn intensity(&self) -> [f64; 3] {
        match self {
            Light::Directional { intensity, .. } | Light::Point { intensity, .. } => *intensity,
        }
    }
}

fn white() -> [f64; 3] {
    [1.0, 1.0, 1.0]
}

/// An inline `[[particle]]` table: every field is required.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParticleSpec {
    /// `center`: `[x, y, z]`, world units.
    #[serde(deserialize_with = "fixed::exact")]
    pub center: [f64; 3],
    /// `radius`: float `> 0`, world units.
    pub radius: f64,
    /// `color`: `[r, g, b]`, linear RGB, each `>= 0`.
    #[serde(deserialize_with = "fixed::exact")]
    pub color: [f64; 3],
    /// `opacity`: float in `[0, 1]`: `Θ_max`, the opacity along a ray through the centre.
    pub opacity: f64,
}

/// The `[render]` table: defaults for the render settings; command-line options override.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RenderSpec {
    /// `accuracy`: `"preview"` (1e-2), `"default"` (1e-4) or `"reference"` (1e-6): the
    /// normalised error target of MODEL.md §6. Default `"default"`.
    #[serde(default)]
    pub accuracy: Option<Accuracy>,
    /// `front_k`: `"all"` (default, the exact model) or an integer `k >= 0`: the seed's
    /// approximation of MODEL.md §4.
    #[serde(default)]
    pub front_k: Option<crate::settings::FrontKField>,
    /// `quadrature`: `"auto"` (default: adaptive Gauss–Kronrod at the accuracy's
    /// tolerance), `"adaptive"`, `"gauss"` (fixed Gauss–Legendre) or `"riemann"` (the
    /// seed's eq. 13).
    #[serde(default)]
    pub quadrature: Option<QuadratureMethod>,
    /// `quadrature_nodes`: integer `1 ..= 1024`, default 16. Nodes per interval for
    /// `"gauss"` and per piece for `"riemann"`.
    #[serde(default)]
    pub quadrature_nodes: Option<u32>,
    /// `tolerance`: float in `[1e-12, 1)`. For `"adaptive"`: the normalised error target,
    /// overriding the accuracy preset's.
    #[serde(default)]
    pub tolerance: Option<f64>,
}

/// The file as written, before validation.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    image: ImageSpec,
    camera: crate::camera_path::CameraTable,
    #[serde(default)]
    light: Vec<Light>,
    #[serde(default)]
    particle: Vec<ParticleSpec>,
    #[serde(default)]
    particles: Vec<formats::ParticleSetSpec>,
    #[serde(default)]
    render: RenderSpec,
}

/// A validated scene: what the renderer needs, and nothing it must check again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub image: ImageSpec,
    pub camera: CameraSpec,
    pub lights: Vec<Light>,
    /// All particles in input order: inline `[[particle]]` tables first, then each
    /// `[[particles]]` set in file order. The index here is the tie-breaker of MODEL.md §8.
    pub particles: Vec<Particle>,
    pub render: RenderSpec,
}

/// What is wrong with a scene, and where.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("cannot read scene file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A TOML syntax error, a missing field, a wrong type or an unknown key.
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    /// A value that parses but is out of range.
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Format {
        path: PathBuf,
        #[source]
        source: formats::FormatError,
    },
}

impl Scene {
    /// Read, parse and validate a scene file. Particle files are resolved relative to it.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.to_owned(),
            source,
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        Scene::from_toml_str(&text, path, base)
    }

    /// Parse and validate scene text. `origin` names the text in errors; `base_dir` is
    /// where relative particle-file paths start.
    pub fn from_toml_str(text: &str, origin: &Path, base_dir: &Path) -> Result<Scene, SceneError> {
        let head = SceneHead::parse(text, origin)?;
        let paths: Vec<PathBuf> = head.sets.iter().map(|s| base_dir.join(&s.file)).collect();
        Scene::from_head(head, origin, &paths)
    }

    /// The scene of a parsed head, with `[[particles]]` set `k` read from `paths[k]`
    /// (resolved by the caller: next to the scene file, or a worker's verified copy).
    pub fn from_head(head: SceneHead, origin: &Path, paths: &[PathBuf]) -> Result<Scene, SceneError> {
        assert_eq!(paths.len(), head.sets.len(), "one path per [[particles]] set");
        let mut particles = head.inline;
        for (set, path) in head.sets.iter().zip(paths) {
            // Appends in place: no second copy of a large set.
            formats::load_path_into(set, path, &mut particles).map_err(|source| SceneError::Format {
                path: origin.to_owned(),
                source,
            })?;
        }
        let invalid = |message| SceneError::Invalid {
            path: origin.to_owned(),
            message,
        };
        crate::scene_source::check_particle_count(particles.len() as u64).map_err(invalid)?;
        let mut lengths = LengthRange::new(&head.camera, &head.lights);
        lengths.add(&particles);
        lengths.check(&head.camera).map_err(invalid)?;
        Ok(Scene {
            image: head.image,
            camera: head.camera,
            lights: head.lights,
            particles,
            render: head.render,
        })
    }

    /// BLAKE3 over the scene's canonical encoding: every field that can change a pixel,
    /// in a fixed order, with particles streamed (no copy of the particle array is made).
    /// Two scenes with equal hashes render to identical images. See [`ContentHasher`].
    pub fn content_hash(&self) -> blake3::Hash {
        let mut h = ContentHasher::new(&self.image, &self.camera, &self.lights);
        h.update(&self.particles);
        h.finalize()
    }
}

/// A scene file parsed and validated, before its particle files are read: everything
/// but the `[[particles]]` sets' particles, and the camera path if the camera moves. A
/// frame of an animation is this head with the frame's camera and particle files
/// ([`crate::animation`]); a still scene is frame 0.
#[derive(Clone, Debug)]
pub struct SceneHead {
    pub image: ImageSpec,
    /// The camera at frame 0 (a still camera as written).
    pub camera: CameraSpec,
    pub camera_path: Option<crate::camera_path::CameraPath>,
    pub lights: Vec<Light>,
    pub render: RenderSpec,
    /// The inline `[[particle]]` tables, validated.
    pub inline: Vec<Particle>,
    /// The `[[particles]]` tables, in order; their files are not read yet.
    pub sets: Vec<formats::ParticleSetSpec>,
}

impl SceneHead {
    /// Parse and validate scene text (`origin` names it in errors).
    pub fn parse(text: &str, origin: &Path) -> Result<SceneHead, SceneError> {
        let file: SceneFile = toml::from_str(text).map_err(|e| SceneError::Parse {
            path: origin.to_owned(),
            message: e.to_string().trim_end().to_owned(),
        })?;
        let invalid = |message: String| SceneError::Invalid {
            path: origin.to_owned(),
            message,
        };
        validate_image(&file.image).map_err(invalid)?;
        let (camera, camera_path) = file.camera.resolve(validate_camera).map_err(invalid)?;
        validate_camera(&camera).map_err(invalid)?;
        let lights = file
            .light
            .iter()
            .enumerate()
            .map(|(j, l)| {
                validate_light(l).map_err(|m| invalid(format!("light {j} (the {}. [[light]] table): {m}", j + 1)))
            })
            .collect::<Result<Vec<_>, _>>()?;
        validate_render(&file.render).map_err(invalid)?;
        let mut inline = Vec::with_capacity(file.particle.len());
        for (i, p) in file.particle.iter().enumerate() {
            let particle = Particle {
                center: p.center,
                radius: p.radius,
                color: p.color,
                opacity: p.opacity,
            };
            validate_particle(&particle)
                .map_err(|m| invalid(format!("particle {i} (the {}. [[particle]] table): {m}", i + 1)))?;
            inline.push(particle);
        }
        Ok(SceneHead {
            image: file.image,
            camera,
            camera_path,
            lights,
            render: file.render,
            inline,
            sets: file.particles,
        })
    }

    /// The scene with these particle sets read (relative to `base_dir`) after the inline
    /// particles, and the camera of `self.camera`. An animation passes each frame's sets.
    pub fn with_particles(
        &self,
        sets: &[formats::ParticleSetSpec],
        origin: &Path,
        base_dir: &Path,
    ) -> Result<Scene, SceneError> {
        let head = SceneHead {
            sets: sets.to_vec(),
            ..self.clone()
        };
        let paths: Vec<PathBuf> = sets.iter().map(|s| base_dir.join(&s.file)).collect();
        Scene::from_head(head, origin, &paths)
    }

    /// The camera at `frame`, validated; the error names the frame.
    pub fn camera_at(&self, frame: u64, origin: &Path) -> Result<CameraSpec, SceneError> {
        let Some(path) = &self.camera_path else {
            return Ok(self.camera.clone());
        };
        let c = path.at(frame);
        validate_camera(&c).map_err(|m| SceneError::Invalid {
            path: origin.to_owned(),
            message: format!("the camera path at frame {frame}: {m}"),
        })?;
        Ok(c)
    }
}

/// Deserialize `front_k = "all"` or `front_k = 3`.
pub(crate) fn deserialize_front_k<'de, D: Deserializer<'de>>(d: D) -> Result<FrontK, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Int(i64),
        Str(String),
    }
    match Raw::deserialize(d)? {
        Raw::Int(k) if k >= 0 => Ok(FrontK::First(k as u64)),
        Raw::Int(k) => Err(serde::de::Error::custom(format!(
            "front_k must be \"all\" or an integer >= 0, got {k}"
        ))),
        Raw::Str(s) if s == "all" => Ok(FrontK::All),
        Raw::Str(s) => Err(serde::de::Error::custom(format!(
            "front_k must be \"all\" or an integer >= 0, got \"{s}\""
        ))),
    }
}
