//! CSV: comma-separated values with a header line.
//!
//! The first line that is neither blank nor a `#` comment is the header. Column names
//! are matched without case and surrounding spaces or quotes:
//!
//! | column                      | meaning                                        |
//! |-----------------------------|------------------------------------------------|
//! | `x`, `y`, `z`               | centre, required                               |
//! | `radius` or `diameter`      | per-particle radius (diameter is halved)       |
//! | `r`,`g`,`b` / `red`,`green`,`blue` | linear RGB colour, all three or none    |
//! | `opacity` or `alpha`        | `Θ_max` in `[0, 1]`                            |
//! | `type`                      | type string for `[particles.types]`            |
//! | `element`                   | element symbol: also consults the element table |
//!
//! Other columns are read only when `color_by` or `opacity_by` names them. Every data row needs exactly the header's number of
//! fields. Blank lines and lines starting with `#` are skipped; `\r\n` line ends are fine.

use std::path::Path;

use super::resolve::Resolver;
use super::text::{parse_rows_into, trim, Layout, Lines, Role};
use super::{FormatError, Location, ParticleSetSpec, ParticleSink, Source};

fn is_record(line: &[u8]) -> bool {
    let t = trim(line);
    !t.is_empty() && !t.starts_with(b"#")
}

/// Parse a CSV file into `out`.
pub(crate) fn parse(
    src: &Source<'_>,
    path: &Path,
    spec: &ParticleSetSpec,
    out: &mut dyn ParticleSink,
) -> Result<(), FormatError> {
    let data = src.bytes();
    let (mut layout, atomistic, lines) = header(data, path)?;
    layout.bind_attributes(spec, path)?;
    let resolver = Resolver::new(src, path, spec, atomistic);
    parse_rows_into(
        src,
        &data[lines.pos..],
        lines.line,
        out,
        &layout,
        &resolver,
        true,
        is_record,
        &|p| p,
    )?;
    Ok(())
}

/// The header's layout, whether it has an element column, and the lines after it.
pub(crate) fn header<'a>(data: &'a [u8], path: &Path) -> Result<(Layout, bool, Lines<'a>), FormatError> {
    let mut lines = Lines::new(data);
    let (header, header_line) = loop {
        match lines.next_line() {
            Some((l, n)) if is_record(l) => break (l, n),
            Some(_) => {}
            None => {
                return Err(FormatError::truncated(
                    path,
                    Location::Line(lines.line),
                    "a header line (x,y,z,...)",
                ))
            }
        }
    };
    let names: Vec<String> = header
        .split(|&b| b == b',')
        .map(|f| {
            let f = trim(f);
            let f = f.strip_prefix(b"\"").and_then(|f| f.strip_suffix(b"\"")).unwrap_or(f);
            String::from_utf8_lossy(f).trim().to_ascii_lowercase()
        })
        .collect();
    let mut atomistic = false;
    let roles = names
        .iter()
        .map(|n| match n.as_str() {
            "x" => Role::X,
            "y" => Role::Y,
            "z" => Role::Z,
            "radius" => Role::Radius,
            "diameter" => Role::Diameter,
            "r" | "red" => Role::Red,
            "g" | "green" => Role::Green,
            "b" | "blue" => Role::Blue,
            "opacity" | "alpha" => Role::Opacity,
            "type" => Role::Type,
            "element" => {
                atomistic = true;
                Role::Type
            }
            _ => Role::Skip,
        })
        .collect();
    let layout = Layout::new(roles, names);
    layout
        .check()
        .map_err(|m| FormatError::syntax(path, Location::Line(header_line), format!("CSV header: {m}")))?;
    if layout.roles.iter().filter(|&&r| r == Role::Type).count() > 1 {
        return Err(FormatError::syntax(
            path,
            Location::Line(header_line),
            "CSV header: give `type` or `element`, not both",
        ));
    }
    Ok((layout, atomistic, lines))
}

#[cfg(test)]
mod tests {
    use crate::formats::test_util::*;
    use crate::formats::{FormatError, TypeOverride, DEFAULT_COLOR};
    use proptest::prelude::*;

    const SAMPLE: &str =
        "# made by hand\nid,x,y,z,radius,r,g,b,opacity,type\n0,1,2,3,0.5,1,0,0,0.25,a\n\n1,-1,-2,-3e0,1.5,0,1,0,1,b\n";

    #[test]
    fn reads_every_column() {
        let ps = load_bytes("a.csv", SAMPLE.as_bytes(), |_| {}).unwrap();
        assert_eq!(
            ps,
            vec![
                p([1.0, 2.0, 3.0], 0.5, [1.0, 0.0, 0.0], 0.25),
                p([-1.0, -2.0, -3.0], 1.5, [0.0, 1.0, 0.0], 1.0)
            ]
        );
    }

    #[test]
    fn crlf_quotes_spaces_and_type_overrides() {
        let text = "\"X\", \"Y\" , Z ,TYPE\r\n1, 2, 3, big\r\n4,5,6,small\r\n";
        let ps = load_bytes("a.csv", text.as_bytes(), |s| {
            s.radius = Some(0.1);
            s.types.insert(
                "big".into(),
                TypeOverride {
                    radius: Some(2.0),
                    color: Some([0.5, 0.5, 0.5]),
                    opacity: None,
                },
            );
        })
        .unwrap();
        assert_eq!(
            ps,
            vec![
                p([1.0, 2.0, 3.0], 2.0, [0.5, 0.5, 0.5], 1.0),
                p([4.0, 5.0, 6.0], 0.1, DEFAULT_COLOR, 1.0)
            ]
        );
    }

    #[test]
    fn element_column_uses_the_element_table() {
        let ps = load_bytes("a.csv", b"x,y,z,element\n0,0,0,O\n", |_| {}).unwrap();
        assert_eq!(ps[0].radius, 1.52);
        // A `type` column does not consult the table.
        let e = load_bytes("a.csv", b"x,y,z,type\n0,0,0,O\n", |_| {}).unwrap_err();
        assert!(matches!(e, FormatError::MissingValue { .. }), "{e}");
    }

    #[test]
    fn bad_rows_name_the_line() {
        for (text, want) in [
            ("x,y,z,radius\n1,2,3,1\n1,2,3\n", "line 3: expected 4 columns"),
            (
                "x,y,z,radius\n1,2,zz,1\n",
                "line 2: column 3 (z): expected a number, found \"zz\"",
            ),
            (
                "x,y,z,radius\n1,2,NaN,1\n",
                "line 2: invalid particle: center must be finite",
            ),
            ("x,y,z,radius\n1,2,3,-1\n", "line 2: invalid particle: radius"),
            ("x,y,z\n1,2,3\n", "line 2: particle has no radius"),
            ("x,y,radius\n1,2,3\n", "line 1: CSV header: no z column"),
            ("x,y,z,r,g\n", "colour needs all three"),
            ("# only a comment\n", "truncated"),
        ] {
            let e = load_bytes("a.csv", text.as_bytes(), |_| {}).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
            assert!(e.contains("a.csv"), "{e}");
        }
    }

    #[test]
    fn header_only_is_an_empty_set() {
        assert_eq!(load_bytes("a.csv", b"x,y,z\n", |_| {}).unwrap(), vec![]);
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
            let _ = load_bytes("a.csv", &bytes, |_| {});
        }
    }
}
