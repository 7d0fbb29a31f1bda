//! LAMMPS text dumps (`dump atom` and `dump custom`).
//!
//! A frame is a sequence of `ITEM:` sections; Kugel reads `NUMBER OF ATOMS`, `BOX
//! BOUNDS` (orthogonal, or triclinic with `xy xz yz`) and `ATOMS`, and skips the rest
//! (`TIMESTEP`, `UNITS`, `TIME`). The `ITEM: ATOMS` line names the columns, in any order:
//!
//! | column                         | meaning                                         |
//! |--------------------------------|-------------------------------------------------|
//! | `x y z` or `xu yu zu`          | centre (unwrapped preferred over nothing)       |
//! | `xs ys zs` or `xsu ysu zsu`    | centre in box fractions, mapped through the box |
//! | `type`                         | atom type, for `[particles.types]`              |
//! | `element`                      | element symbol (element table applies; wins over `type`) |
//! | `radius` or `diameter`         | per-atom size                                   |
//! | `red green blue` or `r g b`    | linear RGB, all three or none                   |
//! | `opacity` or `alpha`           | `Θ_max`                                         |
//!
//! Other columns (`id`, `mol`, `vx`, `c_*`, `v_*`, ...) are read only when `color_by` or
//! `opacity_by` names them (any column can, `x` and `type` too); atom order is file
//! order (not sorted by `id`). If both real and scaled coordinates are present, the real
//! ones are used. Scaled coordinates map as LAMMPS defines them (Howto triclinic):
//! `x = xlo + xs·lx + ys·xy + zs·xz`, `y = ylo + ys·ly + zs·yz`, `z = zlo + zs·lz`, where the
//! triclinic `xlo` etc. are recovered from the `*_bound` values. `frame = N` picks the
//! N-th `ITEM: ATOMS` section.

use std::path::Path;

use super::resolve::Resolver;
use super::text::{fields, parse_f64, parse_rows_into, show, trim, Layout, Lines, Role};
use super::{FormatError, FrameSeek, Location, ParticleSetSpec, ParticleSink, Source};

/// The simulation box: origin and the three edge vectors' components (LAMMPS' restricted
/// triclinic form: `a = (lx, 0, 0)`, `b = (xy, ly, 0)`, `c = (xz, yz, lz)`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimBox {
    pub lo: [f64; 3],
    pub l: [f64; 3],
    pub xy: f64,
    pub xz: f64,
    pub yz: f64,
}

impl SimBox {
    /// Map box fractions to world coordinates.
    pub fn unscale(&self, s: [f64; 3]) -> [f64; 3] {
        [
            self.lo[0] + s[0] * self.l[0] + s[1] * self.xy + s[2] * self.xz,
            self.lo[1] + s[1] * self.l[1] + s[2] * self.yz,
            self.lo[2] + s[2] * self.l[2],
        ]
    }
}

