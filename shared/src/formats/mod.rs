//! Particle files: the formats simulation codes write, turned into [`Particle`]s.
//!
//! A `[[particles]]` table in the scene names a file, its format and the defaults for
//! what the file does not give (radius, colour, opacity), with optional per-type
//! overrides. One module per format:
//!
//! - [`xyz`]: XYZ and extended XYZ (`Properties=`), multi-frame.
//! - [`lammps`]: LAMMPS text dumps (`ITEM: ATOMS`, any column order, scaled coordinates,
//!   triclinic boxes), multi-frame.
//! - [`pdb`]: PDB `ATOM`/`HETATM` records, `MODEL` frames.
//! - [`csv`]: comma-separated values with a header line.
//! - [`ply`]: PLY vertices, ASCII and binary of either byte order.
//! - [`mmpld`]: MegaMol's binary particle lists, versions 1.0 to 1.3.
//!
//! [`elements`] holds the element table, `resolve` the precedence rules (file value,
//! then `[particles.types]`, then the element table, then the set's defaults) and `text`
//! the parallel line parser the text formats share; `spec` is the scene's table,
//! `format` the formats and how a file's is told, `error` what can be wrong with a file,
//! `input` its memory-mapped bytes. `docs/FORMATS.md` is the user's reference.
//!
//! Files are memory-mapped and parsed into a [`ParticleSink`] in file order (the order is
//! the renderer's tie-breaker, MODEL.md §8), window by window; text formats parse line
//! chunks on all cores. A `Vec<Particle>` sink gets the particles straight into its
//! spare capacity (no intermediate copy; [`load_set_into`] appends nothing on error); a
//! bounded [`BatchSink`] sees them in batches of constant size, for validating and
//! hashing a scene of any size without holding it.

pub mod csv;
pub mod elements;
mod error;
mod format;
mod input;
pub mod lammps;
pub mod mmpld;
pub mod pdb;
pub mod ply;
mod resolve;
pub mod sink;
mod spec;
mod text;
pub mod xyz;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::scene::Particle;

pub use error::{FormatError, Location};
pub(crate) use format::detect;
pub use format::Format;
pub(crate) use input::{open_regular, Input, Source, WINDOW};
pub use resolve::{RangeProbe, DEFAULT_COLOR, DEFAULT_OPACITY};
pub use sink::{BatchSink, ParticleSink};
pub use spec::{FrameSeek, ParticleSetSpec, TypeOverride};

/// Read one particle set. Every particle returned has passed
/// [`crate::scene::validate_particle`].
pub fn load_set(spec: &ParticleSetSpec, base_dir: &Path) -> Result<Vec<Particle>, FormatError> {
    let mut out = Vec::new();
    load_set_into(spec, base_dir, &mut out)?;
    Ok(out)
}

/// Read one particle set and append it to `out`, in file order, without an intermediate
/// copy. On error `out` is left as it was. A `color_by` or `opacity_by` without its range
/// gets the data's range of this read (a first pass over the file gathers it).
pub fn load_set_into(spec: &ParticleSetSpec, base_dir: &Path, out: &mut Vec<Particle>) -> Result<(), FormatError> {
    let path = base_dir.join(&spec.file);
    let filled;
    let spec = if needs_ranges(spec) {
        let [c, o] = attribute_ranges_at(spec, &path)?;
        filled = with_ranges(spec, [c.or(spec.color_range), o.or(spec.opacity_range)]);
        &filled
    } else {
        spec
    };
    let before = out.len();
    let result = load_path_probing(spec, &path, None, out);
    if result.is_err() {
        out.truncate(before);
        out.shrink_to(before);
    }
    result
}

/// Whether `color_by` or `opacity_by` lacks its range.
pub fn needs_ranges(spec: &ParticleSetSpec) -> bool {
    (spec.color_by.is_some() && spec.color_range.is_none())
        || (spec.opacity_by.is_some() && spec.opacity_range.is_none())
}

/// `spec` with these ranges for `color_by` and `opacity_by` (where given).
pub fn with_ranges(spec: &ParticleSetSpec, ranges: [Option<[f64; 2]>; 2]) -> ParticleSetSpec {
    let mut s = spec.clone();
    if s.color_by.is_some() {
        s.color_range = ranges[0].or(Some([0.0, 0.0]));
    }
    if s.opacity_by.is_some() {
        s.opacity_range = ranges[1].or(Some([0.0, 0.0]));
    }
    s
}

