//! A scene as the files it is made of, content-addressed, and the coordinator's
//! streaming scan of them.
//!
//! A distributed render does not send parsed particles (64 bytes each): it sends the
//! scene file and the particle files it names, as they are, each identified by its
//! BLAKE3 hash and verifiable chunk by chunk ([`crate::content`]). [`SceneFiles`] is that
//! list; a worker that already sees a file (a shared file system, the local
//! `kugel render`) checks its hash instead of downloading it.
//!
//! [`scan`] is how the coordinator knows the scene without holding it: it parses the
//! scene file, hashes every file, and streams every particle file through the same
//! parsers the workers use into a bounded sink ([`crate::formats::BatchSink`]) that
//! validates, counts and hashes the particles ([`crate::scene::ContentHasher`]). Its
//! memory is one batch of particles plus one window of the mapped file, whatever the
//! particle count.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::content::FileDigest;
use crate::formats::{self, BatchSink};
use crate::scene::{CameraSpec, ContentHasher, ImageSpec, Light, Particle, RenderSpec, Scene, SceneError, SceneHead};

/// Particles per batch of the streaming scan: 512 Ki particles, 32 MiB.
pub const SCAN_BATCH: usize = 512 << 10;

/// One file of a scene.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SceneFileEntry {
    /// The name to show the user: the scene file's path, or the `file` value of the
    /// `[[particles]]` table as written.
    pub name: String,
    /// The coordinator's absolute path: where a worker on a shared file system finds it.
    pub path: PathBuf,
    pub digest: FileDigest,
}

/// The files of a scene as they are listed: entry 0 is the scene file, then each distinct
/// particle file (by absolute path) once, hashed in chunks when it is first named.
pub(crate) struct FileList {
    files: Vec<SceneFileEntry>,
    index: BTreeMap<PathBuf, u32>,
    chunk_size: u32,
}

impl FileList {
    /// The list of the scene file `name` (at absolute `abs`, of contents `text`).
    pub(crate) fn new(name: &Path, abs: PathBuf, text: &[u8], chunk_size: u32) -> FileList {
        FileList {
            files: vec![SceneFileEntry {
                name: name.display().to_string(),
                path: abs,
                digest: FileDigest::of_bytes(text, chunk_size),
            }],
            index: BTreeMap::new(),
            chunk_size,
        }
    }

    /// The entry of particle file `file` (at absolute `abs`): hashed if it is new.
    pub(crate) fn add(&mut self, file: &Path, abs: PathBuf) -> std::io::Result<u32> {
        if let Some(&k) = self.index.get(&abs) {
            return Ok(k);
        }
        let digest = FileDigest::of_file(file, self.chunk_size)?;
        let k = self.files.len() as u32;
        self.files.push(SceneFileEntry {
            name: file.display().to_string(),
            path: abs.clone(),
            digest,
        });
        self.index.insert(abs, k);
        Ok(k)
    }

    pub(crate) fn into_entries(self) -> Vec<SceneFileEntry> {
        self.files
    }
}

/// The files a scene is made of: entry 0 is the scene file, then each distinct particle
/// file it names.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SceneFiles {
    pub files: Vec<SceneFileEntry>,
    /// For each `[[particles]]` table in order, the index of its file in `files`.
    pub sets: Vec<u32>,
}

impl SceneFiles {
    /// Total bytes of all files.
    pub fn total_bytes(&self) -> u64 {
        self.files.iter().map(|f| f.digest.len).sum()
    }

    /// Check a list received from elsewhere: a scene file first, every set naming a
    /// file, every digest consistent. The error says what is wrong.
    pub fn check(&self) -> Result<(), String> {
        if self.files.is_empty() {
            return Err("the scene's file list is empty".into());
        }
        if let Some(k) = self.sets.iter().find(|&&k| k == 0 || k as usize >= self.files.len()) {
            return Err(format!("a [[particles]] set names file {k} of {}", self.files.len()));
        }
        if let Some(f) = self.files.iter().find(|f| !f.digest.is_consistent()) {
            return Err(format!("the chunk hashes of {} do not match its BLAKE3 hash", f.name));
        }
        Ok(())
    }

    /// Load the scene from local copies of the files, `local[k]` holding `files[k]`
    /// (verified by the caller): the scene file's text, then each set from its file.
    pub fn load(&self, local: &[PathBuf]) -> Result<Scene, SceneError> {
        assert_eq!(local.len(), self.files.len(), "one local path per file");
        let origin = Path::new(&self.files[0].name);
        let text = std::fs::read_to_string(&local[0]).map_err(|source| SceneError::Io {
            path: local[0].clone(),
            source,
        })?;
        let head = SceneHead::parse(&text, origin)?;
        if head.sets.len() != self.sets.len() {
            return Err(SceneError::Invalid {
                path: origin.to_owned(),
                message: format!(
                    "the scene file names {} [[particles]] sets, the job's file list {}",
                    head.sets.len(),
                    self.sets.len()
                ),
            });
        }
        let paths: Vec<PathBuf> = self.sets.iter().map(|&k| local[k as usize].clone()).collect();
        Scene::from_head(head, origin, &paths)
    }
}

