//! MMPLD: MegaMol's binary particle list files, versions 1.0 to 1.3 (100 to 103).
//!
//! Layout (little-endian), as MegaMol's `MMPLDDataSource` and the `mmpld` library
//! (UniStuttgart-VISUS/mmpld, `list_header.inl`, `frame_header.inl`) read it:
//!
//! ```text
//! file   = "MMPLD\0" u16:version u32:frames f32[6]:bbox f32[6]:clipbox u64[frames+1]:frame_table frame*
//! frame  = [f32:timestamp if version >= 102] u32:lists list*
//! list   = u8:vertex_type u8:colour_type
//!          [f32:global_radius   if vertex_type is float_xyz, short_xyz or double_xyz]
//!          [u8[4]:global_rgba   if colour_type is none]
//!          [f32:min f32:max     if colour_type is float_i or double_i (32-bit even for double)]
//!          u64:count [f32[6]:list_bbox if version == 103] particle[count]
//!          [u32:clusters u64:bytes u8[bytes] if version == 101]
//! ```
//!
//! Vertex types: 0 none, 1 float xyz, 2 float xyzr, 3 short xyz (u16), 4 double xyz.
//! Colour types: 0 none, 1 u8 rgb, 2 u8 rgba, 3 f32 intensity, 4 f32 rgb, 5 f32 rgba,
//! 6 u16 rgba, 7 f64 intensity. Integer colours are divided by their maximum; the alpha of
//! RGBA types is the opacity; an intensity `i` becomes the grey `(i − min)/(max − min)`,
//! clamped to `[0, 1]` (or `i` clamped, when `max <= min`). Lists of vertex type none
//! carry no positions and give no particles.
//!
//! Some writers claim 1.3 but omit the frame timestamp; each frame is walked both ways
//! and the reading that ends exactly at the frame table's next offset wins.
//!
//! `color_by = "intensity"` (and `opacity_by`) maps the raw intensity through the set's
//! colour map and range instead of the file's grey ramp.
//!
//! Precedence for MMPLD: per-particle radius (xyzr) and colour, then `[particles.types]`
//! keyed by the list's index in the frame (`"0"`, `"1"`, ...), then the list's global
//! radius and colour (with its alpha as opacity), then the set's defaults.

use std::path::Path;

use super::resolve::{FileValues, Resolver, TypeDefaults};
use super::{parse_fixed_into, FormatError, Location, ParticleSetSpec, ParticleSink, Source};

const HEADER: usize = 60;

/// One particle list's header, as read.
#[derive(Clone, Debug, PartialEq)]
pub struct ListHeader {
    pub vertex_type: u8,
    pub colour_type: u8,
    pub global_radius: Option<f32>,
    pub global_rgba: Option<[u8; 4]>,
    pub intensity_range: Option<[f32; 2]>,
    pub count: u64,
    /// File offset of the first particle.
    pub data: usize,
}

impl ListHeader {
    fn vertex_size(&self) -> usize {
        [0, 12, 16, 6, 24][self.vertex_type as usize]
    }

    fn stride(&self) -> usize {
        self.vertex_size() + [0, 3, 4, 4, 12, 16, 8, 8][self.colour_type as usize]
    }
}

