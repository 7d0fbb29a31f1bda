//! PDB: `ATOM` and `HETATM` records of the Protein Data Bank's fixed-column format
//! (wwPDB Format 3.3, chapter 9).
//!
//! Read per record: `x y z` from columns 31–38, 39–46, 47–54 (required), and the element
//! from columns 77–78. Without an element there, it is taken from the atom name (columns
//! 13–16) by the PDB convention: a name whose first column (13) is blank or a digit holds
//! a one-letter element in column 14 (` CA ` is a carbon); a name starting in column 13
//! holds a two-letter element (`CA  ` is calcium) if columns 13–14 are one, else the
//! letter in column 13. The element, capitalised as usual (`Fe`), is the type for
//! `[particles.types]` and the key into the element table; PDB gives no radius or colour,
//! so both come from there (or the set's defaults). All other records are ignored.
//! `MODEL`/`ENDMDL` blocks are frames; `frame = N` picks the N-th (from 0).

use std::path::Path;

use super::resolve::{FileValues, Resolver, TypeCache};
use super::text::{parse_f64, parse_lines_into, show, trim, Lines};
use super::{FormatError, ParticleSetSpec, ParticleSink, Source};

fn is_atom(line: &[u8]) -> bool {
    line.starts_with(b"ATOM  ") || line.starts_with(b"HETATM") || line == b"ATOM" || line == b"HETATM"
}

/// Columns `a..=b` (1-based, inclusive), clipped to the line.
fn cols(line: &[u8], a: usize, b: usize) -> &[u8] {
    line.get(a - 1..b.min(line.len())).unwrap_or(&[])
}

/// The element of an atom record, capitalised as usual, in a 2-byte buffer.
fn element(line: &[u8]) -> Option<([u8; 2], usize)> {
    let explicit = trim(cols(line, 77, 78));
    let sym: Vec<u8> = if !explicit.is_empty() {
        explicit.to_vec()
    } else {
        let name = cols(line, 13, 16);
        let first = *name.first()?;
        if first == b' ' || first.is_ascii_digit() {
            vec![*name.get(1).filter(|c| c.is_ascii_alphabetic())?]
        } else {
            let two = name.get(..2).filter(|t| t.iter().all(|c| c.is_ascii_alphabetic()));
            match two {
                Some(t) if super::elements::lookup(std::str::from_utf8(t).ok()?).is_some() => t.to_vec(),
                _ => vec![first],
            }
        }
    };
    if sym.is_empty() || sym.len() > 2 || !sym.iter().all(|c| c.is_ascii_alphabetic()) {
        return None;
    }
    let mut buf = [0u8; 2];
    buf[0] = sym[0].to_ascii_uppercase();
    if sym.len() == 2 {
        buf[1] = sym[1].to_ascii_lowercase();
    }
    Some((buf, sym.len()))
}

