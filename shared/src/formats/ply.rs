//! PLY (Stanford polygon format): the `vertex` element as particles.
//!
//! All three encodings: `ascii`, `binary_little_endian`, `binary_big_endian` (version
//! 1.0). Vertex properties read:
//!
//! | property                                | meaning                              |
//! |-----------------------------------------|--------------------------------------|
//! | `x y z`                                 | centre, required                     |
//! | `radius` (or `scale`), `diameter`       | per-vertex size                      |
//! | `red green blue` (or `r g b`, `diffuse_red ...`) | colour: integer types are divided by their maximum (`uchar` by 255), floats taken as linear RGB |
//! | `alpha` (or `opacity`)                  | `Θ_max`, scaled like the colour      |
//!
//! Other vertex properties are skipped; elements before `vertex` (with or without list
//! properties) are skipped record by record, elements after it are not read. Limitations:
//! list properties inside the vertex element are not supported (an error).

use std::path::Path;

use super::resolve::{FileValues, Resolver};
use super::text::{fields, parse_rows_into, show, trim, Layout, Lines, Role};
use super::{parse_fixed_into, FormatError, Location, ParticleSetSpec, ParticleSink, Source};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Ascii,
    Little,
    Big,
}

/// A scalar PLY type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn from_name(n: &[u8]) -> Option<Scalar> {
        Some(match n {
            b"char" | b"int8" => Scalar::I8,
            b"uchar" | b"uint8" => Scalar::U8,
            b"short" | b"int16" => Scalar::I16,
            b"ushort" | b"uint16" => Scalar::U16,
            b"int" | b"int32" => Scalar::I32,
            b"uint" | b"uint32" => Scalar::U32,
            b"float" | b"float32" => Scalar::F32,
            b"double" | b"float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    /// What a colour channel of this type is divided by: `1` for floats.
    fn unit(self) -> f64 {
        match self {
            Scalar::I8 => 127.0,
            Scalar::U8 => 255.0,
            Scalar::I16 => 32767.0,
            Scalar::U16 => 65535.0,
            Scalar::I32 => 2147483647.0,
            Scalar::U32 => 4294967295.0,
            Scalar::F32 | Scalar::F64 => 1.0,
        }
    }

    /// Read one value; `b` holds at least `size()` bytes.
    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().expect("caller checked the length");
                (if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => get!(i16, 2),
            Scalar::U16 => get!(u16, 2),
            Scalar::I32 => get!(i32, 4),
            Scalar::U32 => get!(u32, 4),
            Scalar::F32 => get!(f32, 4),
            Scalar::F64 => get!(f64, 8),
        }
    }
}

#[derive(Clone, Debug)]
enum Property {
    Scalar { name: String, ty: Scalar },
    List { name: String, count: Scalar, item: Scalar },
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Byte offset of the body, and the line it starts on.
    body: usize,
    body_line: u64,
}

