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

use super::resolve::FileValues;
use super::resolve::Resolver;
use super::text::{parse_rows_into, trim, unquote, Layout, Lines, Role, Row};
use super::{FormatError, Location, ParticleSetSpec, ParticleSink, Source};

fn is_record(line: &[u8]) -> bool {
    let t = trim(line);
    !t.is_empty() && !t.starts_with(b"#")
}

impl Layout {
    /// [`Layout::parse_row`] of a comma-separated line in the common form, in one pass over
    /// its bytes: exactly the layout's columns, and every number a bare number between
    /// commas (no spaces, no quotes), read with `fast_float2::parse_partial`, which
    /// [`parse_f64`] is (`parse` is `parse_partial` that must use every byte, so a number
    /// that ends at a comma or the line's end has the same bits). `None` for any other
    /// line, which the caller then gives to `parse_row`: it reads what it can the same way
    /// and words the error for what it cannot.
    pub(crate) fn parse_csv_row_fast<'a>(&self, line: &'a [u8]) -> Option<Row<'a>> {
        let mut pos = [f64::NAN; 3];
        let mut file = FileValues::default();
        let mut color = [0.0; 3];
        let mut ty = None;
        let mut at = 0;
        let last = self.roles.len() - 1;
        for (n, &role) in self.roles.iter().enumerate() {
            let rest = &line[at..];
            let attr = [self.attr[0] == Some(n), self.attr[1] == Some(n)];
            let len = if attr[0] || attr[1] || !matches!(role, Role::Skip | Role::Type) {
                let (v, len) = fast_float2::parse_partial::<f64, _>(rest).ok()?;
                for slot in 0..2 {
                    if attr[slot] {
                        file.attr[slot] = Some(v);
                    }
                }
                match role {
                    Role::Skip | Role::Type => {}
                    Role::X => pos[0] = v,
                    Role::Y => pos[1] = v,
                    Role::Z => pos[2] = v,
                    Role::Radius => file.radius = Some(v),
                    Role::Diameter => file.radius = Some(0.5 * v),
                    Role::Red => color[0] = v * self.color_scale,
                    Role::Green => color[1] = v * self.color_scale,
                    Role::Blue => color[2] = v * self.color_scale,
                    Role::Opacity => file.opacity = Some(v * self.opacity_scale),
                }
                len
            } else {
                let len = memchr::memchr(b',', rest).unwrap_or(rest.len());
                if role == Role::Type {
                    ty = Some(unquote(trim(&rest[..len])));
                }
                len
            };
            // A comma after every column but the last, which ends the line.
            match rest.get(len) {
                None if n == last => {}
                Some(b',') if n < last => {}
                _ => return None,
            }
            at += len + 1;
        }
        if self.has(Role::Red) {
            file.color = Some(color);
        }
        Some(Row { pos, file, ty })
    }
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
    // A UTF-8 byte order mark (spreadsheets write one) is not part of the first name.
    if data.starts_with(b"\xEF\xBB\xBF") {
        lines.pos = 3;
    }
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
    use super::*;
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
            (
                "x,x,y,z\n1,2,3,4\n",
                "columns \"x\" and \"x\" give the same value (columns 1 and 2)",
            ),
            ("x,y,z,r,g\n", "colour needs all three"),
            ("# only a comment\n", "truncated"),
        ] {
            let e = load_bytes("a.csv", text.as_bytes(), |_| {}).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
            assert!(e.contains("a.csv"), "{e}");
        }
    }

    #[test]
    fn a_byte_order_mark_is_not_part_of_the_header() {
        let ps = load_bytes("a.csv", b"\xEF\xBB\xBFx,y,z,radius\n1,2,3,0.5\n", |_| {}).unwrap();
        assert_eq!(ps.len(), 1);
        assert_eq!((ps[0].center, ps[0].radius), ([1.0, 2.0, 3.0], 0.5));
    }

    #[test]
    fn header_only_is_an_empty_set() {
        assert_eq!(load_bytes("a.csv", b"x,y,z\n", |_| {}).unwrap(), vec![]);
    }

    /// A row as bits, to compare the fast and the general CSV row parsers.
    type RowBits = (
        [u64; 3],
        [Option<u64>; 2],
        Option<[u64; 3]>,
        Option<u64>,
        Option<Vec<u8>>,
    );
    fn row_bits(r: &Row<'_>) -> RowBits {
        let b = |v: Option<f64>| v.map(f64::to_bits);
        (
            r.pos.map(f64::to_bits),
            [b(r.file.radius), b(r.file.opacity)],
            r.file.color.map(|c| c.map(f64::to_bits)),
            b(r.file.attr[0]).or(b(r.file.attr[1])),
            r.ty.map(<[u8]>::to_vec),
        )
    }

    const TOKENS: [&str; 24] = [
        "1",
        "-2.5e3",
        "1.",
        ".5",
        "+1",
        "inf",
        "NaN",
        "-Infinity",
        "1e",
        "",
        " 1",
        "1 ",
        "\"1\"",
        "abc",
        "0x10",
        "1e400",
        "4.9e-324",
        "123.23215387115178",
        "4.6140409940553795e-5",
        "nan(1)",
        "1,5",
        "\"O\"",
        " O ",
        "1e+-3",
    ];

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        /// Where the one-pass parser takes a line it reads what the general one reads, to
        /// the bit; the lines it leaves (spaces, quotes, bad numbers, wrong column counts)
        /// go to the general one, which words the errors.
        #[test]
        fn fast_rows_are_the_general_rows(
            picks in proptest::collection::vec(0usize..TOKENS.len(), 1..8),
            header in 0usize..3,
            attr in proptest::option::of(0usize..6),
        ) {
            let head: &[u8] = [&b"x,y,z,radius,opacity\n"[..], b"x,y,type,z,diameter,id\n", b"id,x,y,z,r,g,b\n"][header];
            let (mut layout, _, _) = super::header(head, Path::new("a.csv")).unwrap();
            layout.attr = [attr.filter(|&a| a < layout.roles.len() && layout.numeric[a]), None];
            let line: Vec<u8> = picks.iter().map(|&k| TOKENS[k]).collect::<Vec<_>>().join(",").into_bytes();
            let slow = layout.parse_row(line.split(|&b| b == b',').map(|f| unquote(trim(f))));
            match layout.parse_csv_row_fast(&line) {
                Some(fast) => {
                    let slow = slow.unwrap_or_else(|e| panic!("{:?}: the general parser says {e}", String::from_utf8_lossy(&line)));
                    prop_assert_eq!(row_bits(&fast), row_bits(&slow));
                }
                None => {
                    // Bare numbers in the right count are the fast parser's to take.
                    let bare = picks.len() == layout.roles.len()
                        && picks.iter().all(|&k| crate::formats::text::parse_f64(TOKENS[k].as_bytes()).is_some() && !TOKENS[k].contains(','));
                    prop_assert!(!bare, "{:?} left to the general parser", String::from_utf8_lossy(&line));
                }
            }
        }
    }

    #[test]
    fn the_common_row_takes_the_fast_path() {
        let (layout, _, _) = super::header(b"x,y,z,radius,r,g,b,opacity,type\n", Path::new("a.csv")).unwrap();
        let row = layout.parse_csv_row_fast(b"1,2.5,-3e2,0.5,1,0,0.25,0.4,big").unwrap();
        assert_eq!(row.pos, [1.0, 2.5, -300.0]);
        assert_eq!(row.file.color, Some([1.0, 0.0, 0.25]));
        assert_eq!(row.ty, Some(&b"big"[..]));
        for odd in [
            &b"1,2,3,0.5,1,0,0,1"[..],
            b"1,2,3,0.5,1,0,0,1,a,extra",
            b"1, 2,3,0.5,1,0,0,1,a",
            b"1,2,3,0.5,1,0,0,1e,a",
        ] {
            assert!(
                layout.parse_csv_row_fast(odd).is_none(),
                "{}",
                String::from_utf8_lossy(odd)
            );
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
            let _ = load_bytes("a.csv", &bytes, |_| {});
        }
    }
}
