//! Text-format plumbing: lines, fields, numbers, column layouts, and the parallel line
//! parser that writes particles straight into the output in file order.
//!
//! The parallel parser makes two passes over a byte range. Pass one splits it into
//! chunks at line ends and counts each chunk's lines and records (cheap, all cores);
//! pass two hands every chunk its own slice of the sink's batch, so the
//! chunks parse concurrently and their particles land exactly in file order with no
//! intermediate buffers. Errors carry the line number; the earliest one in the file wins,
//! so the error is deterministic too.

use std::mem::MaybeUninit;
use std::path::Path;

use rayon::prelude::*;

use super::resolve::{FileValues, Resolver, TypeCache};
use super::sink::MIN_RECORD_BYTES;
use super::{FormatError, Location, ParticleSetSpec, ParticleSink, Source, WINDOW};
use crate::scene::Particle;

/// Strip ASCII whitespace (including a Windows `\r`) from both ends.
pub(crate) fn trim(mut s: &[u8]) -> &[u8] {
    while let [first, rest @ ..] = s {
        if first.is_ascii_whitespace() {
            s = rest;
        } else {
            break;
        }
    }
    while let [rest @ .., last] = s {
        if last.is_ascii_whitespace() {
            s = rest;
        } else {
            break;
        }
    }
    s
}

/// A line without its `\n` and a trailing `\r`.
fn strip_cr(line: &[u8]) -> &[u8] {
    line.strip_suffix(b"\r").unwrap_or(line)
}

/// The lines of `data`, each with its `\n` (the last one may lack it): what
/// `data.split_inclusive(|&b| b == b'\n')` yields, found with memchr's vector search.
fn lines_inclusive(data: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut rest = data;
    std::iter::from_fn(move || {
        if rest.is_empty() {
            return None;
        }
        let end = memchr::memchr(b'\n', rest).map_or(rest.len(), |i| i + 1);
        let (line, tail) = rest.split_at(end);
        rest = tail;
        Some(line)
    })
}

/// Whitespace-separated fields.
pub(crate) fn fields(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|b| b.is_ascii_whitespace()).filter(|t| !t.is_empty())
}

/// Parse a decimal number (Rust's grammar: `1`, `-2.5e3`, `inf`, `nan`), correctly
/// rounded: the same bits as `str::parse::<f64>` (fast-float2 is the algorithm std uses,
/// read from bytes; the test below holds them to the same grammar). Non-finite values
/// parse here and are rejected by particle validation, which names the field.
pub(crate) fn parse_f64(tok: &[u8]) -> Option<f64> {
    fast_float2::parse(tok).ok()
}

/// Show a field in an error message, shortened.
pub(crate) fn show(tok: &[u8]) -> String {
    let s = String::from_utf8_lossy(&tok[..tok.len().min(40)]).into_owned();
    if tok.len() > 40 {
        s + "..."
    } else {
        s
    }
}

/// Sequential reader of whole lines with 1-based line numbers, for headers.
pub(crate) struct Lines<'a> {
    data: &'a [u8],
    pub pos: usize,
    /// Number of the line the next `next()` returns.
    pub line: u64,
}

