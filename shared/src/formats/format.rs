//! The particle file formats, and how a file's format is told (the set's `format`, else
//! the file's extension, else its first bytes).

use super::*;

/// The particle-file formats Kugel reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Xyz,
    LammpsDump,
    Pdb,
    Csv,
    Ply,
    Mmpld,
}

impl Format {
    pub const ALL: [Format; 6] = [
        Format::Xyz,
        Format::LammpsDump,
        Format::Pdb,
        Format::Csv,
        Format::Ply,
        Format::Mmpld,
    ];

    /// The canonical name, as written in `format = "..."`.
    pub fn name(self) -> &'static str {
        match self {
            Format::Xyz => "xyz",
            Format::LammpsDump => "lammps-dump",
            Format::Pdb => "pdb",
            Format::Csv => "csv",
            Format::Ply => "ply",
            Format::Mmpld => "mmpld",
        }
    }

    /// Parse a `format` value (case-insensitive). Aliases: `extxyz`, `lammps`,
    /// `lammpstrj`.
    pub fn from_name(name: &str) -> Option<Format> {
        match name.to_ascii_lowercase().as_str() {
            "xyz" | "extxyz" => Some(Format::Xyz),
            "lammps-dump" | "lammps" | "lammpstrj" => Some(Format::LammpsDump),
            "pdb" => Some(Format::Pdb),
            "csv" => Some(Format::Csv),
            "ply" => Some(Format::Ply),
            "mmpld" => Some(Format::Mmpld),
            _ => None,
        }
    }

    /// The format a file extension implies, if any.
    pub fn from_extension(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "xyz" | "extxyz" => Some(Format::Xyz),
            "dump" | "lammpstrj" | "lammps" => Some(Format::LammpsDump),
            "pdb" | "ent" => Some(Format::Pdb),
            "csv" => Some(Format::Csv),
            "ply" => Some(Format::Ply),
            "mmpld" => Some(Format::Mmpld),
            _ => None,
        }
    }

    /// Guess the format from the first bytes of a file.
    pub fn sniff(data: &[u8]) -> Option<Format> {
        if data.starts_with(b"MMPLD\0") {
            return Some(Format::Mmpld);
        }
        if data.starts_with(b"ply\n") || data.starts_with(b"ply\r\n") {
            return Some(Format::Ply);
        }
        if data.starts_with(b"ITEM:") {
            return Some(Format::LammpsDump);
        }
        let first = data.split(|&b| b == b'\n').next().unwrap_or(b"");
        let first = text::trim(first);
        if !first.is_empty() && first.iter().all(|b| b.is_ascii_digit()) {
            return Some(Format::Xyz);
        }
        for tag in [
            &b"ATOM  "[..],
            b"HETATM",
            b"HEADER",
            b"REMARK",
            b"CRYST1",
            b"MODEL ",
            b"TITLE ",
        ] {
            if first.starts_with(tag) {
                return Some(Format::Pdb);
            }
        }
        if first.contains(&b',') {
            return Some(Format::Csv);
        }
        None
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The set's format: `format = "..."`, else the extension, else the first bytes.
pub(crate) fn detect(spec: &ParticleSetSpec, path: &Path, data: &[u8]) -> Result<Format, FormatError> {
    match &spec.format {
        Some(name) => Format::from_name(name).ok_or_else(|| FormatError::UnknownFormat {
            path: path.to_owned(),
            message: format!(
                "unknown format \"{name}\"; expected one of {}",
                Format::ALL.map(|f| format!("\"{f}\"")).join(", ")
            ),
        }),
        None => Format::from_extension(path)
            .or_else(|| Format::sniff(data))
            .ok_or_else(|| FormatError::UnknownFormat {
                path: path.to_owned(),
                message: "cannot infer the format from the extension or the content; set format = \"...\" in the [[particles]] table".into(),
            }),
    }
}
