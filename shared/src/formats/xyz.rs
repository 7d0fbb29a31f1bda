//! XYZ and extended XYZ.
//!
//! A frame is a line with the atom count `N`, a comment line, and `N` atom lines; frames
//! follow each other. Plain XYZ atom lines are `species x y z`, with further columns
//! ignored. Extended XYZ (as written by ASE, OVITO, QUIP) puts key=value pairs on the
//! comment line; `Properties=name:type:count:...` names the columns. Kugel reads:
//!
//! | property                          | meaning                                   |
//! |-----------------------------------|-------------------------------------------|
//! | `pos:R:3`                         | centre, required                          |
//! | `species`/`element`/`symbol:S:1`  | element symbol (element table applies)    |
//! | `type:S:1` or `type:I:1`          | type, if there is no species              |
//! | `radius`/`radii:R:1`              | per-atom radius                           |
//! | `diameter:R:1`                    | per-atom diameter                         |
//! | `color`/`colour`/`colors:R:3`     | linear RGB; with `:R:4` the fourth is opacity |
//! | `opacity`/`alpha:R:1`             | `Θ_max`                                   |
//!
//! Other properties are skipped by their count. Types are element symbols, so the element
//! table applies (XYZ is atomistic). `frame = N` picks the N-th frame (from 0).

use std::path::Path;

use super::resolve::Resolver;
use super::text::{parse_rows_into, show, trim, Layout, Lines, Role};
use super::{FormatError, FrameSeek, Location, ParticleSetSpec, ParticleSink, Source};

/// Parse frame `frame` of an XYZ file into `out`.
pub(crate) fn parse(
    src: &Source<'_>,
    path: &Path,
    spec: &ParticleSetSpec,
    frame: usize,
    out: &mut dyn ParticleSink,
) -> Result<(), FormatError> {
    let data = src.bytes();
    let start = FrameSeek::for_frame(spec.seek, frame, data.len());
    let mut lines = Lines::new(data);
    lines.pos = start.byte;
    lines.line = start.line;
    let mut index = start.index;
    loop {
        // The count line; at the end of the data, the frame does not exist.
        let (count_line, n_line) = loop {
            match lines.next_line() {
                Some((l, n)) if !trim(l).is_empty() => break (l, n),
                Some(_) => {}
                None if index == 0 => {
                    return Err(FormatError::truncated(
                        path,
                        Location::Line(lines.line),
                        "the atom count on the first line",
                    ))
                }
                None => {
                    return Err(FormatError::FrameOutOfRange {
                        path: path.to_owned(),
                        frame,
                        count: index,
                    })
                }
            }
        };
        let count: usize = std::str::from_utf8(trim(count_line))
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| {
                FormatError::syntax(
                    path,
                    Location::Line(n_line),
                    format!(
                        "expected the atom count of frame {index}, found \"{}\"",
                        show(count_line)
                    ),
                )
            })?;
        let Some((comment, _)) = lines.next_line() else {
            return Err(FormatError::truncated(
                path,
                Location::Line(lines.line),
                "the comment line after the atom count",
            ));
        };
        let first = lines.line;
        let Some(range) = lines.skip_releasing(count, Some(src)) else {
            return Err(FormatError::truncated(
                path,
                Location::Line(n_line),
                format!("{count} atom lines in frame {index}"),
            ));
        };
        if index == frame {
            let mut layout =
                layout_from_comment(comment).map_err(|m| FormatError::syntax(path, Location::Line(n_line + 1), m))?;
            layout.bind_attributes(spec, path)?;
            let resolver = Resolver::new(src, path, spec, true);
            parse_rows_into(
                src,
                &data[range],
                first,
                out,
                &layout,
                &resolver,
                false,
                |_| true,
                &|p| p,
            )?;
            // What follows must be the next frame's count line (or nothing): a count
            // smaller than the atom lines is refused here as the scan of every frame
            // refuses it, whichever path reads the file.
            let next = loop {
                match lines.next_line() {
                    Some((l, _)) if trim(l).is_empty() => {}
                    other => break other,
                }
            };
            if let Some((l, n)) = next {
                let is_count = std::str::from_utf8(trim(l)).is_ok_and(|s| s.parse::<usize>().is_ok());
                if !is_count {
                    return Err(FormatError::syntax(
                        path,
                        Location::Line(n),
                        format!(
                            "expected the atom count of frame {}, found \"{}\" (does frame {index} have more than the {count} atom lines its count says?)",
                            index + 1,
                            show(l)
                        ),
                    ));
                }
            }
            return Ok(());
        }
        index += 1;
    }
}