impl<'a> Lines<'a> {
    pub fn new(data: &'a [u8]) -> Lines<'a> {
        Lines { data, pos: 0, line: 1 }
    }

    /// The next line (without line end) and its number; `None` at the end of the data.
    pub fn next_line(&mut self) -> Option<(&'a [u8], u64)> {
        if self.pos >= self.data.len() {
            return None;
        }
        let rest = &self.data[self.pos..];
        let (line, used) = match memchr::memchr(b'\n', rest) {
            Some(i) => (&rest[..i], i + 1),
            None => (rest, rest.len()),
        };
        self.pos += used;
        let n = self.line;
        self.line += 1;
        Some((strip_cr(line), n))
    }

    /// Skip `n` lines; returns the byte range they span, or `None` if the data has fewer.
    pub fn skip(&mut self, n: usize) -> Option<std::ops::Range<usize>> {
        self.skip_releasing(n, None)
    }

    /// [`Lines::skip`], releasing the scanned pages of `src` (whose bytes these lines are)
    /// every [`WINDOW`] bytes, so that a scan over a huge file keeps few pages resident.
    pub fn skip_releasing(&mut self, n: usize, src: Option<&Source<'_>>) -> Option<std::ops::Range<usize>> {
        let start = self.pos;
        let mut at = self.pos;
        let mut released = at;
        for _ in 0..n {
            if at - released > WINDOW {
                if let Some(src) = src {
                    src.release(&self.data[released..at]);
                }
                released = at;
            }
            if at >= self.data.len() {
                return None;
            }
            at = match memchr::memchr(b'\n', &self.data[at..]) {
                Some(i) => at + i + 1,
                None => self.data.len(),
            };
        }
        self.pos = at;
        self.line += n as u64;
        Some(start..at)
    }
}

/// Parse every record line of `data` (a sub-slice of `src`) in parallel and pass one
/// particle per record to `out`, in file order, one window at a time (each window's
/// pages are released once parsed). A window is at most [`WINDOW`] bytes, and small
/// enough that its records fit one batch of the sink. `first_line` is the number of
/// `data`'s first line; lines for which `is_record` is false (comments, blank lines) are
/// skipped. Returns the count passed on. On error, the failing window is not committed.
pub(crate) fn parse_lines_into<S, R, F>(
    src: &Source<'_>,
    data: &[u8],
    first_line: u64,
    out: &mut dyn ParticleSink,
    is_record: R,
    parse: F,
) -> Result<usize, FormatError>
where
    S: Default,
    R: Fn(&[u8]) -> bool + Sync,
    F: Fn(&[u8], Location, &mut S) -> Result<Particle, FormatError> + Sync,
{
    // A window of `b` bytes holds at most `b / MIN_RECORD_BYTES + 1` valid records (a
    // window that holds more is split, see `parse_window`).
    let window = WINDOW.min(out.batch_limit().saturating_mul(MIN_RECORD_BYTES)).max(1);
    let mut count = 0;
    let mut start = 0;
    let mut line = first_line;
    while start < data.len() {
        let end = line_end_after(data, start + window);
        let (lines, records) = parse_window(&data[start..end], line, out, &is_record, &parse)?;
        line += lines;
        count += records;
        src.release(&data[start..end]);
        start = end;
    }
    Ok(count)
}

/// The index just past the first line end at or after `at` (or the end of `data`).
fn line_end_after(data: &[u8], at: usize) -> usize {
    if at >= data.len() {
        return data.len();
    }
    match memchr::memchr(b'\n', &data[at..]) {
        Some(i) => at + i + 1,
        None => data.len(),
    }
}

/// One window of [`parse_lines_into`]: the two passes. Returns the window's line and
/// record counts.
fn parse_window<S, R, F>(
    data: &[u8],
    first_line: u64,
    out: &mut dyn ParticleSink,
    is_record: &R,
    parse: &F,
) -> Result<(u64, usize), FormatError>
where
    S: Default,
    R: Fn(&[u8]) -> bool + Sync,
    F: Fn(&[u8], Location, &mut S) -> Result<Particle, FormatError> + Sync,
{
    let chunks = split_chunks(data);
    // Pass one: lines and records per chunk.
    let counts: Vec<(u64, usize)> = chunks
        .par_iter()
        .map(|c| {
            let mut lines = 0u64;
            let mut records = 0usize;
            for line in lines_inclusive(c) {
                lines += 1;
                if is_record(strip_cr(line.strip_suffix(b"\n").unwrap_or(line))) {
                    records += 1;
                }
            }
            (lines, records)
        })
        .collect();
    let total: usize = counts.iter().map(|c| c.1).sum();
    if total > out.batch_limit() {
        // More records than one batch holds (short, invalid lines): split at a line end
        // and take the halves in turn. A single line is one record, so this ends.
        let mut mid = line_end_after(data, data.len() / 2);
        if mid == data.len() {
            mid = line_end_after(data, 0);
        }
        let (l1, r1) = parse_window(&data[..mid], first_line, out, is_record, parse)?;
        let (l2, r2) = parse_window(&data[mid..], first_line + l1, out, is_record, parse)?;
        return Ok((l1 + l2, r1 + r2));
    }
    // Hand each chunk its slice of the sink's batch.
    let mut slices: Vec<&mut [MaybeUninit<Particle>]> = Vec::with_capacity(chunks.len());
    let mut rest = out.batch(total);
    let mut starts = Vec::with_capacity(chunks.len());
    let mut line = first_line;
    for &(lines, records) in &counts {
        let (head, tail) = rest.split_at_mut(records);
        slices.push(head);
        rest = tail;
        starts.push(line);
        line += lines;
    }
    // Pass two: parse.
    let results: Vec<Result<(), FormatError>> = chunks
        .par_iter()
        .zip(slices.into_par_iter())
        .zip(starts.par_iter())
        .map(|((chunk, slots), &start)| {
            let mut state = S::default();
            let mut k = 0;
            for (i, line) in lines_inclusive(chunk).enumerate() {
                let line = strip_cr(line.strip_suffix(b"\n").unwrap_or(line));
                if !is_record(line) {
                    continue;
                }
                slots[k].write(parse(line, Location::Line(start + i as u64), &mut state)?);
                k += 1;
            }
            debug_assert_eq!(k, slots.len());
            Ok(())
        })
        .collect();
    for r in results {
        r?;
    }
    // Pass two wrote every one of the `total` slots (each chunk wrote exactly as many
    // records as pass one counted with the same predicate).
    out.commit(total);
    Ok((line - first_line, total))
}

/// Split `data` into chunks that end at line ends, a few per thread.
fn split_chunks(data: &[u8]) -> Vec<&[u8]> {
    const MIN: usize = 256 << 10;
    const MAX: usize = 16 << 20;
    let target = (data.len() / (rayon::current_num_threads() * 8)).clamp(MIN, MAX);
    let mut chunks = Vec::new();
    let mut start = 0;
    while start < data.len() {
        let mut end = (start + target).min(data.len());
        if end < data.len() {
            end = match memchr::memchr(b'\n', &data[end..]) {
                Some(i) => end + i + 1,
                None => data.len(),
            };
        }
        chunks.push(&data[start..end]);
        start = end;
    }
    chunks
}

/// What a column means.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Role {
    Skip,
    X,
    Y,
    Z,
    Radius,
    Diameter,
    Red,
    Green,
    Blue,
    Opacity,
    Type,
}