fn read_header(data: &[u8], path: &Path) -> Result<Header, FormatError> {
    let mut lines = Lines::new(data);
    let syntax = |n: u64, m: String| FormatError::syntax(path, Location::Line(n), m);
    match lines.next_line() {
        Some((l, _)) if trim(l) == b"ply" => {}
        _ => return Err(syntax(1, "not a PLY file: the first line must be \"ply\"".into())),
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let Some((line, n)) = lines.next_line() else {
            return Err(FormatError::truncated(path, Location::Line(lines.line), "end_header"));
        };
        let f: Vec<&[u8]> = fields(line).collect();
        match f.as_slice() {
            [] => {}
            [b"end_header"] => break,
            [b"comment", ..] | [b"obj_info", ..] => {}
            [b"format", enc, ver] => {
                if *ver != b"1.0" {
                    return Err(syntax(
                        n,
                        format!("PLY version \"{}\" is not supported (expected 1.0)", show(ver)),
                    ));
                }
                encoding = Some(match *enc {
                    b"ascii" => Encoding::Ascii,
                    b"binary_little_endian" => Encoding::Little,
                    b"binary_big_endian" => Encoding::Big,
                    e => return Err(syntax(n, format!("unknown PLY format \"{}\"", show(e)))),
                });
            }
            [b"element", name, count] => {
                let count = std::str::from_utf8(count)
                    .ok()
                    .and_then(|c| c.parse().ok())
                    .ok_or_else(|| syntax(n, format!("element count \"{}\" is not an integer", show(count))))?;
                elements.push(Element {
                    name: String::from_utf8_lossy(name).into_owned(),
                    count,
                    props: Vec::new(),
                });
            }
            [b"property", b"list", count, item, name] => {
                let (Some(count), Some(item)) = (Scalar::from_name(count), Scalar::from_name(item)) else {
                    return Err(syntax(n, format!("unknown list property types in \"{}\"", show(line))));
                };
                let e = elements
                    .last_mut()
                    .ok_or_else(|| syntax(n, "property before any element".into()))?;
                e.props.push(Property::List {
                    name: String::from_utf8_lossy(name).into_owned(),
                    count,
                    item,
                });
            }
            [b"property", ty, name] => {
                let ty = Scalar::from_name(ty)
                    .ok_or_else(|| syntax(n, format!("unknown property type \"{}\"", show(ty))))?;
                let e = elements
                    .last_mut()
                    .ok_or_else(|| syntax(n, "property before any element".into()))?;
                e.props.push(Property::Scalar {
                    name: String::from_utf8_lossy(name).into_owned(),
                    ty,
                });
            }
            _ => return Err(syntax(n, format!("unexpected PLY header line \"{}\"", show(line)))),
        }
    }
    let encoding = encoding.ok_or_else(|| syntax(1, "no format line in the PLY header".into()))?;
    Ok(Header {
        encoding,
        elements,
        body: lines.pos,
        body_line: lines.line,
    })
}

fn role(name: &str) -> Role {
    match name {
        "x" => Role::X,
        "y" => Role::Y,
        "z" => Role::Z,
        "radius" | "scale" => Role::Radius,
        "diameter" => Role::Diameter,
        "red" | "r" | "diffuse_red" => Role::Red,
        "green" | "g" | "diffuse_green" => Role::Green,
        "blue" | "b" | "diffuse_blue" => Role::Blue,
        "alpha" | "opacity" | "diffuse_alpha" => Role::Opacity,
        _ => Role::Skip,
    }
}