/// Where each frame starts (the line before its atom count, blank lines included). A scan
/// of line ends only; it stops at the first thing it cannot follow.
pub(crate) fn frame_starts(data: &[u8]) -> Vec<FrameSeek> {
    let mut starts = Vec::new();
    let mut lines = Lines::new(data);
    loop {
        let (byte, line) = (lines.pos, lines.line);
        let count = loop {
            match lines.next_line() {
                Some((l, _)) if trim(l).is_empty() => {}
                Some((l, _)) => break std::str::from_utf8(trim(l)).ok().and_then(|s| s.parse::<usize>().ok()),
                None => break None,
            }
        };
        let Some(count) = count else { break };
        if lines.next_line().is_none() || lines.skip(count).is_none() {
            break;
        }
        starts.push(FrameSeek {
            index: starts.len(),
            byte,
            line,
        });
    }
    if starts.is_empty() {
        starts.push(FrameSeek::default());
    }
    starts
}

/// The column layout of a frame: from `Properties=` if the comment has one, else plain.
pub(crate) fn layout_from_comment(comment: &[u8]) -> Result<Layout, String> {
    let Some(props) = key_values(comment)
        .into_iter()
        .find(|(k, _)| k.eq_ignore_ascii_case("properties"))
        .map(|(_, v)| v)
    else {
        let mut l = Layout::new(
            vec![Role::Type, Role::X, Role::Y, Role::Z],
            ["species", "x", "y", "z"].map(String::from).to_vec(),
        );
        l.allow_extra = true;
        return Ok(l);
    };
    let parts: Vec<&str> = props.split(':').collect();
    if !parts.len().is_multiple_of(3) {
        return Err(format!("Properties=\"{props}\": expected name:type:count triples"));
    }
    let mut roles = Vec::new();
    let mut names = Vec::new();
    let mut numeric = Vec::new();
    let has_species = parts
        .chunks(3)
        .any(|c| matches!(c[0].to_ascii_lowercase().as_str(), "species" | "element" | "symbol"));
    for c in parts.chunks(3) {
        let (name, ty) = (c[0].to_ascii_lowercase(), c[1].to_ascii_uppercase());
        let n: usize = c[2]
            .parse()
            .map_err(|_| format!("Properties: count of \"{}\" is not an integer: \"{}\"", c[0], c[2]))?;
        if n == 0 || n > 1024 {
            return Err(format!(
                "Properties: count of \"{}\" must be in 1..=1024, got {n}",
                c[0]
            ));
        }
        if !matches!(ty.as_str(), "R" | "I" | "S" | "L") {
            return Err(format!(
                "Properties: type of \"{}\" must be R, I, S or L, got \"{}\"",
                c[0], c[1]
            ));
        }
        let real = ty == "R" || ty == "I";
        let want: Option<&[Role]> = match (name.as_str(), n) {
            ("pos", 3) if real => Some(&[Role::X, Role::Y, Role::Z]),
            ("species" | "element" | "symbol", 1) => Some(&[Role::Type]),
            ("type", 1) if !has_species => Some(&[Role::Type]),
            ("radius" | "radii", 1) if real => Some(&[Role::Radius]),
            ("diameter", 1) if real => Some(&[Role::Diameter]),
            ("color" | "colour" | "colors" | "colours", 3) if real => Some(&[Role::Red, Role::Green, Role::Blue]),
            ("color" | "colour" | "colors" | "colours", 4) if real => {
                Some(&[Role::Red, Role::Green, Role::Blue, Role::Opacity])
            }
            ("opacity" | "alpha", 1) if real => Some(&[Role::Opacity]),
            _ => None,
        };
        match want {
            Some(rs) => roles.extend_from_slice(rs),
            None => roles.extend(std::iter::repeat_n(Role::Skip, n)),
        }
        numeric.extend(std::iter::repeat_n(real, n));
        for k in 0..n {
            names.push(if n == 1 {
                c[0].to_owned()
            } else {
                format!("{}[{k}]", c[0])
            });
        }
    }
    let mut layout = Layout::new(roles, names);
    layout.numeric = numeric;
    layout
        .check()
        .map_err(|m| format!("Properties=\"{props}\": {m} (expected pos:R:3)"))?;
    Ok(layout)
}

