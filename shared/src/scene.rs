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
    #[serde(default)]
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
    pub eye: [f64; 3],
    /// `look_at`: `[x, y, z]`, required. A point the camera looks at; `!= eye`.
    pub look_at: [f64; 3],
    /// `up`: `[x, y, z]`, default `[0, 1, 0]`. Must not be parallel to the view direction.
    #[serde(default = "default_up")]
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
        direction: [f64; 3],
        /// `intensity`: `[r, g, b]`, default `[1, 1, 1]`. `E`, linear RGB, `>= 0`.
        #[serde(default = "white")]
        intensity: [f64; 3],
    },
    /// `kind = "point"`: light from one point, equally in all directions.
    Point {
        /// `position`: `[x, y, z]`, required. World units; may lie inside a particle.
        position: [f64; 3],
        /// `intensity`: `[r, g, b]`, default `[1, 1, 1]`. `E`, linear RGB, `>= 0`.
        #[serde(default = "white")]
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
    pub center: [f64; 3],
    /// `radius`: float `> 0`, world units.
    pub radius: f64,
    /// `color`: `[r, g, b]`, linear RGB, each `>= 0`.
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

/// The scene's content hash, fed with particles batch by batch, so that a scene can be
/// hashed while it streams past (the coordinator never holds the particles):
///
/// `BLAKE3("kugel-scene-v2\0" ‖ len(H) ‖ H ‖ P_0 ‖ … ‖ P_{n−1} ‖ n)`, where `H` is the
/// postcard encoding of `(image, camera, lights)`, each `P_i` is the particle's seven
/// f64 (centre, radius, colour, opacity) little-endian, and lengths are u64
/// little-endian. The count comes last because a stream knows it only at its end.
pub struct ContentHasher {
    hasher: blake3::Hasher,
    staged: Vec<u8>,
    count: u64,
}

/// Bytes of the staging buffer: big updates keep BLAKE3 on its SIMD path.
const STAGE: usize = 64 << 10;

impl ContentHasher {
    pub fn new(image: &ImageSpec, camera: &CameraSpec, lights: &[Light]) -> ContentHasher {
        let mut hasher = blake3::Hasher::new();
        hasher.update(b"kugel-scene-v2\0");
        // `[render]` is not part of the scene's identity: settings are recorded on their own.
        let header = postcard::to_stdvec(&(image, camera, lights))
            .expect("postcard encodes plain structs into a Vec without failing");
        hasher.update(&(header.len() as u64).to_le_bytes());
        hasher.update(&header);
        ContentHasher {
            hasher,
            staged: Vec::with_capacity(STAGE),
            count: 0,
        }
    }

    /// Add the next particles, in scene order.
    pub fn update(&mut self, particles: &[Particle]) {
        for p in particles {
            for v in p.center.iter().chain([&p.radius]).chain(&p.color).chain([&p.opacity]) {
                self.staged.extend_from_slice(&v.to_le_bytes());
            }
            if self.staged.len() + 56 > STAGE {
                self.hasher.update(&self.staged);
                self.staged.clear();
            }
        }
        self.count += particles.len() as u64;
    }

    /// Particles hashed so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn finalize(mut self) -> blake3::Hash {
        self.hasher.update(&self.staged);
        self.hasher.update(&self.count.to_le_bytes());
        self.hasher.finalize()
    }
}

/// The representable range of lengths (MODEL.md §5, docs/MODEL.md §9.5): every length
/// and every squared length stays a normal f64, so that scaling a scene by a power of
/// two is exact. Radii and the camera's `look_at − eye` must be at least `MIN_LENGTH`;
/// coordinates, radii and view heights at most `MAX_LENGTH` in magnitude.
pub const MIN_LENGTH: f64 = 1.491_668_146_240_041_3e-154; // 2^-511
pub const MAX_LENGTH: f64 = 6.703_903_964_971_299e153; // 2^511
/// The largest ratio of the scene's largest length to its smallest radius (or to
/// `|look_at − eye|`): `2^500`, so that both fit the range together once the renderer
/// works in units of the scene's size.
pub const MAX_LENGTH_RATIO: f64 = 3.273_390_607_896_142e150; // 2^500

/// `|v|` without overflow or underflow of the squares.
fn length3(v: &[f64; 3]) -> f64 {
    let m = v.iter().fold(0.0f64, |a, x| a.max(x.abs()));
    if m == 0.0 || !m.is_finite() {
        return m;
    }
    let w = v.map(|x| x / m);
    m * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt()
}