/// Parse the vertices of a PLY file into `out`.
pub(crate) fn parse(
    src: &Source<'_>,
    path: &Path,
    spec: &ParticleSetSpec,
    out: &mut dyn ParticleSink,
) -> Result<(), FormatError> {
    let data = src.bytes();
    let h = read_header(data, path)?;
    let vi = h
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| FormatError::syntax(path, Location::Line(1), "the PLY header declares no vertex element"))?;
    let vertex = &h.elements[vi];
    let mut types = Vec::new();
    for p in &vertex.props {
        match p {
            Property::Scalar { name, ty } => types.push((role(name), *ty, name.clone())),
            Property::List { name, .. } => {
                return Err(FormatError::syntax(
                    path,
                    Location::Line(1),
                    format!("list property \"{name}\" in the vertex element is not supported"),
                ));
            }
        }
    }
    let colour_unit = types.iter().find(|t| t.0 == Role::Red).map_or(1.0, |t| t.1.unit());
    let alpha_unit = types.iter().find(|t| t.0 == Role::Opacity).map_or(1.0, |t| t.1.unit());
    let mut layout = Layout::new(
        types.iter().map(|t| t.0).collect(),
        types.iter().map(|t| t.2.clone()).collect(),
    );
    layout.color_scale = 1.0 / colour_unit;
    layout.opacity_scale = 1.0 / alpha_unit;
    layout
        .check()
        .map_err(|m| FormatError::syntax(path, Location::Line(1), format!("PLY vertex element: {m}")))?;
    layout.bind_attributes(spec, path)?;
    let resolver = Resolver::new(src, path, spec, false);
    let body = &data[h.body..];
    if h.encoding == Encoding::Ascii {
        // One line per element instance: skip the elements before the vertices.
        let mut lines = Lines::new(body);
        lines.line = h.body_line;
        let before = h.elements[..vi]
            .iter()
            .try_fold(0usize, |a, e| a.checked_add(e.count))
            .unwrap_or(usize::MAX);
        lines.skip_releasing(before, Some(src)).ok_or_else(|| {
            FormatError::truncated(
                path,
                Location::Line(h.body_line),
                format!("{before} lines of elements before the vertices"),
            )
        })?;
        let first = lines.line;
        let start = lines.pos;
        let range = lines.skip_releasing(vertex.count, Some(src)).ok_or_else(|| {
            FormatError::truncated(path, Location::Line(first), format!("{} vertex lines", vertex.count))
        })?;
        debug_assert_eq!(range.start, start);
        parse_rows_into(
            src,
            &body[range],
            first,
            out,
            &layout,
            &resolver,
            false,
            |_| true,
            &|p| p,
        )?;
        return Ok(());
    }
    let big = h.encoding == Encoding::Big;
    // Skip the elements before the vertices, record by record where they have lists.
    let mut at = h.body;
    let truncated = |at: usize, what: &str| FormatError::truncated(path, Location::Byte(at as u64), what.to_owned());
    for e in &h.elements[..vi] {
        if e.props.iter().all(|p| matches!(p, Property::Scalar { .. })) {
            let size: usize = e
                .props
                .iter()
                .map(|p| {
                    if let Property::Scalar { ty, .. } = p {
                        ty.size()
                    } else {
                        0
                    }
                })
                .sum();
            let total = size
                .checked_mul(e.count)
                .filter(|t| at.checked_add(*t).is_some_and(|end| end <= data.len()))
                .ok_or_else(|| truncated(at, &format!("{} {} records", e.count, e.name)))?;
            at += total;
            continue;
        }
        for _ in 0..e.count {
            for p in &e.props {
                match p {
                    Property::Scalar { ty, .. } => at += ty.size(),
                    Property::List { count, item, name } => {
                        let b = data
                            .get(at..at + count.size())
                            .ok_or_else(|| truncated(at, &format!("the length of list {name}")))?;
                        let n = count.read(b, big);
                        if n < 0.0 {
                            return Err(FormatError::syntax(
                                path,
                                Location::Byte(at as u64),
                                format!("negative list length in {name}"),
                            ));
                        }
                        at = (n as usize)
                            .checked_mul(item.size())
                            .and_then(|len| len.checked_add(at + count.size()))
                            .ok_or_else(|| truncated(at, &format!("list {name} of {n} items")))?;
                    }
                }
                if at > data.len() {
                    return Err(truncated(at, &format!("{} records", e.name)));
                }
            }
        }
    }
    let mut offsets = Vec::new();
    let mut stride = 0;
    for t in &types {
        offsets.push(stride);
        stride += t.1.size();
    }
    let need = stride
        .checked_mul(vertex.count)
        .filter(|n| at.checked_add(*n).is_some_and(|end| end <= data.len()));
    if need.is_none() {
        return Err(truncated(at, &format!("{} vertices of {stride} bytes", vertex.count)));
    }
    let untyped = resolver.untyped();
    parse_fixed_into(src, &data[at..], at as u64, stride, vertex.count, out, |rec, loc| {
        let mut pos = [0.0; 3];
        let mut file = FileValues::default();
        let mut colour = [0.0; 3];
        for (k, (t, &o)) in types.iter().zip(&offsets).enumerate() {
            let v = t.1.read(&rec[o..], big);
            for slot in 0..2 {
                if layout.attr[slot] == Some(k) {
                    file.attr[slot] = Some(v);
                }
            }
            match t.0 {
                Role::X => pos[0] = v,
                Role::Y => pos[1] = v,
                Role::Z => pos[2] = v,
                Role::Radius => file.radius = Some(v),
                Role::Diameter => file.radius = Some(0.5 * v),
                Role::Red => colour[0] = v / colour_unit,
                Role::Green => colour[1] = v / colour_unit,
                Role::Blue => colour[2] = v / colour_unit,
                Role::Opacity => file.opacity = Some(v / alpha_unit),
                Role::Skip | Role::Type => {}
            }
        }
        if layout.has(Role::Red) {
            file.color = Some(colour);
        }
        resolver.finish(pos, file, &untyped, None, loc)
    })
}