/// `key=value` pairs of an extended XYZ comment line; values may be double-quoted.
fn key_values(line: &[u8]) -> Vec<(String, String)> {
    let s = String::from_utf8_lossy(line);
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        while i < b.len() && b[i].is_ascii_whitespace() {
            i += 1;
        }
        let k0 = i;
        while i < b.len() && b[i] != b'=' && !b[i].is_ascii_whitespace() {
            i += 1;
        }
        let key = &s[k0..i];
        if i < b.len() && b[i] == b'=' {
            i += 1;
            let value = if i < b.len() && b[i] == b'"' {
                let v0 = i + 1;
                i = v0 + b[v0..].iter().position(|&c| c == b'"').unwrap_or(b.len() - v0);
                let v = &s[v0..i];
                i += 1;
                v
            } else {
                let v0 = i;
                while i < b.len() && !b[i].is_ascii_whitespace() {
                    i += 1;
                }
                &s[v0..i]
            };
            out.push((key.to_owned(), value.to_owned()));
        } else if key.is_empty() {
            i += 1;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use crate::formats::test_util::*;
    use crate::formats::{elements, FormatError, TypeOverride};
    use proptest::prelude::*;

    fn el(s: &str) -> (f64, [f64; 3]) {
        let e = elements::lookup(s).unwrap();
        (e.vdw_radius, e.color_linear())
    }

    #[test]
    fn plain_xyz_with_elements_and_two_frames() {
        let text =
            "3\nwater\nO 0.0 0.0 0.0\nH 0.96 0 0 extra columns\nH -0.24 0.93 0\n2\nframe two\nC 1 1 1\nN 2 2 2\n";
        let ps = load_bytes("w.xyz", text.as_bytes(), |_| {}).unwrap();
        let (ro, co) = el("O");
        let (rh, ch) = el("H");
        assert_eq!(
            ps,
            vec![
                p([0.0; 3], ro, co, 1.0),
                p([0.96, 0.0, 0.0], rh, ch, 1.0),
                p([-0.24, 0.93, 0.0], rh, ch, 1.0)
            ]
        );
        let ps = load_bytes("w.xyz", text.as_bytes(), |s| s.frame = Some(1)).unwrap();
        assert_eq!(
            ps,
            vec![
                p([1.0; 3], el("C").0, el("C").1, 1.0),
                p([2.0; 3], el("N").0, el("N").1, 1.0)
            ]
        );
        let e = load_bytes("w.xyz", text.as_bytes(), |s| s.frame = Some(2)).unwrap_err();
        assert!(matches!(e, FormatError::FrameOutOfRange { count: 2, .. }), "{e}");
    }

    #[test]
    fn extended_xyz_properties_and_crlf() {
        let text = "2\r\nLattice=\"10 0 0 0 10 0 0 0 10\" Properties=species:S:1:pos:R:3:forces:R:3:radius:R:1:color:R:4 pbc=\"T T T\"\r\n\
                    Fe 1 2 3 9 9 9 0.7 1 0 0 0.5\r\nXx 4 5 6 9 9 9 0.8 0 0 1 1\r\n";
        let ps = load_bytes("a.extxyz", text.as_bytes(), |_| {}).unwrap();
        assert_eq!(
            ps,
            vec![
                p([1.0, 2.0, 3.0], 0.7, [1.0, 0.0, 0.0], 0.5),
                p([4.0, 5.0, 6.0], 0.8, [0.0, 0.0, 1.0], 1.0)
            ]
        );
    }

    #[test]
    fn types_override_the_element_table() {
        let text = "1\n\nO 0 0 0\n";
        let ps = load_bytes("a.xyz", text.as_bytes(), |s| {
            s.types.insert(
                "O".into(),
                TypeOverride {
                    radius: Some(3.0),
                    color: None,
                    opacity: Some(0.5),
                },
            );
        })
        .unwrap();
        assert_eq!(ps, vec![p([0.0; 3], 3.0, el("O").1, 0.5)]);
    }

    #[test]
    fn bad_input_is_reported() {
        for (text, want) in [
            ("3\n\nO 0 0 0\nH 1 0 0\n", "truncated: expected 3 atom lines"),
            ("two\n\nO 0 0 0\n", "line 1: expected the atom count"),
            ("1\n\nO 0 0\n", "line 3: expected 4 columns"),
            ("1\n\nO 0 0 x\n", "line 3: column 4 (z)"),
            ("1\n\nQq 0 0 0\n", "unknown element \"Qq\""),
            ("1\nProperties=species:S:1:pos:R:2\nO 0 0\n", "line 2: Properties"),
            (
                "1\nProperties=species:S:1:pos:R:3:radius:R:1\nO 0 0 0 inf\n",
                "radius must be finite",
            ),
            ("", "truncated"),
            // A count smaller than the atom lines: refused as the scan of every frame
            // refuses it.
            (
                "1\nc\nC 0 0 0\nO 1 0 0\n",
                "line 4: expected the atom count of frame 1, found \"O 1 0 0\"",
            ),
        ] {
            let e = load_bytes("a.xyz", text.as_bytes(), |_| {}).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    const SAMPLE: &str = "2\nProperties=species:S:1:pos:R:3:radius:R:1 Time=3\nC 0 0 0 1\nO 1 1 1 2\n1\n\nH 0 0 0\n";

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn mutated_files_never_panic(flips in proptest::collection::vec((0usize..SAMPLE.len(), any::<u8>()), 0..6), cut in 0usize..=SAMPLE.len(), frame in 0usize..3) {
            let mut bytes = SAMPLE.as_bytes()[..cut].to_vec();
            for (i, b) in flips {
                if i < bytes.len() {
                    bytes[i] = b;
                }
            }
            let _ = load_bytes("a.xyz", &bytes, |s| s.frame = Some(frame));
        }
    }
}