/// Parse frame `frame` of a LAMMPS dump into `out`.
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
    let mut count: Option<usize> = None;
    let mut sim_box: Option<SimBox> = None;
    let mut index = start.index;
    let syntax = |n: u64, m: String| FormatError::syntax(path, Location::Line(n), m);
    while let Some((line, n)) = lines.next_line() {
        let t = trim(line);
        let Some(item) = t.strip_prefix(b"ITEM:") else {
            // Values of sections we skip (TIMESTEP, TIME, ...).
            continue;
        };
        let item = trim(item);
        if item.starts_with(b"NUMBER OF ATOMS") {
            let (v, vn) = lines.next_line().ok_or_else(|| {
                FormatError::truncated(path, Location::Line(n), "the atom count after ITEM: NUMBER OF ATOMS")
            })?;
            let c = std::str::from_utf8(trim(v)).ok().and_then(|s| s.parse().ok());
            count = Some(c.ok_or_else(|| syntax(vn, format!("expected the atom count, found \"{}\"", show(v))))?);
        } else if item.starts_with(b"BOX BOUNDS") {
            let triclinic = fields(item).any(|f| f == b"xy");
            let mut rows = [[0.0; 3]; 3];
            for row in &mut rows {
                let (v, vn) = lines
                    .next_line()
                    .ok_or_else(|| FormatError::truncated(path, Location::Line(n), "three lines of box bounds"))?;
                let nums: Vec<f64> = fields(v)
                    .map(parse_f64)
                    .collect::<Option<_>>()
                    .ok_or_else(|| syntax(vn, "box bounds: expected numbers".into()))?;
                let want = if triclinic { 3 } else { 2 };
                if nums.len() != want || nums.iter().any(|x| !x.is_finite()) {
                    return Err(syntax(
                        vn,
                        format!("box bounds: expected {want} finite numbers, found \"{}\"", show(v)),
                    ));
                }
                row[..want].copy_from_slice(&nums);
            }
            let [[xlo_b, xhi_b, xy], [ylo_b, yhi_b, xz], [zlo_b, zhi_b, yz]] = rows;
            // Recover the box from its bounding box (LAMMPS Howto triclinic).
            let xlo = xlo_b - [0.0, xy, xz, xy + xz].into_iter().fold(f64::INFINITY, f64::min);
            let xhi = xhi_b - [0.0, xy, xz, xy + xz].into_iter().fold(f64::NEG_INFINITY, f64::max);
            let ylo = ylo_b - yz.min(0.0);
            let yhi = yhi_b - yz.max(0.0);
            sim_box = Some(SimBox {
                lo: [xlo, ylo, zlo_b],
                l: [xhi - xlo, yhi - ylo, zhi_b - zlo_b],
                xy,
                xz,
                yz,
            });
        } else if item.starts_with(b"ATOMS") {
            let Some(count) = count else {
                return Err(syntax(n, "ITEM: ATOMS before ITEM: NUMBER OF ATOMS".into()));
            };
            let first = lines.line;
            let range = lines.skip_releasing(count, Some(src)).ok_or_else(|| {
                FormatError::truncated(
                    path,
                    Location::Line(n),
                    format!("{count} atom lines after ITEM: ATOMS (frame {index})"),
                )
            })?;
            // The atoms end the frame: what follows is the next frame's ITEM: line or
            // nothing. An atom line more than NUMBER OF ATOMS says is refused, not
            // skipped as a value of a section.
            let (pos, line_no) = (lines.pos, lines.line);
            let next = loop {
                match lines.next_line() {
                    Some((l, _)) if trim(l).is_empty() => {}
                    other => break other,
                }
            };
            if let Some((l, ln)) = next {
                if !trim(l).starts_with(b"ITEM:") {
                    return Err(syntax(
                        ln,
                        format!(
                            "frame {index} has more atom lines than its ITEM: NUMBER OF ATOMS ({count}): found \"{}\" where the next ITEM: line or the end of the file should be",
                            show(l)
                        ),
                    ));
                }
            }
            (lines.pos, lines.line) = (pos, line_no);
            if index == frame {
                let (mut layout, scaled, atomistic) =
                    layout(&item[5..]).map_err(|m| syntax(n, format!("ITEM: ATOMS: {m}")))?;
                layout.bind_attributes(spec, path)?;
                let unscale: Box<dyn Fn([f64; 3]) -> [f64; 3] + Sync> = if scaled {
                    let b = sim_box.ok_or_else(|| {
                        syntax(
                            n,
                            "scaled coordinates (xs ys zs) need ITEM: BOX BOUNDS before ITEM: ATOMS".into(),
                        )
                    })?;
                    Box::new(move |s| b.unscale(s))
                } else {
                    Box::new(|p| p)
                };
                let resolver = Resolver::new(src, path, spec, atomistic);
                parse_rows_into(
                    src,
                    &data[range],
                    first,
                    out,
                    &layout,
                    &resolver,
                    false,
                    |_| true,
                    &*unscale,
                )?;
                return Ok(());
            }
            index += 1;
        }
    }
    if index == 0 {
        return Err(FormatError::truncated(
            path,
            Location::Line(lines.line),
            "an ITEM: ATOMS section",
        ));
    }
    Err(FormatError::FrameOutOfRange {
        path: path.to_owned(),
        frame,
        count: index,
    })
}