/// What the coordinator knows of a scene after [`scan`]: everything but the particles.
#[derive(Clone, Debug)]
pub struct SceneScan {
    pub image: ImageSpec,
    pub camera: CameraSpec,
    pub lights: Vec<Light>,
    pub render: RenderSpec,
    /// `Scene::content_hash` of the scene the files make.
    pub content_hash: blake3::Hash,
    pub particles: u64,
    /// Particles with `Θ > 0` (those with `Θ = 0` are dropped at load) and with `Θ = 1`.
    pub visible: u64,
    pub opaque: u64,
    /// Per channel, the smallest and largest colour of the visible particles (`None`
    /// without any): with the background and the lights, `L_scale` (MODEL.md §6).
    pub color_range: Option<([f64; 3], [f64; 3])>,
    pub files: SceneFiles,
    /// The largest particle buffer the scan held, bytes.
    pub buffer_bytes: usize,
}

impl SceneScan {
    /// `L_scale` of MODEL.md §6 (as `render::l_scale` computes it from a loaded scene).
    pub fn l_scale(&self) -> f64 {
        let mut hi = self.image.background;
        let lights = self.lights.iter().map(|l| l.intensity());
        for c in self.color_range.map(|(_, hi)| hi).into_iter().chain(lights) {
            for k in 0..3 {
                hi[k] = hi[k].max(c[k]);
            }
        }
        hi.iter().fold(0.0f64, |a, &b| a.max(b))
    }
}

/// The most particles a scene may hold: the renderer indexes its spheres with `u32`
/// (the tree's primitive list, the candidate lists), so more would not render.
pub const MAX_PARTICLES: u64 = u32::MAX as u64;

/// Refuse more particles than [`MAX_PARTICLES`], naming the count.
pub fn check_particle_count(n: u64) -> Result<(), String> {
    if n > MAX_PARTICLES {
        return Err(format!(
            "{n} particles: the renderer indexes particles with 32 bits, so a scene holds at most {MAX_PARTICLES}; split the scene or thin the particle files"
        ));
    }
    Ok(())
}

/// Running counts of the scan's sink.
struct Tally {
    hasher: ContentHasher,
    lengths: crate::scene::LengthRange,
    visible: u64,
    opaque: u64,
    color_range: Option<([f64; 3], [f64; 3])>,
}

impl Tally {
    fn add(&mut self, batch: &[Particle]) {
        self.hasher.update(batch);
        self.lengths.add(batch);
        for p in batch {
            if p.opacity > 0.0 {
                self.visible += 1;
                let (lo, hi) = self.color_range.get_or_insert((p.color, p.color));
                for k in 0..3 {
                    lo[k] = lo[k].min(p.color[k]);
                    hi[k] = hi[k].max(p.color[k]);
                }
            }
            if p.opacity == 1.0 {
                self.opaque += 1;
            }
        }
    }
}

/// Scan the scene file at `path`: parse and validate it and every particle file, hash
/// every file in chunks of `chunk_size` and the scene's content, without holding the
/// particles. Errors are the ones `Scene::load` gives for the same scene.
pub fn scan(path: &Path, chunk_size: u32) -> Result<SceneScan, SceneError> {
    scan_with_batch(path, chunk_size, SCAN_BATCH)
}