/// The data's `[min, max]` of the `color_by` and `opacity_by` columns in the set's frame
/// (`None` for a column not asked for, or a frame without particles). Reads the file.
pub fn attribute_ranges(spec: &ParticleSetSpec, base_dir: &Path) -> Result<[Option<[f64; 2]>; 2], FormatError> {
    attribute_ranges_at(spec, &base_dir.join(&spec.file))
}

fn attribute_ranges_at(spec: &ParticleSetSpec, path: &Path) -> Result<[Option<[f64; 2]>; 2], FormatError> {
    let probe = RangeProbe::default();
    // The particles of this read are not kept: a bounded sink that drops each batch.
    let mut discard = BatchSink::new(1 << 16, |_: &[Particle]| {});
    load_path_probing(spec, path, Some(&probe), &mut discard)?;
    let asked = spec.attribute_columns();
    Ok([0, 1].map(|slot| asked[slot].and(probe.range(slot))))
}

/// Read one particle set from `path` (the set's `file`, already resolved) into any sink,
/// in file order. On error, particles of earlier windows may have reached the sink. A
/// `color_by` or `opacity_by` without its range gets the data's range of this read (a
/// first pass over the file, into a bounded sink, gathers it).
pub fn load_path_into(spec: &ParticleSetSpec, path: &Path, out: &mut dyn ParticleSink) -> Result<(), FormatError> {
    if needs_ranges(spec) {
        let [c, o] = attribute_ranges_at(spec, path)?;
        let filled = with_ranges(spec, [c.or(spec.color_range), o.or(spec.opacity_range)]);
        return load_path_probing(&filled, path, None, out);
    }
    load_path_probing(spec, path, None, out)
}

/// [`load_path_into`] as written (no range filled in), recording the attribute columns'
/// range in `probe` if given.
fn load_path_probing(
    spec: &ParticleSetSpec,
    path: &Path,
    probe: Option<&RangeProbe>,
    out: &mut dyn ParticleSink,
) -> Result<(), FormatError> {
    resolve::validate_spec(spec, path)?;
    let input = Input::open(path)?;
    let src = input.source_probing(probe);
    let data = src.bytes();
    let format = detect(spec, path, data)?;
    let frame = spec.frame.unwrap_or(0);
    match format {
        Format::Xyz => xyz::parse(&src, path, spec, frame, out),
        Format::LammpsDump => lammps::parse(&src, path, spec, frame, out),
        Format::Pdb => pdb::parse(&src, path, spec, frame, out),
        Format::Csv => single_frame(path, frame).and_then(|_| csv::parse(&src, path, spec, out)),
        Format::Ply => single_frame(path, frame).and_then(|_| ply::parse(&src, path, spec, out)),
        Format::Mmpld => mmpld::parse(&src, path, spec, frame, out),
    }
}

/// What a particle file offers: its format, frame count and numeric columns.
#[derive(Clone, Debug, PartialEq)]
pub struct FileInfo {
    pub path: PathBuf,
    pub format: Format,
    /// Frames in the file (1 for single-frame formats).
    pub frames: usize,
    /// The numeric columns of frame 0 that `color_by` and `opacity_by` can name.
    pub columns: Vec<String>,
    /// Where each frame starts (LAMMPS dumps and XYZ files; empty for other formats).
    pub seeks: Vec<FrameSeek>,
}

/// Describe the file of a `[[particles]]` table (relative to `base_dir`).
///
/// Both facts come from the parsers themselves, so they agree with what a render reads:
/// the parsers bind `color_by` right after reading a frame's header, so asking for a
/// column no file can have stops there with the list of columns the header offers (no
/// particle is read); asking for a frame past any file's end walks the frames without
/// parsing their particles and reports how many there are.
pub fn describe(spec: &ParticleSetSpec, base_dir: &Path) -> Result<FileInfo, FormatError> {
    let path = base_dir.join(&spec.file);
    let format = {
        let input = Input::open(&path)?;
        detect(spec, &path, input.source().bytes())?
    };
    let mut probe = spec.clone();
    probe.color_by = Some("\u{0}kugel: list the columns".into());
    probe.color_range = None;
    probe.colormap = None;
    probe.opacity_by = None;
    probe.opacity_range = None;
    probe.frame = Some(0);
    let columns = match load_path_probing(&probe, &path, None, &mut Vec::new()) {
        Err(FormatError::NoColumn { available, .. }) => available,
        Err(e) => return Err(e),
        // No header was read (an empty PDB model, say): no columns.
        Ok(()) => Vec::new(),
    };
    let frames = if matches!(format, Format::Csv | Format::Ply) {
        1
    } else {
        let mut probe = spec.clone();
        probe.color_by = None;
        probe.opacity_by = None;
        probe.color_range = None;
        probe.opacity_range = None;
        probe.colormap = None;
        probe.frame = Some(usize::MAX);
        match load_path_probing(&probe, &path, None, &mut Vec::new()) {
            Err(FormatError::FrameOutOfRange { count, .. }) => count,
            Err(e) => return Err(e),
            Ok(()) => {
                return Err(FormatError::Spec {
                    path,
                    message: "the file reports more frames than can be counted".into(),
                })
            }
        }
    };
    let seeks = match format {
        Format::LammpsDump | Format::Xyz => {
            let input = Input::open(&path)?;
            let data = input.source().bytes();
            if format == Format::Xyz {
                xyz::frame_starts(data)
            } else {
                lammps::frame_starts(data)
            }
        }
        _ => Vec::new(),
    };
    Ok(FileInfo {
        path,
        format,
        frames,
        columns,
        seeks,
    })
}