/// Where each frame starts: frame 0 at the top, frame `k + 1` on the line after frame
/// `k`'s atom lines. A scan of line ends only; it stops at the first thing it cannot
/// follow (the parser reports that properly when the frame is read).
pub(crate) fn frame_starts(data: &[u8]) -> Vec<FrameSeek> {
    let mut starts = vec![FrameSeek {
        index: 0,
        byte: 0,
        line: 1,
    }];
    let mut lines = Lines::new(data);
    let mut count: Option<usize> = None;
    while let Some((line, _)) = lines.next_line() {
        let Some(item) = trim(line).strip_prefix(b"ITEM:") else {
            continue;
        };
        let item = trim(item);
        if item.starts_with(b"NUMBER OF ATOMS") {
            count = lines
                .next_line()
                .and_then(|(v, _)| std::str::from_utf8(trim(v)).ok()?.parse().ok());
        } else if item.starts_with(b"ATOMS") {
            let Some(n) = count else { break };
            if lines.skip(n).is_none() {
                break;
            }
            starts.push(FrameSeek {
                index: starts.len(),
                byte: lines.pos,
                line: lines.line,
            });
        }
    }
    // The last entry is the end of the file, not a frame.
    if starts.len() > 1 {
        starts.pop();
    }
    starts
}