/// [`scan`] with a given batch size (tests use tiny ones).
pub fn scan_with_batch(path: &Path, chunk_size: u32, batch: usize) -> Result<SceneScan, SceneError> {
    let io = |p: &Path| {
        let p = p.to_owned();
        move |source| SceneError::Io { path: p, source }
    };
    let abs = std::path::absolute(path).map_err(io(path))?;
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let head = SceneHead::parse(&text, path)?;
    let base = abs.parent().unwrap_or(Path::new("/")).to_owned();
    // Parse by the path as `Scene::load` forms it, so that errors read the same.
    let rel_base = path.parent().unwrap_or(Path::new("."));
    let mut files = FileList::new(path, abs.clone(), text.as_bytes(), chunk_size);
    let mut sets = Vec::with_capacity(head.sets.len());
    let mut tally = Tally {
        hasher: ContentHasher::new(&head.image, &head.camera, &head.lights),
        lengths: crate::scene::LengthRange::new(&head.camera, &head.lights),
        visible: 0,
        opaque: 0,
        color_range: None,
    };
    tally.add(&head.inline);
    let mut buffer_bytes = 0;
    for set in &head.sets {
        let (file, abs_file) = (rel_base.join(&set.file), base.join(&set.file));
        let format_err = |source| SceneError::Format {
            path: path.to_owned(),
            source,
        };
        let k = files.add(&file, abs_file).map_err(|source| {
            format_err(formats::FormatError::Io {
                path: file.clone(),
                source,
            })
        })?;
        sets.push(k);
        let mut sink = BatchSink::new(batch, |b: &[Particle]| tally.add(b));
        formats::load_path_into(set, &file, &mut sink).map_err(format_err)?;
        buffer_bytes = buffer_bytes.max(sink.buffer_bytes());
    }
    // A file that changed while it was parsed would make the hashes disagree with what
    // the workers load; hash the particle files again only by size here (cheap), the
    // workers check every byte.
    let files = files.into_entries();
    for f in &files[1..] {
        let len = std::fs::metadata(&f.path).map_err(io(&f.path))?.len();
        if len != f.digest.len {
            return Err(SceneError::Invalid {
                path: path.to_owned(),
                message: format!(
                    "{} changed size while it was read; try again once it is written",
                    f.name
                ),
            });
        }
    }
    let particles = tally.hasher.count();
    let invalid = |message| SceneError::Invalid {
        path: path.to_owned(),
        message,
    };
    check_particle_count(particles).map_err(invalid)?;
    tally.lengths.check(&head.camera).map_err(invalid)?;
    Ok(SceneScan {
        image: head.image,
        camera: head.camera,
        lights: head.lights,
        render: head.render,
        content_hash: tally.hasher.finalize(),
        particles,
        visible: tally.visible,
        opaque: tally.opaque,
        color_range: tally.color_range,
        files: SceneFiles { files, sets },
        buffer_bytes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scan_knows_what_a_load_knows_without_the_particles() {
        let dir = tempfile::tempdir().unwrap();
        let mut csv = String::from("x,y,z,radius,r,g,b,opacity\n");
        for i in 0..3000 {
            csv.push_str(&format!("{i},0,0,0.5,0.{},0.5,2,{}\n", i % 10, [0.0, 0.5, 1.0][i % 3]));
        }
        std::fs::write(dir.path().join("p.csv"), &csv).unwrap();
        let scene_path = dir.path().join("s.toml");
        std::fs::write(
            &scene_path,
            r#"
            [image]
            width = 4
            height = 3
            [camera]
            eye = [0.0, 0.0, 10.0]
            look_at = [0.0, 0.0, 0.0]
            [[light]]
            kind = "point"
            position = [1.0, 2.0, 3.0]
            intensity = [3.0, 1.0, 1.0]
            [[particle]]
            center = [0.0, 0.0, 0.0]
            radius = 1.0
            color = [0.1, 0.2, 0.3]
            opacity = 0.5
            [[particles]]
            file = "p.csv"
            [[particles]]
            file = "p.csv"
            opacity = 0.25
            "#,
        )
        .unwrap();
        let scene = Scene::load(&scene_path).unwrap();
        let s = scan_with_batch(&scene_path, 1024, 100).unwrap();
        assert_eq!(s.content_hash, scene.content_hash());
        assert_eq!(s.particles, scene.particles.len() as u64);
        assert_eq!(
            s.visible,
            scene.particles.iter().filter(|p| p.opacity > 0.0).count() as u64
        );
        assert_eq!(
            s.opaque,
            scene.particles.iter().filter(|p| p.opacity == 1.0).count() as u64
        );
        assert_eq!(s.l_scale(), crate::render::l_scale(&scene));
        assert!(s.buffer_bytes <= 100 * 64, "{}", s.buffer_bytes);
        // The scene file and one particle file (named twice), hashed as b3sum would.
        assert_eq!(s.files.files.len(), 2);
        assert_eq!(s.files.sets, vec![1, 1]);
        assert_eq!(s.files.files[1].digest.hash(), blake3::hash(csv.as_bytes()));
        s.files.check().unwrap();
        // Loading from the listed files gives the same scene.
        let local: Vec<PathBuf> = s.files.files.iter().map(|f| f.path.clone()).collect();
        assert_eq!(s.files.load(&local).unwrap().content_hash(), scene.content_hash());
    }

    #[test]
    fn more_particles_than_a_u32_index_are_refused_by_count() {
        assert!(check_particle_count(MAX_PARTICLES).is_ok());
        let e = check_particle_count(MAX_PARTICLES + 1).unwrap_err();
        assert!(
            e.contains("4294967296 particles") && e.contains("at most 4294967295"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_particle_file_fails_the_scan_as_it_fails_a_load() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("p.csv"), "x,y,z,radius\n1,2,3,0.5\n1,2,nan,0.5\n").unwrap();
        let scene_path = dir.path().join("s.toml");
        std::fs::write(
            &scene_path,
            "[image]\nwidth = 2\nheight = 2\n[camera]\neye = [0.0, 0.0, 5.0]\nlook_at = [0.0, 0.0, 0.0]\n[[particles]]\nfile = \"p.csv\"\n",
        )
        .unwrap();
        let e = scan(&scene_path, 1024).unwrap_err().to_string();
        assert_eq!(e, Scene::load(&scene_path).unwrap_err().to_string());
        assert!(e.contains("p.csv") && e.contains("line 3"), "{e}");
    }
}