fn in_range3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.abs() <= MAX_LENGTH)
}

/// The scene's lengths against the range the renderer keeps exact (docs/MODEL.md §9.5):
/// the smallest radius and `|look_at − eye|` must be within [`MAX_LENGTH_RATIO`] of the
/// largest length (of the camera, the point lights and the particles). Accumulated
/// particle by particle, so that a scene streamed past (the coordinator's scan) is
/// checked exactly as one loaded whole; the error names the particle.
pub struct LengthRange {
    largest: f64,
    smallest: Option<(u64, f64)>,
    count: u64,
}

impl LengthRange {
    pub fn new(camera: &CameraSpec, lights: &[Light]) -> LengthRange {
        let mut m = camera
            .eye
            .iter()
            .chain(&camera.look_at)
            .fold(0.0f64, |a, x| a.max(x.abs()));
        m = m.max(camera.view_height.unwrap_or(0.0));
        for l in lights {
            if let Light::Point { position, .. } = l {
                m = position.iter().fold(m, |a, x| a.max(x.abs()));
            }
        }
        LengthRange {
            largest: m,
            smallest: None,
            count: 0,
        }
    }

    /// Add the next particles, in scene order.
    pub fn add(&mut self, particles: &[Particle]) {
        for p in particles {
            self.largest = p.center.iter().fold(self.largest.max(p.radius), |a, x| a.max(x.abs()));
            if self.smallest.is_none_or(|(_, r)| p.radius < r) {
                self.smallest = Some((self.count, p.radius));
            }
            self.count += 1;
        }
    }

