//! Particle files: the formats simulation codes write, turned into [`Particle`]s.
//!
//! A `[[particles]]` table in the scene names a file, its format and the defaults for
//! what the file does not give (radius, colour, opacity), with optional per-type
//! overrides.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::scene::Particle;

/// A `[[particles]]` table: one particle set read from a file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParticleSetSpec {
    /// `file`: path, required; relative paths start at the scene file's folder.
    pub file: PathBuf,
    /// `format`: optional; inferred from the extension or the content.
    #[serde(default)]
    pub format: Option<String>,
    /// `radius`: default radius for particles the file gives none for.
    #[serde(default)]
    pub radius: Option<f64>,
    /// `color`: default colour, linear RGB.
    #[serde(default)]
    pub color: Option<[f64; 3]>,
    /// `opacity`: default `Θ_max`.
    #[serde(default)]
    pub opacity: Option<f64>,
    /// `frame`: which frame of a multi-frame file (0-based); default 0.
    #[serde(default)]
    pub frame: Option<usize>,
    /// `[particles.types]`: per type or element overrides.
    #[serde(default)]
    pub types: BTreeMap<String, TypeOverride>,
}

/// Per-type values in `[particles.types]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TypeOverride {
    #[serde(default)]
    pub radius: Option<f64>,
    #[serde(default)]
    pub color: Option<[f64; 3]>,
    #[serde(default)]
    pub opacity: Option<f64>,
}

/// What is wrong with a particle file, and where.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

/// Read one particle set. Every particle returned has passed
/// [`crate::scene::validate_particle`].
pub fn load_set(spec: &ParticleSetSpec, base_dir: &Path) -> Result<Vec<Particle>, FormatError> {
    let path = base_dir.join(&spec.file);
    Err(FormatError::Invalid {
        path,
        message: "particle files are not supported by this build yet".into(),
    })
}