#[cfg(test)]
mod tests {
    use crate::formats::test_util::*;
    use crate::formats::FormatError;
    use proptest::prelude::*;

    /// A binary PLY with a leading list element, three vertices and a face after them.
    pub fn binary(big: bool) -> Vec<u8> {
        let enc = if big {
            "binary_big_endian"
        } else {
            "binary_little_endian"
        };
        let mut b = format!(
            "ply\nformat {enc} 1.0\ncomment x\nelement camera 1\nproperty list uchar int ids\nproperty float k\nelement vertex 3\nproperty float x\nproperty float y\nproperty double z\nproperty float nx\nproperty float radius\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        )
        .into_bytes();
        let f32b = |v: f32| if big { v.to_be_bytes() } else { v.to_le_bytes() };
        let f64b = |v: f64| if big { v.to_be_bytes() } else { v.to_le_bytes() };
        let i32b = |v: i32| if big { v.to_be_bytes() } else { v.to_le_bytes() };
        // camera: list of 2 ints, then a float.
        b.push(2);
        b.extend(i32b(7));
        b.extend(i32b(8));
        b.extend(f32b(1.0));
        for i in 0..3 {
            let v = i as f32;
            b.extend(f32b(v));
            b.extend(f32b(-v));
            b.extend(f64b(0.5 * v as f64));
            b.extend(f32b(9.0));
            b.extend(f32b(0.25 + v));
            b.extend([255, 0, 51 * i as u8, 255]);
        }
        b.push(3);
        for i in 0..3 {
            b.extend(i32b(i));
        }
        b
    }

    fn expected() -> Vec<crate::scene::Particle> {
        (0..3)
            .map(|i| {
                p(
                    [i as f64, -i as f64, 0.5 * i as f64],
                    0.25 + i as f64,
                    [1.0, 0.0, (51 * i) as f64 / 255.0],
                    1.0,
                )
            })
            .collect()
    }

    #[test]
    fn binary_both_byte_orders() {
        assert_eq!(load_bytes("a.ply", &binary(false), |_| {}).unwrap(), expected());
        assert_eq!(load_bytes("a.ply", &binary(true), |_| {}).unwrap(), expected());
    }

    #[test]
    fn ascii_with_other_elements_and_crlf() {
        let text = "ply\r\nformat ascii 1.0\r\nelement material 1\r\nproperty float k\r\nelement vertex 2\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\nproperty uchar red\r\nproperty uchar green\r\nproperty uchar blue\r\nend_header\r\n\
                    0.5\r\n1 2 3 255 0 0\r\n4 5 6 0 255 0\r\n";
        let ps = load_bytes("a.ply", text.as_bytes(), |s| s.radius = Some(0.5)).unwrap();
        assert_eq!(
            ps,
            vec![
                p([1.0, 2.0, 3.0], 0.5, [1.0, 0.0, 0.0], 1.0),
                p([4.0, 5.0, 6.0], 0.5, [0.0, 1.0, 0.0], 1.0)
            ]
        );
    }

    #[test]
    fn bad_files_are_reported() {
        let mut short = binary(false);
        short.truncate(short.len() - 30);
        let e = load_bytes("a.ply", &short, |_| {}).unwrap_err();
        assert!(matches!(e, FormatError::Truncated { .. }), "{e}");
        for (text, want) in [
            ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", "no z"),
            ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty float radius\nend_header\n1 2 3 1\n", "truncated"),
            ("ply\nformat ascii 2.0\n", "version"),
            ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "end_header"),
            ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty float radius\nend_header\n1 2 3 -1\n", "line 9: invalid particle: radius"),
        ] {
            let e = load_bytes("a.ply", text.as_bytes(), |_| {}).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]
        #[test]
        fn mutated_files_never_panic(flips in proptest::collection::vec((0usize..400, any::<u8>()), 0..6), cut in 0usize..=400, big in any::<bool>()) {
            let mut bytes = binary(big);
            bytes.truncate(cut.min(bytes.len()));
            for (i, b) in flips {
                if i < bytes.len() {
                    bytes[i] = b;
                }
            }
            let _ = load_bytes("a.ply", &bytes, |_| {});
        }
    }
}