/// A little-endian cursor over `data` with truncation errors.
struct Cursor<'a> {
    data: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl Cursor<'_> {
    fn take(&mut self, n: usize, what: &str) -> Result<&[u8], FormatError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.data.len());
        let Some(end) = end else {
            return Err(FormatError::truncated(
                self.path,
                Location::Byte(self.at as u64),
                what.to_owned(),
            ));
        };
        let b = &self.data[self.at..end];
        self.at = end;
        Ok(b)
    }
    fn u8(&mut self, what: &str) -> Result<u8, FormatError> {
        Ok(self.take(1, what)?[0])
    }
    fn u16(&mut self, what: &str) -> Result<u16, FormatError> {
        Ok(u16::from_le_bytes(self.take(2, what)?.try_into().expect("2 bytes")))
    }
    fn u32(&mut self, what: &str) -> Result<u32, FormatError> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    fn u64(&mut self, what: &str) -> Result<u64, FormatError> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    fn f32(&mut self, what: &str) -> Result<f32, FormatError> {
        Ok(f32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
}

/// Walk one frame's list headers from `start`; returns the lists and where the frame ends.
fn walk_frame(
    data: &[u8],
    path: &Path,
    start: usize,
    version: u16,
    timestamp: bool,
) -> Result<(Vec<ListHeader>, usize), FormatError> {
    let mut c = Cursor { data, at: start, path };
    if timestamp {
        c.f32("the frame timestamp")?;
    }
    let lists = c.u32("the frame's list count")?;
    let mut out = Vec::new();
    for li in 0..lists {
        let at = c.at;
        let vertex_type = c.u8("a list's vertex type")?;
        let colour_type = c.u8("a list's colour type")?;
        if vertex_type > 4 {
            return Err(FormatError::syntax(
                path,
                Location::Byte(at as u64),
                format!("list {li}: unknown vertex type {vertex_type} (expected 0 to 4)"),
            ));
        }
        if colour_type > 7 {
            return Err(FormatError::syntax(
                path,
                Location::Byte(at as u64 + 1),
                format!("list {li}: unknown colour type {colour_type} (expected 0 to 7)"),
            ));
        }
        let global_radius = if matches!(vertex_type, 1 | 3 | 4) {
            Some(c.f32("the list's global radius")?)
        } else {
            None
        };
        let global_rgba = if colour_type == 0 {
            Some(c.take(4, "the list's global colour")?.try_into().expect("4 bytes"))
        } else {
            None
        };
        let intensity_range = if matches!(colour_type, 3 | 7) {
            Some([c.f32("the intensity range")?, c.f32("the intensity range")?])
        } else {
            None
        };
        let count = c.u64("the list's particle count")?;
        if version == 103 {
            c.take(24, "the list's bounding box")?;
        }
        let mut h = ListHeader {
            vertex_type,
            colour_type,
            global_radius,
            global_rgba,
            intensity_range,
            count,
            data: c.at,
        };
        let bytes = usize::try_from(count).ok().and_then(|n| n.checked_mul(h.stride()));
        let Some(bytes) = bytes else {
            return Err(FormatError::truncated(
                path,
                Location::Byte(c.at as u64),
                format!("{count} particles"),
            ));
        };
        c.take(
            bytes,
            &format!("{count} particles of {} bytes in list {li}", h.stride()),
        )?;
        if version == 101 {
            c.u32("the list's cluster count")?;
            let n = c.u64("the list's cluster data size")?;
            let n = usize::try_from(n).unwrap_or(usize::MAX);
            c.take(n, "the list's cluster data")?;
        }
        h.data = h.data.min(data.len());
        out.push(h);
    }
    Ok((out, c.at))
}

/// Parse frame `frame` of an MMPLD file into `out`.
pub(crate) fn parse(
    src: &Source<'_>,
    path: &Path,
    spec: &ParticleSetSpec,
    frame: usize,
    out: &mut dyn ParticleSink,
) -> Result<(), FormatError> {
    let data = src.bytes();
    let mut c = Cursor { data, at: 0, path };
    if c.take(6, "the MMPLD magic")? != b"MMPLD\0" {
        return Err(FormatError::syntax(
            path,
            Location::Byte(0),
            "not an MMPLD file: expected the magic \"MMPLD\\0\"",
        ));
    }
    let version = c.u16("the version")?;
    if !(100..=103).contains(&version) {
        return Err(FormatError::syntax(
            path,
            Location::Byte(6),
            format!("MMPLD version {version} is not supported (expected 100 to 103)"),
        ));
    }
    let frames = c.u32("the frame count")? as usize;
    c.take(48, "the bounding and clipping boxes")?;
    debug_assert_eq!(c.at, HEADER);
    if frame >= frames {
        return Err(FormatError::FrameOutOfRange {
            path: path.to_owned(),
            frame,
            count: frames,
        });
    }
    // Only the two table entries around the frame are needed.
    c.at = HEADER + 8 * frame;
    let start = c.u64("the frame table")?;
    let end = c.u64("the frame table")?;
    let table_end = HEADER + 8 * (frames + 1);
    if start < table_end as u64 || end < start {
        return Err(FormatError::syntax(
            path,
            Location::Byte((HEADER + 8 * frame) as u64),
            format!("frame table entries {start}..{end} of frame {frame} are not increasing offsets past the table"),
        ));
    }
    if end > data.len() as u64 {
        return Err(FormatError::truncated(
            path,
            Location::Byte(data.len() as u64),
            format!("frame {frame} up to byte {end}"),
        ));
    }
    let (start, end) = (start as usize, end as usize);
    let with = walk_frame(data, path, start, version, version >= 102);
    let lists = match with {
        Ok((lists, e)) if e == end => lists,
        other => {
            // A "1.3" file without timestamps, or padding after the frame.
            let without = if version >= 102 {
                walk_frame(data, path, start, version, false)
                    .ok()
                    .filter(|(_, e)| *e == end)
            } else {
                None
            };
            match (without, other) {
                (Some((lists, _)), _) => lists,
                (None, Ok((lists, e))) if e <= end => lists,
                (None, Ok((_, e))) => {
                    return Err(FormatError::syntax(
                        path,
                        Location::Byte(end as u64),
                        format!("frame {frame} runs past its frame-table end (to byte {e})"),
                    ));
                }
                (None, Err(err)) => return Err(err),
            }
        }
    };
    let total: u64 = lists.iter().filter(|l| l.vertex_type != 0).map(|l| l.count).sum();
    check_attributes(spec, path, frame, &lists)?;
    out.reserve(usize::try_from(total).unwrap_or(usize::MAX));
    let resolver = Resolver::new(src, path, spec, false);
    for (li, list) in lists.iter().enumerate() {
        if list.vertex_type == 0 {
            continue;
        }
        let global = FileValues {
            radius: list.global_radius.map(f64::from),
            color: list.global_rgba.map(|c| [c[0], c[1], c[2]].map(|v| v as f64 / 255.0)),
            opacity: list.global_rgba.map(|c| c[3] as f64 / 255.0),
            attr: [None, None],
        };
        let d = resolver.for_list(&li.to_string(), global);
        parse_list(src, list, &resolver, &d, out)?;
    }
    Ok(())
}

/// The numeric columns MMPLD offers to `color_by`: `intensity`, when every list with
/// particles carries one (colour types 3 and 7).
pub(crate) fn columns(lists: &[ListHeader]) -> Vec<String> {
    let with = lists.iter().filter(|l| l.vertex_type != 0);
    if with.clone().next().is_some() && with.clone().all(|l| matches!(l.colour_type, 3 | 7)) {
        vec!["intensity".to_owned()]
    } else {
        Vec::new()
    }
}

/// `color_by` and `opacity_by` can only name `intensity`, and only if every list has it.
fn check_attributes(
    spec: &ParticleSetSpec,
    path: &Path,
    frame: usize,
    lists: &[ListHeader],
) -> Result<(), FormatError> {
    for (field, column) in ["color_by", "opacity_by"].into_iter().zip(spec.attribute_columns()) {
        let Some(column) = column else { continue };
        let bare = lists
            .iter()
            .position(|l| l.vertex_type != 0 && !matches!(l.colour_type, 3 | 7));
        if column.eq_ignore_ascii_case("intensity") && bare.is_none() {
            continue;
        }
        let available = match bare {
            Some(li) if column.eq_ignore_ascii_case("intensity") => vec![format!(
                "(none: list {li} of frame {frame} has colour type {} and no intensity)",
                lists[li].colour_type
            )],
            _ => columns(lists),
        };
        return Err(FormatError::NoColumn {
            path: path.to_owned(),
            field,
            column: column.to_owned(),
            available,
        });
    }
    Ok(())
}

fn parse_list(
    src: &Source<'_>,
    l: &ListHeader,
    resolver: &Resolver<'_>,
    d: &TypeDefaults,
    out: &mut dyn ParticleSink,
) -> Result<(), FormatError> {
    let data = src.bytes();
    let count = l.count as usize;
    let vsize = l.vertex_size();
    let (vt, ct) = (l.vertex_type, l.colour_type);
    let [imin, imax] = l.intensity_range.unwrap_or([0.0, 1.0]).map(f64::from);
    let grey = move |i: f64| {
        let g = if imax > imin { (i - imin) / (imax - imin) } else { i };
        g.clamp(0.0, 1.0)
    };
    parse_fixed_into(src, &data[l.data..], l.data as u64, l.stride(), count, out, |r, at| {
        let f = |o: usize| f32::from_le_bytes(r[o..o + 4].try_into().expect("4 bytes")) as f64;
        let d64 = |o: usize| f64::from_le_bytes(r[o..o + 8].try_into().expect("8 bytes"));
        let u16v = |o: usize| u16::from_le_bytes(r[o..o + 2].try_into().expect("2 bytes")) as f64;
        let mut file = FileValues::default();
        let center = match vt {
            1 => [f(0), f(4), f(8)],
            2 => {
                file.radius = Some(f(12));
                [f(0), f(4), f(8)]
            }
            3 => [u16v(0), u16v(2), u16v(4)],
            _ => [d64(0), d64(8), d64(16)],
        };
        let c = vsize;
        match ct {
            1 => file.color = Some([r[c], r[c + 1], r[c + 2]].map(|v| v as f64 / 255.0)),
            2 => {
                file.color = Some([r[c], r[c + 1], r[c + 2]].map(|v| v as f64 / 255.0));
                file.opacity = Some(r[c + 3] as f64 / 255.0);
            }
            3 => {
                file.color = Some([grey(f(c)); 3]);
                file.attr = [Some(f(c)); 2];
            }
            4 => file.color = Some([f(c), f(c + 4), f(c + 8)]),
            5 => {
                file.color = Some([f(c), f(c + 4), f(c + 8)]);
                file.opacity = Some(f(c + 12));
            }
            6 => {
                file.color = Some([u16v(c), u16v(c + 2), u16v(c + 4)].map(|v| v / 65535.0));
                file.opacity = Some(u16v(c + 6) / 65535.0);
            }
            7 => {
                file.color = Some([grey(d64(c)); 3]);
                file.attr = [Some(d64(c)); 2];
            }
            _ => {}
        }
        resolver.finish(center, file, d, None, at)
    })
}

/// One list for [`write_for_tests`]: `(vertex_type, colour_type, global_radius, global_rgba,
/// particle bytes, count)`.
pub type TestList = (u8, u8, f32, [u8; 4], Vec<u8>, u64);

/// Write an MMPLD file (little-endian): for tests and the load benchmark. Each frame is a
/// list of `(vertex_type, colour_type, global_radius, global_rgba, particle bytes, count)`.
#[doc(hidden)]
pub fn write_for_tests(version: u16, timestamps: bool, frames: &[Vec<TestList>]) -> Vec<u8> {
    let mut b = b"MMPLD\0".to_vec();
    b.extend(version.to_le_bytes());
    b.extend((frames.len() as u32).to_le_bytes());
    b.extend([0u8; 48]);
    let table_at = b.len();
    b.resize(table_at + 8 * (frames.len() + 1), 0);
    let mut offsets = vec![b.len() as u64];
    for lists in frames {
        if timestamps {
            b.extend(1.5f32.to_le_bytes());
        }
        b.extend((lists.len() as u32).to_le_bytes());
        for (vt, ct, radius, rgba, bytes, count) in lists {
            b.extend([*vt, *ct]);
            if matches!(vt, 1 | 3 | 4) {
                b.extend(radius.to_le_bytes());
            }
            if *ct == 0 {
                b.extend(rgba);
            }
            if matches!(ct, 3 | 7) {
                b.extend(0f32.to_le_bytes());
                b.extend(2f32.to_le_bytes());
            }
            b.extend(count.to_le_bytes());
            if version == 103 {
                b.extend([0u8; 24]);
            }
            b.extend(bytes);
            if version == 101 {
                b.extend(0u32.to_le_bytes());
                b.extend(0u64.to_le_bytes());
            }
        }
        offsets.push(b.len() as u64);
    }
    for (i, o) in offsets.iter().enumerate() {
        b[table_at + 8 * i..table_at + 8 * i + 8].copy_from_slice(&o.to_le_bytes());
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::test_util::*;
    use crate::formats::TypeOverride;
    use proptest::prelude::*;

    fn f32s(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    /// Two lists: float xyzr + u8 rgba, and double xyz with a global radius and colour.
    fn two_lists() -> Vec<TestList> {
        let mut a = f32s(&[1.0, 2.0, 3.0, 0.5]);
        a.extend([255, 0, 0, 51]);
        a.extend(f32s(&[4.0, 5.0, 6.0, 0.25]));
        a.extend([0, 255, 0, 255]);
        let b: Vec<u8> = [7.0f64, 8.0, 9.0].iter().flat_map(|x| x.to_le_bytes()).collect();
        vec![(2, 2, 0.0, [0; 4], a, 2), (4, 0, 0.75, [0, 0, 255, 255], b, 1)]
    }

    fn expected() -> Vec<crate::scene::Particle> {
        vec![
            p([1.0, 2.0, 3.0], 0.5, [1.0, 0.0, 0.0], 0.2),
            p([4.0, 5.0, 6.0], 0.25, [0.0, 1.0, 0.0], 1.0),
            p([7.0, 8.0, 9.0], 0.75, [0.0, 0.0, 1.0], 1.0),
        ]
    }

    #[test]
    fn every_version_and_several_lists() {
        for (version, ts) in [(100, false), (101, false), (102, true), (103, true), (103, false)] {
            let bytes = write_for_tests(version, ts, &[two_lists()]);
            assert_eq!(
                load_bytes("a.mmpld", &bytes, |_| {}).unwrap(),
                expected(),
                "version {version} timestamps {ts}"
            );
        }
    }

    #[test]
    fn frames_colour_types_and_list_overrides() {
        // Frame 1: float xyz with float intensity, short xyz with u16 rgba, float xyz with float rgb.
        let mut i = f32s(&[0.0, 0.0, 0.0]);
        i.extend(f32s(&[1.0])); // grey (1 - 0)/(2 - 0)
        let mut s: Vec<u8> = [1u16, 2, 3].iter().flat_map(|x| x.to_le_bytes()).collect();
        s.extend([65535u16, 0, 0, 65535].iter().flat_map(|x| x.to_le_bytes()));
        let rgb = f32s(&[1.0, 1.0, 1.0, 0.1, 0.2, 0.3]);
        let frame1 = vec![
            (1, 3, 0.5, [0; 4], i, 1),
            (3, 6, 2.0, [0; 4], s, 1),
            (1, 4, 1.0, [0; 4], rgb, 1),
            (0, 0, 0.0, [0; 4], vec![], 5),
        ];
        let bytes = write_for_tests(103, true, &[two_lists(), frame1]);
        let ps = load_bytes("a.mmpld", &bytes, |s| {
            s.frame = Some(1);
            s.types.insert(
                "2".into(),
                TypeOverride {
                    radius: Some(3.0),
                    color: Some([9.0, 9.0, 9.0]),
                    opacity: Some(0.5),
                },
            );
        })
        .unwrap();
        assert_eq!(
            ps,
            vec![
                p([0.0; 3], 0.5, [0.5; 3], 1.0),
                p([1.0, 2.0, 3.0], 2.0, [1.0, 0.0, 0.0], 1.0),
                // The list's per-particle colour beats the override; its radius does not exist.
                p([1.0; 3], 3.0, [0.1f32 as f64, 0.2f32 as f64, 0.3f32 as f64], 0.5),
            ]
        );
        let e = load_bytes("a.mmpld", &bytes, |s| s.frame = Some(2)).unwrap_err();
        assert!(matches!(e, FormatError::FrameOutOfRange { count: 2, .. }), "{e}");
    }

    #[test]
    fn bad_files_are_reported() {
        let good = write_for_tests(102, true, &[two_lists()]);
        let mut short = good.clone();
        short.truncate(good.len() - 5);
        let e = load_bytes("a.mmpld", &short, |_| {}).unwrap_err();
        assert!(matches!(e, FormatError::Truncated { .. }), "{e}");
        let mut bad = good.clone();
        bad[6] = 99;
        assert!(load_bytes("a.mmpld", &bad, |_| {})
            .unwrap_err()
            .to_string()
            .contains("version"));
        let mut neg = good.clone();
        // The first particle's radius (after magic, header, table, timestamp, list count, list header).
        let r = HEADER + 16 + 4 + 4 + 2 + 8 + 12;
        neg[r..r + 4].copy_from_slice(&(-1f32).to_le_bytes());
        let e = load_bytes("a.mmpld", &neg, |_| {}).unwrap_err();
        assert!(
            matches!(e, FormatError::InvalidParticle { at: Location::Byte(b), .. } if b == (r - 12) as u64),
            "{e}"
        );
        let mut vt = good;
        vt[HEADER + 16 + 8] = 9;
        assert!(load_bytes("a.mmpld", &vt, |_| {})
            .unwrap_err()
            .to_string()
            .contains("unknown vertex type 9"));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]
        #[test]
        fn mutated_files_never_panic(flips in proptest::collection::vec((0usize..200, any::<u8>()), 0..6), cut in 0usize..=200, version in 100u16..=103) {
            let mut bytes = write_for_tests(version, version >= 102, &[two_lists()]);
            bytes.truncate(cut.min(bytes.len()));
            for (i, b) in flips {
                if i < bytes.len() {
                    bytes[i] = b;
                }
            }
            let _ = load_bytes("a.mmpld", &bytes, |_| {});
        }
    }
}