/// Parse `count` fixed-size binary records of `stride` bytes starting at `data[0]` (file
/// offset `base`) in parallel, passing one particle per record to `out` in order, one
/// window (at most [`WINDOW`] bytes and [`ParticleSink::batch_limit`] records) at a
/// time. `data` must hold `count * stride` bytes. On error the earliest failing record's
/// error is returned, and the failing window is not committed.
pub(crate) fn parse_fixed_into<F>(
    src: &Source<'_>,
    data: &[u8],
    base: u64,
    stride: usize,
    count: usize,
    out: &mut dyn ParticleSink,
    parse: F,
) -> Result<(), FormatError>
where
    F: Fn(&[u8], Location) -> Result<Particle, FormatError> + Sync,
{
    use rayon::prelude::*;
    const CHUNK: usize = 16 << 10;
    debug_assert!(data.len() >= count * stride);
    out.reserve(count);
    let per_window = WINDOW
        .checked_div(stride)
        .map_or(count, |n| n.max(1))
        .min(out.batch_limit())
        .max(1);
    let mut first = 0;
    while first < count {
        let n = per_window.min(count - first);
        let slots = out.batch(n);
        let results: Vec<Result<(), FormatError>> = slots
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(c, slots)| {
                for (k, slot) in slots.iter_mut().enumerate() {
                    let i = first + c * CHUNK + k;
                    let rec = &data[i * stride..(i + 1) * stride];
                    slot.write(parse(rec, Location::Byte(base + (i * stride) as u64))?);
                }
                Ok(())
            })
            .collect();
        if let Some(e) = results.into_iter().find_map(Result::err) {
            return Err(e);
        }
        // Every one of the `n` slots was written above (all chunks succeeded).
        out.commit(n);
        src.release(&data[first * stride..(first + n) * stride]);
        first += n;
    }
    Ok(())
}