/// Parse model `frame` of a PDB file into `out`.
pub(crate) fn parse(
    src: &Source<'_>,
    path: &Path,
    spec: &ParticleSetSpec,
    frame: usize,
    out: &mut dyn ParticleSink,
) -> Result<(), FormatError> {
    // PDB's numeric fields are fixed-width record fields, not named columns.
    for (field, column) in ["color_by", "opacity_by"].into_iter().zip(spec.attribute_columns()) {
        if let Some(column) = column {
            return Err(FormatError::NoColumn {
                path: path.to_owned(),
                field,
                column: column.to_owned(),
                available: Vec::new(),
            });
        }
    }
    let data = src.bytes();
    // Find the frame's byte range and first line: a cheap sequential scan of line starts.
    let mut lines = Lines::new(data);
    let mut models = 0;
    let mut range: Option<(usize, u64, usize)> = None;
    let mut open: Option<(usize, u64)> = None;
    let mut released = 0;
    loop {
        let pos = lines.pos;
        if pos - released > super::WINDOW {
            src.release(&data[released..pos]);
            released = pos;
        }
        let Some((line, _)) = lines.next_line() else { break };
        if line.starts_with(b"MODEL") {
            if models == frame {
                open = Some((lines.pos, lines.line));
            }
            models += 1;
        } else if line.starts_with(b"ENDMDL") {
            if let Some((start, first)) = open.take() {
                range = Some((start, first, pos));
                break;
            }
        }
    }
    let (start, first, end) = match (range, open, models) {
        (Some(r), _, _) => r,
        // The last model lacks ENDMDL: it runs to the end.
        (None, Some((start, first)), _) => (start, first, data.len()),
        (None, None, 0) if frame == 0 => (0, 1, data.len()),
        (None, None, m) => {
            return Err(FormatError::FrameOutOfRange {
                path: path.to_owned(),
                frame,
                count: m.max(1),
            })
        }
    };
    let resolver = Resolver::new(src, path, spec, true);
    parse_lines_into(
        src,
        &data[start..end],
        first,
        out,
        is_atom,
        |line, at, cache: &mut TypeCache| {
            let coord = |a, b, axis: &str| {
                let f = trim(cols(line, a, b));
                if line.len() < b {
                    return Err(FormatError::syntax(
                        path,
                        at,
                        format!(
                            "{} record too short: expected {axis} in columns {a}-{b}",
                            show(trim(&line[..6.min(line.len())]))
                        ),
                    ));
                }
                parse_f64(f).ok_or_else(|| {
                    FormatError::syntax(
                        path,
                        at,
                        format!("columns {a}-{b} ({axis}): expected a number, found \"{}\"", show(f)),
                    )
                })
            };
            let center = [coord(31, 38, "x")?, coord(39, 46, "y")?, coord(47, 54, "z")?];
            let (d, name) = match element(line) {
                Some((buf, n)) => (cache.get(&resolver, &buf[..n]), Some(buf)),
                None => (resolver.untyped(), None),
            };
            let name = name
                .as_ref()
                .map(|b| String::from_utf8_lossy(&b[..if b[1] == 0 { 1 } else { 2 }]).into_owned());
            resolver.finish(center, FileValues::default(), &d, name.as_deref(), at)
        },
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use crate::formats::elements::lookup;
    use crate::formats::test_util::*;
    use crate::formats::{FormatError, TypeOverride};
    use proptest::prelude::*;

    fn el(s: &str) -> (f64, [f64; 3]) {
        let e = lookup(s).unwrap();
        (e.vdw_radius, e.color_linear())
    }

    const SAMPLE: &str = "\
HEADER    TEST\n\
REMARK   1 made by hand\n\
ATOM      1  N   ALA A   1      11.104   6.134  -6.504  1.00  0.00           N\n\
ATOM      2  CA  ALA A   1      11.639   6.071  -5.147  1.00  0.00\n\
HETATM    3 CA    CA A 101       1.000   2.000   3.000  1.00  0.00\n\
HETATM    4 FE   HEM A 102      -1.000  -2.000  -3.000  1.00  0.00          FE\n\
TER\n\
END\n";

    #[test]
    fn atoms_and_elements_from_columns_or_names() {
        let ps = load_bytes("a.pdb", SAMPLE.as_bytes(), |_| {}).unwrap();
        let want = [
            ("N", [11.104, 6.134, -6.504]),
            ("C", [11.639, 6.071, -5.147]),
            ("Ca", [1.0, 2.0, 3.0]),
            ("Fe", [-1.0, -2.0, -3.0]),
        ];
        assert_eq!(ps.len(), want.len());
        for (got, (e, c)) in ps.iter().zip(want) {
            let (r, col) = el(e);
            assert_eq!(*got, p(c, r, col, 1.0), "{e}");
        }
    }

    #[test]
    fn models_are_frames_and_crlf_is_fine() {
        let text = "MODEL        1\r\nATOM      1  O   HOH A   1       0.000   0.000   0.000  1.00  0.00           O\r\nENDMDL\r\n\
                    MODEL        2\r\nATOM      1  O   HOH A   1       5.000   5.000   5.000  1.00  0.00           O\r\nENDMDL\r\nEND\r\n";
        let ps = load_bytes("m.pdb", text.as_bytes(), |s| {
            s.frame = Some(1);
            s.types.insert(
                "O".into(),
                TypeOverride {
                    radius: None,
                    color: Some([0.0, 1.0, 0.0]),
                    opacity: Some(0.5),
                },
            );
        })
        .unwrap();
        assert_eq!(ps, vec![p([5.0; 3], 1.52, [0.0, 1.0, 0.0], 0.5)]);
        let e = load_bytes("m.pdb", text.as_bytes(), |s| s.frame = Some(2)).unwrap_err();
        assert!(matches!(e, FormatError::FrameOutOfRange { count: 2, .. }), "{e}");
    }

    #[test]
    fn bad_records_are_reported() {
        for (text, want) in [
            (
                "ATOM      1  N   ALA A   1      11.104   6.1",
                "line 1: ATOM record too short: expected y in columns 39-46",
            ),
            (
                "ATOM      1  N   ALA A   1      11.104   x.134  -6.504\n",
                "columns 39-46 (y): expected a number",
            ),
            (
                "ATOM      1  N   ALA A   1      11.104   6.134  -6.504  1.00  0.00          XX\n",
                "unknown element \"Xx\"",
            ),
        ] {
            let e = load_bytes("a.pdb", text.as_bytes(), |_| {}).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn mutated_files_never_panic(flips in proptest::collection::vec((0usize..SAMPLE.len(), any::<u8>()), 0..6), cut in 0usize..=SAMPLE.len()) {
            let mut bytes = SAMPLE.as_bytes()[..cut].to_vec();
            for (i, b) in flips {
                if i < bytes.len() {
                    bytes[i] = b;
                }
            }
            let _ = load_bytes("a.pdb", &bytes, |_| {});
        }
    }
}