/// The meaning of each column of a table-like format (CSV, LAMMPS, extended XYZ, ASCII PLY).
#[derive(Clone, Debug)]
pub(crate) struct Layout {
    pub roles: Vec<Role>,
    pub names: Vec<String>,
    /// Colour channels are multiplied by this (1/255 for 8-bit PLY colours).
    pub color_scale: f64,
    /// Opacity is multiplied by this.
    pub opacity_scale: f64,
    /// Extra columns after the last known one are allowed (plain XYZ).
    pub allow_extra: bool,
    /// Which columns hold numbers (all but type and string columns).
    pub numeric: Vec<bool>,
    /// The columns of `color_by` and `opacity_by`, once bound ([`Layout::bind_attributes`]).
    pub attr: [Option<usize>; 2],
}

/// One parsed row.
pub(crate) struct Row<'a> {
    pub pos: [f64; 3],
    pub file: FileValues,
    pub ty: Option<&'a [u8]>,
}

impl Layout {
    pub fn new(roles: Vec<Role>, names: Vec<String>) -> Layout {
        let numeric = roles.iter().map(|&r| r != Role::Type).collect();
        Layout {
            roles,
            names,
            color_scale: 1.0,
            opacity_scale: 1.0,
            allow_extra: false,
            numeric,
            attr: [None, None],
        }
    }

    /// The names of the numeric columns, the ones `color_by` can name.
    pub fn numeric_names(&self) -> Vec<String> {
        self.names
            .iter()
            .zip(&self.numeric)
            .filter(|(_, &n)| n)
            .map(|(c, _)| c.clone())
            .collect()
    }

    /// Bind `color_by` and `opacity_by` of `spec` to their columns (exact names); a name
    /// the file lacks is an error listing the numeric columns it has.
    pub fn bind_attributes(&mut self, spec: &ParticleSetSpec, path: &Path) -> Result<(), FormatError> {
        for (slot, field) in [(0, "color_by"), (1, "opacity_by")] {
            let Some(column) = spec.attribute_columns()[slot] else {
                continue;
            };
            // The exact name, else the one name that matches without case (CSV headers
            // are read in lower case).
            let numeric = |i: &usize| self.numeric[*i];
            let exact = (0..self.names.len()).filter(numeric).find(|&i| self.names[i] == column);
            let loose: Vec<usize> = (0..self.names.len())
                .filter(numeric)
                .filter(|&i| self.names[i].eq_ignore_ascii_case(column))
                .collect();
            let found = exact.or(if loose.len() == 1 { Some(loose[0]) } else { None });
            self.attr[slot] = Some(found.ok_or_else(|| FormatError::NoColumn {
                path: path.to_owned(),
                field,
                column: column.to_owned(),
                available: self.numeric_names(),
            })?);
        }
        Ok(())
    }

    pub fn has(&self, r: Role) -> bool {
        self.roles.contains(&r)
    }

