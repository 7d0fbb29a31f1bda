//! What is wrong with a particle file, and where in it (line, record, byte offset).

use super::*;

/// Where in a file something went wrong.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Location {
    /// A 1-based line number (text formats).
    Line(u64),
    /// A 0-based byte offset (binary formats).
    Byte(u64),
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(l) => write!(f, "line {l}"),
            Location::Byte(b) => write!(f, "byte {b}"),
        }
    }
}

/// What is wrong with a particle file, and where.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("cannot read particle file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The `format` value is unknown, or the format cannot be inferred.
    #[error("{path}: {message}")]
    UnknownFormat { path: PathBuf, message: String },
    /// A `[[particles]]` value (default or `[particles.types]` entry) is out of range.
    #[error("{path}: [[particles]] {message}")]
    Spec { path: PathBuf, message: String },
    /// The file ends before the format says it should.
    #[error("{path}: {at}: file truncated: expected {expected}")]
    Truncated {
        path: PathBuf,
        at: Location,
        expected: String,
    },
    /// A malformed line or record: wrong column count, not a number, a bad header.
    #[error("{path}: {at}: {message}")]
    Syntax {
        path: PathBuf,
        at: Location,
        message: String,
    },
    /// A particle with no radius from the file, `[particles.types]`, the element table or
    /// the set's default.
    #[error("{path}: {at}: {message}")]
    MissingValue {
        path: PathBuf,
        at: Location,
        message: String,
    },
    /// A particle whose values fail [`crate::scene::validate_particle`].
    #[error("{path}: {at}: invalid particle: {message}")]
    InvalidParticle {
        path: PathBuf,
        at: Location,
        message: String,
    },
    /// `color_by` or `opacity_by` names a column the file does not have.
    #[error("{path}: {field} = \"{column}\": the file has no such numeric column; its columns are: {}", if available.is_empty() { "(none)".to_owned() } else { available.join(", ") })]
    NoColumn {
        path: PathBuf,
        field: &'static str,
        column: String,
        available: Vec<String>,
    },
    /// `frame = N` past the file's last frame.
    #[error("{path}: frame {frame} requested, but the file has {count} frame(s) (frames count from 0)")]
    FrameOutOfRange { path: PathBuf, frame: usize, count: usize },
}

impl FormatError {
    pub(crate) fn syntax(path: &Path, at: Location, message: impl Into<String>) -> FormatError {
        FormatError::Syntax {
            path: path.to_owned(),
            at,
            message: message.into(),
        }
    }

    pub(crate) fn truncated(path: &Path, at: Location, expected: impl Into<String>) -> FormatError {
        FormatError::Truncated {
            path: path.to_owned(),
            at,
            expected: expected.into(),
        }
    }
}