fn single_frame(path: &Path, frame: usize) -> Result<(), FormatError> {
    if frame == 0 {
        Ok(())
    } else {
        Err(FormatError::FrameOutOfRange {
            path: path.to_owned(),
            frame,
            count: 1,
        })
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    //! Helpers the format tests share.

    use super::*;

    /// A set with the given file and no defaults.
    pub fn spec(file: &Path) -> ParticleSetSpec {
        ParticleSetSpec {
            file: file.to_owned(),
            ..ParticleSetSpec::default()
        }
    }

    /// Write `bytes` to `name` in a fresh temp dir and load it with `edit` applied to the spec.
    pub fn load_bytes(
        name: &str,
        bytes: &[u8],
        edit: impl FnOnce(&mut ParticleSetSpec),
    ) -> Result<Vec<Particle>, FormatError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let mut s = spec(Path::new(name));
        edit(&mut s);
        load_set(&s, dir.path())
    }

    pub fn p(center: [f64; 3], radius: f64, color: [f64; 3], opacity: f64) -> Particle {
        Particle {
            center,
            radius,
            color,
            opacity,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::*;
    use super::*;

    #[test]
    fn unknown_format_name_is_an_error() {
        let e = load_bytes("a.txt", b"x,y,z\n0,0,0\n", |s| s.format = Some("vtk".into())).unwrap_err();
        assert!(matches!(e, FormatError::UnknownFormat { .. }), "{e}");
        assert!(e.to_string().contains("\"vtk\""), "{e}");
    }

    #[test]
    fn format_is_sniffed_without_extension() {
        let ps = load_bytes("points", b"x,y,z,radius\n1,2,3,0.5\n", |_| {}).unwrap();
        assert_eq!(ps, vec![p([1.0, 2.0, 3.0], 0.5, DEFAULT_COLOR, DEFAULT_OPACITY)]);
        let e = load_bytes("points", b"hello world\n", |_| {}).unwrap_err();
        assert!(matches!(e, FormatError::UnknownFormat { .. }), "{e}");
    }

    #[test]
    fn missing_file_is_an_io_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let e = load_set(&spec(Path::new("nope.csv")), dir.path()).unwrap_err();
        assert!(matches!(e, FormatError::Io { .. }));
        assert!(e.to_string().contains("nope.csv"), "{e}");
    }

    #[test]
    fn errors_leave_the_output_untouched() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.csv"), "x,y,z,radius\n1,2,3,1\n4,5,x,1\n").unwrap();
        let mut out = vec![p([0.0; 3], 1.0, [1.0; 3], 1.0)];
        let e = load_set_into(&spec(Path::new("a.csv")), dir.path(), &mut out).unwrap_err();
        assert!(e.to_string().contains("line 3"), "{e}");
        assert_eq!(out.len(), 1);
    }

    #[test]
    fn fixed_records_cross_windows_in_order() {
        // 20 000 records of 8 bytes span three windows under test.
        let n = 20_000;
        let data: Vec<u8> = (0..n).flat_map(|i| (i as f64).to_le_bytes()).collect();
        let parse = |r: &[u8], at: Location| {
            let x = f64::from_le_bytes(r.try_into().unwrap());
            if x == 15_000.5 {
                return Err(FormatError::syntax(Path::new("f"), at, "bad"));
            }
            Ok(p([x, 0.0, 0.0], 1.0, [1.0; 3], 1.0))
        };
        let mut out = vec![p([-1.0; 3], 1.0, [1.0; 3], 1.0)];
        parse_fixed_into(&Source::in_memory(&data), &data, 100, 8, n, &mut out, parse).unwrap();
        assert_eq!(out.len(), n + 1);
        assert!(out[1..].iter().enumerate().all(|(i, q)| q.center[0] == i as f64));
        // An error in the second window: the first reached the sink, the second did not.
        let mut data = data;
        data[15_000 * 8..15_001 * 8].copy_from_slice(&15_000.5f64.to_le_bytes());
        let mut out = vec![p([-1.0; 3], 1.0, [1.0; 3], 1.0)];
        let e = parse_fixed_into(&Source::in_memory(&data), &data, 100, 8, n, &mut out, parse).unwrap_err();
        assert!(
            matches!(e, FormatError::Syntax { at: Location::Byte(b), .. } if b == 100 + 15_000 * 8),
            "{e}"
        );
        assert_eq!(out.len(), 1 + WINDOW / 8);
    }

    #[test]
    fn a_bounded_sink_gets_the_same_particles_in_small_batches() {
        let dir = tempfile::tempdir().unwrap();
        let mut csv = String::from("x,y,z,radius\n");
        let mut ply = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float radius\nend_header\n",
            20_000
        )
        .into_bytes();
        for i in 0..20_000 {
            csv.push_str(&format!("{i},0,{},0.5\n", i % 7));
            for v in [i as f32, 1.0, 2.0, 0.25] {
                ply.extend_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(dir.path().join("a.csv"), &csv).unwrap();
        std::fs::write(dir.path().join("a.ply"), &ply).unwrap();
        for name in ["a.csv", "a.ply"] {
            let whole = load_set(&spec(Path::new(name)), dir.path()).unwrap();
            let (mut got, mut batches, mut largest) = (Vec::new(), 0, 0);
            let mut sink = BatchSink::new(7, |b: &[Particle]| {
                got.extend_from_slice(b);
                batches += 1;
                largest = largest.max(b.len());
            });
            load_path_into(&spec(Path::new(name)), &dir.path().join(name), &mut sink).unwrap();
            drop(sink);
            assert_eq!(got, whole, "{name}");
            assert!(
                largest <= 7 && batches >= 20_000 / 7,
                "{name}: {batches} batches, largest {largest}"
            );
        }
        // Lines shorter than any valid record (here invalid ones) still fit the batches:
        // the window is split, and the error names the first bad line.
        std::fs::write(
            dir.path().join("b.csv"),
            format!("x,y,z,radius\n{}", "1\n".repeat(1000)),
        )
        .unwrap();
        let mut sink = BatchSink::new(3, |_: &[Particle]| {});
        let e = load_path_into(&spec(Path::new("b.csv")), &dir.path().join("b.csv"), &mut sink).unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
    }

    #[test]
    fn frame_past_a_single_frame_format_is_an_error() {
        let e = load_bytes("a.csv", b"x,y,z,radius\n1,2,3,1\n", |s| s.frame = Some(1)).unwrap_err();
        assert!(
            matches!(e, FormatError::FrameOutOfRange { frame: 1, count: 1, .. }),
            "{e}"
        );
    }
}