/// Column roles from the names after `ITEM: ATOMS`; also whether coordinates are scaled
/// and whether types are element symbols.
pub(crate) fn layout(columns: &[u8]) -> Result<(Layout, bool, bool), String> {
    let names: Vec<String> = fields(columns)
        .map(|f| String::from_utf8_lossy(f).into_owned())
        .collect();
    let has = |n: &str| names.iter().any(|c| c == n);
    let real = ["x", "xu"].iter().any(|n| has(n));
    let element = has("element");
    let mut scaled = false;
    let roles = names
        .iter()
        .map(|c| match c.as_str() {
            "x" | "xu" => Role::X,
            "y" | "yu" => Role::Y,
            "z" | "zu" => Role::Z,
            "xs" | "xsu" if !real => {
                scaled = true;
                Role::X
            }
            "ys" | "ysu" if !real => Role::Y,
            "zs" | "zsu" if !real => Role::Z,
            "element" => Role::Type,
            "type" if !element => Role::Type,
            "radius" => Role::Radius,
            "diameter" => Role::Diameter,
            "red" | "r" => Role::Red,
            "green" | "g" => Role::Green,
            "blue" | "b" => Role::Blue,
            "opacity" | "alpha" => Role::Opacity,
            _ => Role::Skip,
        })
        .collect::<Vec<_>>();
    for axis in [Role::X, Role::Y, Role::Z] {
        if roles.iter().filter(|&&r| r == axis).count() > 1 {
            return Err(format!(
                "two columns for the same coordinate in \"{}\"; give one of x/xu (or xs/xsu)",
                names.join(" ")
            ));
        }
    }
    if roles
        .iter()
        .filter(|&&r| r == Role::Radius || r == Role::Diameter)
        .count()
        > 1
    {
        return Err("give radius or diameter, not both".into());
    }
    let mut layout = Layout::new(roles, names);
    // LAMMPS atom types are integers: `color_by = "type"` colours by type.
    for (i, name) in layout.names.iter().enumerate() {
        layout.numeric[i] = name != "element";
    }
    layout.check()?;
    Ok((layout, scaled, element))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::test_util::*;
    use crate::formats::{FormatError, TypeOverride, DEFAULT_COLOR};
    use proptest::prelude::*;

    const TWO_FRAMES: &str =
        "ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n2\nITEM: BOX BOUNDS pp pp pp\n0 10\n0 20\n-5 5\n\
        ITEM: ATOMS id type xs ys zs\n7 1 0.5 0.5 0.5\n3 2 0 1 0\n\
        ITEM: TIMESTEP\n100\nITEM: NUMBER OF ATOMS\n1\nITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n0 1\n\
        ITEM: ATOMS type diameter z y x vx\n2 3.0 9 8 7 0.1\n";

    fn types() -> impl FnOnce(&mut ParticleSetSpec) {
        |s| {
            s.radius = Some(0.5);
            s.types.insert(
                "2".into(),
                TypeOverride {
                    radius: Some(0.7),
                    color: Some([0.0, 0.0, 1.0]),
                    opacity: None,
                },
            );
        }
    }

    #[test]
    fn scaled_coordinates_and_types() {
        let ps = load_bytes("run.dump", TWO_FRAMES.as_bytes(), types()).unwrap();
        assert_eq!(
            ps,
            vec![
                p([5.0, 10.0, 0.0], 0.5, DEFAULT_COLOR, 1.0),
                p([0.0, 20.0, -5.0], 0.7, [0.0, 0.0, 1.0], 1.0)
            ]
        );
    }

    #[test]
    fn second_frame_any_column_order_and_diameter() {
        let ps = load_bytes("run.lammpstrj", TWO_FRAMES.as_bytes(), |s| {
            types()(s);
            s.frame = Some(1);
        })
        .unwrap();
        // The file's diameter beats the type's radius.
        assert_eq!(ps, vec![p([7.0, 8.0, 9.0], 1.5, [0.0, 0.0, 1.0], 1.0)]);
        let e = load_bytes("run.dump", TWO_FRAMES.as_bytes(), |s| s.frame = Some(2)).unwrap_err();
        assert!(matches!(e, FormatError::FrameOutOfRange { count: 2, .. }), "{e}");
    }

    #[test]
    fn triclinic_box_crlf_and_colour_columns() {
        // xy = 1, xz = 0, yz = 0: the bounds widen by xy on the high side.
        let text = "ITEM: TIMESTEP\r\n5\r\nITEM: NUMBER OF ATOMS\r\n1\r\nITEM: BOX BOUNDS xy xz yz pp pp pp\r\n0 11 1\r\n0 10 0\r\n0 10 0\r\n\
                    ITEM: ATOMS id xs ys zs radius red green blue opacity\r\n1 0.5 1.0 0.0 2 0.1 0.2 0.3 0.4\r\n";
        let ps = load_bytes("t.dump", text.as_bytes(), |_| {}).unwrap();
        assert_eq!(
            ps,
            vec![p([0.0 + 0.5 * 10.0 + 1.0 * 1.0, 10.0, 0.0], 2.0, [0.1, 0.2, 0.3], 0.4)]
        );
    }

    #[test]
    fn element_column_consults_the_element_table() {
        let text = "ITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS id type element x y z\n1 1 O 0 0 0\n";
        let ps = load_bytes("a.dump", text.as_bytes(), |_| {}).unwrap();
        assert_eq!(ps[0].radius, 1.52);
    }

    #[test]
    fn bad_input_is_reported() {
        for (text, want) in [
            (
                "ITEM: NUMBER OF ATOMS\n3\nITEM: ATOMS x y z radius\n0 0 0 1\n",
                "truncated: expected 3 atom lines",
            ),
            (
                "ITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS x y z radius\n0 0 0\n",
                "line 4: expected 4 columns",
            ),
            (
                "ITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS x y radius\n0 0 0\n",
                "line 3: ITEM: ATOMS: no z column",
            ),
            (
                "ITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS xs ys zs radius\n0 0 0 1\n",
                "need ITEM: BOX BOUNDS",
            ),
            ("ITEM: NUMBER OF ATOMS\nmany\n", "line 2: expected the atom count"),
            ("ITEM: ATOMS x y z\n", "before ITEM: NUMBER OF ATOMS"),
            (
                "ITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS type x y z\n1 0 0 0\n",
                "\"1\" = { radius = ... }",
            ),
            ("ITEM: TIMESTEP\n0\n", "an ITEM: ATOMS section"),
            (
                "ITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS x y z radius\n0 0 0 1\n1 0 0 1\n",
                "line 5: frame 0 has more atom lines than its ITEM: NUMBER OF ATOMS (1)",
            ),
        ] {
            let e = load_bytes("a.dump", text.as_bytes(), |_| {}).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn mutated_files_never_panic(flips in proptest::collection::vec((0usize..TWO_FRAMES.len(), any::<u8>()), 0..6), cut in 0usize..=TWO_FRAMES.len(), frame in 0usize..3) {
            let mut bytes = TWO_FRAMES.as_bytes()[..cut].to_vec();
            for (i, b) in flips {
                if i < bytes.len() {
                    bytes[i] = b;
                }
            }
            let _ = load_bytes("a.dump", &bytes, |s| { s.radius = Some(1.0); s.frame = Some(frame); });
        }
    }
}