    /// Check that positions are complete and colour channels come as a triple.
    pub fn check(&self) -> Result<(), String> {
        for (r, n) in [(Role::X, "x"), (Role::Y, "y"), (Role::Z, "z")] {
            if !self.has(r) {
                return Err(format!("no {n} column; columns are: {}", self.names.join(" ")));
            }
        }
        let c = [Role::Red, Role::Green, Role::Blue].map(|r| self.has(r));
        if c.iter().any(|&h| h) && !c.iter().all(|&h| h) {
            return Err("colour needs all three channels (red, green and blue columns)".into());
        }
        // Two columns for one value (a duplicated `x`): which would win is nobody's
        // guess. Types are the formats' own business.
        let name = |i: usize| self.names.get(i).map_or("?", String::as_str);
        for (i, &r) in self.roles.iter().enumerate() {
            if matches!(r, Role::Skip | Role::Type) {
                continue;
            }
            if let Some(j) = self.roles[..i].iter().position(|&q| q == r) {
                return Err(format!(
                    "columns \"{}\" and \"{}\" give the same value (columns {} and {}); keep one",
                    name(j),
                    name(i),
                    j + 1,
                    i + 1
                ));
            }
        }
        Ok(())
    }

    /// Parse one row of fields.
    pub fn parse_row<'a>(&self, fields: impl Iterator<Item = &'a [u8]>) -> Result<Row<'a>, String> {
        let mut pos = [f64::NAN; 3];
        let mut file = FileValues::default();
        let mut color = [0.0; 3];
        let mut ty = None;
        let mut n = 0;
        for tok in fields {
            let Some(&role) = self.roles.get(n) else {
                // Counted, and rejected below unless extra columns are allowed.
                n += 1;
                continue;
            };
            let num = || {
                parse_f64(tok).ok_or_else(|| {
                    format!(
                        "column {} ({}): expected a number, found \"{}\"",
                        n + 1,
                        self.names[n],
                        show(tok)
                    )
                })
            };
            for slot in 0..2 {
                if self.attr[slot] == Some(n) {
                    file.attr[slot] = Some(num()?);
                }
            }
            match role {
                Role::Skip => {}
                Role::X => pos[0] = num()?,
                Role::Y => pos[1] = num()?,
                Role::Z => pos[2] = num()?,
                Role::Radius => file.radius = Some(num()?),
                Role::Diameter => file.radius = Some(0.5 * num()?),
                Role::Red => color[0] = num()? * self.color_scale,
                Role::Green => color[1] = num()? * self.color_scale,
                Role::Blue => color[2] = num()? * self.color_scale,
                Role::Opacity => file.opacity = Some(num()? * self.opacity_scale),
                Role::Type => ty = Some(tok),
            }
            n += 1;
        }
        if n < self.roles.len() || (n > self.roles.len() && !self.allow_extra) {
            return Err(format!(
                "expected {} columns ({}), found {n}",
                self.roles.len(),
                self.names.join(" ")
            ));
        }
        if self.has(Role::Red) {
            file.color = Some(color);
        }
        Ok(Row { pos, file, ty })
    }
}

/// Parse rows of `layout` (whitespace-separated, or comma-separated with `comma`) in
/// parallel into `out`; see [`parse_lines_into`]. `map_pos` turns the row's coordinates
/// into world space (scaled LAMMPS coordinates).
#[allow(clippy::too_many_arguments)]
pub(crate) fn parse_rows_into<R>(
    src: &Source<'_>,
    data: &[u8],
    first_line: u64,
    out: &mut dyn ParticleSink,
    layout: &Layout,
    resolver: &Resolver<'_>,
    comma: bool,
    is_record: R,
    map_pos: &(dyn Fn([f64; 3]) -> [f64; 3] + Sync),
) -> Result<usize, FormatError>
where
    R: Fn(&[u8]) -> bool + Sync,
{
    let typed = layout.has(Role::Type);
    let untyped = resolver.untyped();
    parse_lines_into(
        src,
        data,
        first_line,
        out,
        is_record,
        |line, at, cache: &mut TypeCache| {
            let row = if comma {
                match layout.parse_csv_row_fast(line) {
                    Some(row) => Ok(row),
                    None => layout.parse_row(line.split(|&b| b == b',').map(|f| unquote(trim(f)))),
                }
            } else {
                layout.parse_row(fields(line))
            }
            .map_err(|m| FormatError::syntax(resolver.path, at, m))?;
            let (d, name) = match (typed, row.ty) {
                (true, Some(t)) => (cache.get(resolver, t), Some(t)),
                _ => (untyped, None),
            };
            let name = name.map(String::from_utf8_lossy);
            resolver.finish(map_pos(row.pos), row.file, &d, name.as_deref(), at)
        },
    )
}

/// Strip one pair of surrounding double quotes.
pub(crate) fn unquote(f: &[u8]) -> &[u8] {
    f.strip_prefix(b"\"").and_then(|f| f.strip_suffix(b"\"")).unwrap_or(f)
}

#[cfg(test)]
mod tests;