    /// Refuse a scene whose lengths lie too far apart, naming the particle or the field.
    pub fn check(&self, camera: &CameraSpec) -> Result<(), String> {
        let m = self.largest;
        if let Some((i, r)) = self.smallest {
            if m / r > MAX_LENGTH_RATIO {
                return Err(format!(
                    "particle {i}: radius {r:e} is more than 2^500 (3.3e150) times smaller than the scene's largest length {m:e}; lengths that far apart cannot be kept exact together"
                ));
            }
        }
        let f = [
            camera.look_at[0] - camera.eye[0],
            camera.look_at[1] - camera.eye[1],
            camera.look_at[2] - camera.eye[2],
        ];
        if m / length3(&f) > MAX_LENGTH_RATIO {
            return Err(format!(
                "[camera] look_at - eye is {:e} long, more than 2^500 times smaller than the scene's largest length {m:e}",
                length3(&f)
            ));
        }
        Ok(())
    }
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn validate_image(im: &ImageSpec) -> Result<(), String> {
    if im.width == 0 || im.height == 0 {
        return Err(format!(
            "[image] width and height must be >= 1, got {} x {}",
            im.width, im.height
        ));
    }
    if !(1..=64).contains(&im.samples_per_axis) {
        return Err(format!(
            "[image] samples_per_axis must be in 1..=64, got {}",
            im.samples_per_axis
        ));
    }
    if !finite3(&im.background) || im.background.iter().any(|&c| c < 0.0) {
        return Err(format!(
            "[image] background must be finite and >= 0 in every channel, got {:?}",
            im.background
        ));
    }
    Ok(())
}

pub(crate) fn validate_camera(c: &CameraSpec) -> Result<(), String> {
    for (name, v) in [("eye", &c.eye), ("look_at", &c.look_at), ("up", &c.up)] {
        if !finite3(v) {
            return Err(format!("[camera] {name} must be finite, got {v:?}"));
        }
    }
    for (name, v) in [("eye", &c.eye), ("look_at", &c.look_at)] {
        if !in_range3(v) {
            return Err(format!(
                "[camera] {name} {v:?} is outside the representable range: every coordinate must be at most {MAX_LENGTH:e} (2^511) in magnitude"
            ));
        }
    }
    let f = [
        c.look_at[0] - c.eye[0],
        c.look_at[1] - c.eye[1],
        c.look_at[2] - c.eye[2],
    ];
    // Lengths and the cross product on vectors scaled to unit size: no square under-
    // or overflows, whatever the units.
    let fl = length3(&f);
    if fl == 0.0 {
        return Err("[camera] look_at must differ from eye".into());
    }
    if fl < MIN_LENGTH {
        return Err(format!(
            "[camera] look_at - eye is {fl:e} long, below the representable range ({MIN_LENGTH:e}, 2^-511: its square must be a normal f64)"
        ));
    }
    let ul = length3(&c.up);
    if ul == 0.0 {
        return Err(format!("[camera] up {:?} must be non-zero", c.up));
    }
    let (f, u) = (f.map(|x| x / fl), c.up.map(|x| x / ul));
    let cross = [
        f[1] * u[2] - f[2] * u[1],
        f[2] * u[0] - f[0] * u[2],
        f[0] * u[1] - f[1] * u[0],
    ];
    let cl = length3(&cross);
    if !(cl > 1e-12) {
        return Err(format!(
            "[camera] up {u:?} must be non-zero and not parallel to look_at - eye"
        ));
    }
    match c.projection {
        Projection::Perspective => {
            if !(c.fov_y_deg > 0.0 && c.fov_y_deg < 180.0) {
                return Err(format!("[camera] fov_y_deg must be in (0, 180), got {}", c.fov_y_deg));
            }
        }
        Projection::Orthographic => match c.view_height {
            Some(h) if h.is_finite() && (MIN_LENGTH..=MAX_LENGTH).contains(&h) => {}
            Some(h) if h.is_finite() && h > 0.0 => {
                return Err(format!(
                    "[camera] view_height {h:e} is outside the representable range [{MIN_LENGTH:e}, {MAX_LENGTH:e}] (2^-511 to 2^511)"
                ))
            }
            Some(h) => return Err(format!("[camera] view_height must be finite and > 0, got {h}")),
            None => {
                return Err(
                    "[camera] projection = \"orthographic\" needs view_height (world-space image height)".into(),
                )
            }
        },
    }
    Ok(())
}

fn validate_color(name: &str, c: &[f64; 3]) -> Result<(), String> {
    if !finite3(c) || c.iter().any(|&x| x < 0.0) {
        return Err(format!("{name} must be finite and >= 0 in every channel, got {c:?}"));
    }
    Ok(())
}

fn validate_light(l: &Light) -> Result<Light, String> {
    match l {
        Light::Directional { direction, intensity } => {
            validate_color("intensity", intensity)?;
            let n = (direction[0] * direction[0] + direction[1] * direction[1] + direction[2] * direction[2]).sqrt();
            if !finite3(direction) || !(n > 0.0) || !n.is_finite() {
                return Err(format!("direction must be finite and non-zero, got {direction:?}"));
            }
            Ok(Light::Directional {
                direction: [direction[0] / n, direction[1] / n, direction[2] / n],
                intensity: *intensity,
            })
        }
        Light::Point { position, intensity } => {
            validate_color("intensity", intensity)?;
            if !finite3(position) {
                return Err(format!("position must be finite, got {position:?}"));
            }
            if !in_range3(position) {
                return Err(format!(
                    "position {position:?} is outside the representable range: every coordinate must be at most {MAX_LENGTH:e} (2^511) in magnitude"
                ));
            }
            Ok(l.clone())
        }
    }
}

/// Check one particle's values; the message names the field. Used by every format.
pub fn validate_particle(p: &Particle) -> Result<(), String> {
    if !finite3(&p.center) {
        return Err(format!("center must be finite, got {:?}", p.center));
    }
    if !(p.radius > 0.0 && p.radius.is_finite()) {
        return Err(format!("radius must be finite and > 0, got {}", p.radius));
    }
    if !in_range3(&p.center) {
        return Err(format!(
            "center {:?} is outside the representable range: every coordinate must be at most {MAX_LENGTH:e} (2^511) in magnitude",
            p.center
        ));
    }
    if !(MIN_LENGTH..=MAX_LENGTH).contains(&p.radius) {
        return Err(format!(
            "radius {:e} is outside the representable range [{MIN_LENGTH:e}, {MAX_LENGTH:e}] (2^-511 to 2^511: its square must be a normal f64)",
            p.radius
        ));
    }
    validate_color("color", &p.color)?;
    if !(0.0..=1.0).contains(&p.opacity) {
        return Err(format!("opacity must be in [0, 1], got {}", p.opacity));
    }
    Ok(())
}

fn validate_render(r: &RenderSpec) -> Result<(), String> {
    if let Some(n) = r.quadrature_nodes {
        if !(1..=1024).contains(&n) {
            return Err(format!("[render] quadrature_nodes must be in 1..=1024, got {n}"));
        }
    }
    if let Some(t) = r.tolerance {
        if !(1e-12..1.0).contains(&t) {
            return Err(format!("[render] tolerance must be in [1e-12, 1), got {t}"));
        }
    }
    Ok(())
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
