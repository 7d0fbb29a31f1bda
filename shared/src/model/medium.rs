//! The medium along one ray (MODEL.md §1, §2, §5): chords, the sweep that turns them
//! into pieces of constant `σ`, the opaque clipping, and the closed form of §2.
//!
//! A ray crosses spheres in chords; the medium is piecewise constant between the sorted
//! chord end points (§1). [`Sweep`] turns chords into those pieces, [`clip_and_cut`]
//! stops a ray at the first opaque particle (§5), and [`simple_radiance`] evaluates the
//! closed form of §2 over the pieces.

use super::opacity::opacity;
use crate::geometry::{Sphere, U};

/// A chord of sphere `index` along a ray: `t ∈ [t_in, t_out]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Chord {
    pub t_in: f64,
    pub t_out: f64,
    /// `t_out − t_in` as accurately as the geometry knows it: `2·half` from the
    /// discriminant while the chord is whole, the difference once it is clipped
    /// (docs/MODEL.md §9.1). Never the difference of two large, nearly equal end points.
    pub len: f64,
    /// A bound on each end point's error (docs/MODEL.md §9.1).
    pub err: f64,
    pub index: u32,
    /// Uses the extended source (front-k, MODEL.md §4). Always true on secondary rays.
    pub ext: bool,
}

impl Chord {
    /// The chord of a [`crate::geometry::Hit`] with positive half-length.
    #[inline]
    pub fn from_hit(h: &crate::geometry::Hit, index: u32, ext: bool) -> Chord {
        Chord {
            t_in: h.t_in,
            t_out: h.t_out,
            len: 2.0 * h.half,
            err: h.err,
            index,
            ext,
        }
    }
}

/// Sort chords by `(t_in, index)` (MODEL.md §8). The keys are distinct (one chord per
/// sphere), so every sort gives the same order.
///
/// A secondary ray's chords come from a list ordered by entry key
/// (`LightCandidates::order_by_entry`) and arrive nearly sorted: up to
/// [`INSERTION_SORT_MAX`] of them, a plain insertion sort finishes in about one
/// comparison a chord, where the library's small-slice sort still ran its sorting network
/// (4 % of the protein's render). A chord already after its predecessor stays where it is,
/// unread and unwritten beyond that one comparison.
pub fn sort_chords(chords: &mut [Chord]) {
    if chords.len() > INSERTION_SORT_MAX {
        chords.sort_unstable_by(chord_order);
        return;
    }
    for i in 1..chords.len() {
        let c = chords[i];
        if chord_before(&c, &chords[i - 1]) {
            insert_sorted(chords, i, c);
        }
    }
}

/// Put `c` into `chords[..=k]`, whose first `k` chords are sorted (the order of
/// [`sort_chords`]): those after `c` move up by one, into `chords[k]` at the last.
#[inline(always)]
fn insert_sorted(chords: &mut [Chord], k: usize, c: Chord) {
    let mut j = k;
    while j > 0 && chord_before(&c, &chords[j - 1]) {
        chords[j] = chords[j - 1];
        j -= 1;
    }
    chords[j] = c;
}

/// The order of [`sort_chords`]: `t_in` by `f64::total_cmp`, then `index`.
#[inline]
fn chord_order(a: &Chord, b: &Chord) -> std::cmp::Ordering {
    a.t_in.total_cmp(&b.t_in).then(a.index.cmp(&b.index))
}

/// `chord_order(a, b)` is `Less`, deciding by the plain comparison of `t_in` where it
/// can: two numbers that compare unequal are ordered alike by `<` and by `total_cmp`, so
/// only equal ones (and `±0`, and NaN) need the full order.
#[inline(always)]
fn chord_before(a: &Chord, b: &Chord) -> bool {
    if a.t_in < b.t_in {
        return true;
    }
    if a.t_in > b.t_in {
        return false;
    }
    chord_order(a, b).is_lt()
}

/// The most chords [`sort_chords`] sorts by insertion (a secondary ray's are some ten).
pub const INSERTION_SORT_MAX: usize = 32;

/// One piece of constant medium on `[t0, t1]` (MODEL.md §1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Piece {
    pub t0: f64,
    pub t1: f64,
    /// `σ_k`: total extinction.
    pub sigma: f64,
    /// The part of `σ_k` from particles that use the extended source.
    pub sigma_ext: f64,
    /// `Σ σ_i C_i` over the particles that use the simple source.
    pub emit_simple: [f64; 3],
    /// `ε_k / σ_k` over all particles: the colour of the simple model on this piece.
    pub color: [f64; 3],
    /// `Δ_k`, the piece's length (a chord's `len` where the piece is one whole chord).
    pub len: f64,
    /// A bound on the relative error of `σ_k`, `σ_ext` and the colour sums from the
    /// running sums of an overlap (0 for a piece of one particle).
    pub rel_err: f64,
}

/// Running sums over the chords that cover the current point of a sweep.
///
/// Entering adds, leaving subtracts; subtraction can cancel digits (a huge `σ` leaving
/// next to a small one), so an error bound is kept and the sums are recomputed from the
/// members whenever it exceeds `1e-10` of the total. The decision depends only on the
/// computed values, so the result is deterministic.
#[derive(Default)]
struct ActiveSums {
    members: Vec<usize>,
    alive: Vec<bool>,
    alive_count: usize,
    sigma: f64,
    sigma_ext: f64,
    emit_simple: [f64; 3],
    emit_all: [f64; 3],
    err: f64,
}

impl ActiveSums {
    fn reset(&mut self, n: usize) {
        self.members.clear();
        self.alive.clear();
        self.alive.resize(n, false);
        self.alive_count = 0;
        self.sigma = 0.0;
        self.sigma_ext = 0.0;
        self.emit_simple = [0.0; 3];
        self.emit_all = [0.0; 3];
        self.err = 0.0;
    }

    #[inline(always)]
    fn apply(&mut self, s: &Sphere, ext: bool, sign: f64) {
        let before = self.sigma;
        self.sigma += sign * s.sigma;
        if ext {
            self.sigma_ext += sign * s.sigma;
        }
        for c in 0..3 {
            let e = sign * s.sigma * s.color[c];
            self.emit_all[c] += e;
            if !ext {
                self.emit_simple[c] += e;
            }
        }
        self.err += f64::EPSILON * before.max(self.sigma);
    }

    #[inline(always)]
    fn enter(&mut self, pos: usize, s: &Sphere, ext: bool) {
        self.members.push(pos);
        self.alive[pos] = true;
        self.alive_count += 1;
        self.apply(s, ext, 1.0);
    }

    #[inline(always)]
    fn leave(&mut self, pos: usize, s: &Sphere, ext: bool) {
        self.alive[pos] = false;
        self.alive_count -= 1;
        self.apply(s, ext, -1.0);
        if self.members.len() > 2 * self.alive_count + 8 {
            let alive = &self.alive;
            self.members.retain(|&m| alive[m]);
        }
    }

    /// The piece values, recomputing the sums if rounding may have built up.
    #[inline(always)]
    fn piece(&mut self, t0: f64, t1: f64, chords: &[Chord], spheres: &[Sphere]) -> Piece {
        if self.err > 1e-10 * self.sigma || self.alive_count == 1 {
            let alive = &self.alive;
            self.members.retain(|&m| alive[m]);
            self.sigma = 0.0;
            self.sigma_ext = 0.0;
            self.emit_simple = [0.0; 3];
            self.emit_all = [0.0; 3];
            for &m in &self.members {
                let s = &spheres[chords[m].index as usize];
                self.sigma += s.sigma;
                if chords[m].ext {
                    self.sigma_ext += s.sigma;
                }
                for c in 0..3 {
                    self.emit_all[c] += s.sigma * s.color[c];
                    if !chords[m].ext {
                        self.emit_simple[c] += s.sigma * s.color[c];
                    }
                }
            }
            self.err = 0.0;
        }
        let color = if self.alive_count == 1 {
            // One particle: its colour exactly, not (σC)/σ.
            spheres[chords[self.members[0]].index as usize].color
        } else {
            let inv = 1.0 / self.sigma;
            [self.emit_all[0] * inv, self.emit_all[1] * inv, self.emit_all[2] * inv]
        };
        // The running sums' bound, the rounding of a fresh sum over the members, and
        // of the division for the colour.
        // A single member was summed afresh: its σ and colour exactly.
        let rel_err = if self.alive_count == 1 {
            0.0
        } else {
            self.err / self.sigma + (self.members.len() as f64 + 2.0) * 2.0 * U
        };
        Piece {
            t0,
            t1,
            sigma: self.sigma,
            sigma_ext: self.sigma_ext,
            emit_simple: self.emit_simple,
            color,
            len: t1 - t0,
            rel_err,
        }
    }
}

/// Turns chords (sorted by `(t_in, index)`, clipped to the ray's interval, none
/// opaque, as [`clip_and_cut_between`] leaves them) into pieces of constant medium.
/// Reusable scratch space.
///
/// The exits are taken in the order of `(t_out, index, position)`: a chord's exit comes
/// after its own entry (`t_out > t_in`), and every chord that ends by the current point
/// has entered before it, so sorting all exits once gives the same events, in the same
/// order, as a priority queue of the chords entered so far, and the same sums bit for
/// bit, at a fraction of a queue's cost. Primary rays use it; secondary rays, which need
/// no front-k split, sum each piece afresh instead ([`super::shadow::SecondarySweep`]).
#[derive(Default)]
pub struct Sweep {
    sums: ActiveSums,
    exits: Vec<(f64, u32, u32)>,
}

impl Sweep {
    /// Append the pieces of positive length and non-zero `σ` to `out`, in order.
    pub fn pieces(&mut self, chords: &[Chord], spheres: &[Sphere], out: &mut Vec<Piece>) {
        // Chords that do not overlap are their own pieces: the common case, without the
        // event queue. The values are the ones the general sweep computes for a single
        // particle, bit for bit.
        if chords.windows(2).all(|w| w[1].t_in >= w[0].t_out) {
            for c in chords {
                let s = &spheres[c.index as usize];
                if s.sigma > 0.0 {
                    out.push(Piece {
                        t0: c.t_in,
                        t1: c.t_out,
                        sigma: s.sigma,
                        sigma_ext: if c.ext { s.sigma } else { 0.0 },
                        emit_simple: if c.ext { [0.0; 3] } else { s.color.map(|x| s.sigma * x) },
                        color: s.color,
                        len: c.len,
                        rel_err: 0.0,
                    });
                }
            }
            return;
        }
        let Some(first) = chords.first() else {
            return;
        };
        self.sums.reset(chords.len());
        self.exits.clear();
        // A chord of no length (which clipping never leaves) has no piece: it is skipped,
        // so every exit comes after its entry.
        let real = |c: &Chord| c.t_in < c.t_out;
        self.exits.extend(
            chords
                .iter()
                .enumerate()
                .filter(|(_, c)| real(c))
                .map(|(pos, c)| (c.t_out, c.index, pos as u32)),
        );
        let key =
            |a: &(f64, u32, u32), b: &(f64, u32, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2));
        if self.exits.len() <= 32 {
            insertion_sort(&mut self.exits, key);
        } else {
            self.exits.sort_unstable_by(key);
        }
        let (mut next, mut gone) = (0, 0);
        let mut t_cur = first.t_in;
        loop {
            let t_entry = chords.get(next).map(|c| c.t_in);
            let t_exit = self.exits.get(gone).map(|e| e.0);
            let t_next = match (t_entry, t_exit) {
                (None, None) => break,
                (Some(a), None) => a,
                (None, Some(b)) => b,
                (Some(a), Some(b)) => a.min(b),
            };
            if t_next > t_cur && self.sums.alive_count > 0 {
                let p = self.sums.piece(t_cur, t_next, chords, spheres);
                if p.sigma > 0.0 {
                    out.push(p);
                }
            }
            t_cur = t_next;
            while let Some(&(t, _, pos)) = self.exits.get(gone) {
                if t > t_cur {
                    break;
                }
                gone += 1;
                let c = &chords[pos as usize];
                self.sums.leave(pos as usize, &spheres[c.index as usize], c.ext);
            }
            while let Some(c) = chords.get(next) {
                if c.t_in > t_cur {
                    break;
                }
                if real(c) {
                    self.sums.enter(next, &spheres[c.index as usize], c.ext);
                }
                next += 1;
            }
        }
    }
}

/// Sort a short slice in place (stable; the keys here are unique anyway).
fn insertion_sort<T: Copy>(v: &mut [T], less: impl Fn(&T, &T) -> std::cmp::Ordering) {
    for i in 1..v.len() {
        let x = v[i];
        let mut j = i;
        while j > 0 && less(&x, &v[j - 1]) == std::cmp::Ordering::Less {
            v[j] = v[j - 1];
            j -= 1;
        }
        v[j] = x;
    }
}

/// Where a ray's chords meet an opaque particle (MODEL.md §5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OpaqueHit {
    /// Entry parameter, clipped to the ray's start.
    pub t: f64,
    /// The ray starts inside it (`t_in < 0`).
    pub inside: bool,
}

/// Clip chords to `[0, d_max]`, find the first opaque entry, drop everything behind it
/// and clip what straddles it. Opaque chords that start at that entry (ties) are moved
/// to `opaque`, sorted by index; the rest stay in `chords`, sorted by `(t_in, index)`.
///
/// A chord that starts before the ray's origin is clipped to 0; one that starts inside
/// an opaque particle is an opaque hit at 0 with `inside` set.
pub fn clip_and_cut(
    chords: &mut Vec<Chord>,
    spheres: &[Sphere],
    d_max: f64,
    opaque: &mut Vec<Chord>,
) -> Option<OpaqueHit> {
    clip_and_cut_between(chords, spheres, 0.0, d_max, opaque)
}

/// [`clip_and_cut_between`] for chords of which none is opaque (a secondary ray's whose
/// candidate list holds no opaque sphere): the same chords in the same order, without
/// looking up each chord's sphere.
pub fn clip_between(chords: &mut Vec<Chord>, d_min: f64, d_max: f64) {
    if chords.len() > INSERTION_SORT_MAX {
        for c in chords.iter_mut() {
            clip_chord(c, d_min, d_max);
        }
        chords.retain(|c| c.t_in < c.t_out);
        sort_chords(chords);
        return;
    }
    // Clip, drop and insertion-sort in one pass (the order of `sort_chords`): the chords
    // kept so far are `chords[..k]`, sorted, and `k ≤ i`.
    let mut k = 0;
    for i in 0..chords.len() {
        let mut c = chords[i];
        clip_chord(&mut c, d_min, d_max);
        if !(c.t_in < c.t_out) {
            continue;
        }
        insert_sorted(chords, k, c);
        k += 1;
    }
    chords.truncate(k);
}

/// Clip one chord to `[d_min, d_max]`: a clipped chord's length is the difference of its
/// clipped end points (an unclipped one keeps the length from its half-length).
#[inline]
fn clip_chord(c: &mut Chord, d_min: f64, d_max: f64) {
    if c.t_in < d_min || c.t_out > d_max {
        c.t_in = c.t_in.max(d_min);
        c.t_out = c.t_out.min(d_max);
        c.len = c.t_out - c.t_in;
    }
}

/// [`clip_and_cut`] for the part `[d_min, d_max]` of a ray (`inside`: the opaque chord
/// starts before `d_min`).
pub fn clip_and_cut_between(
    chords: &mut Vec<Chord>,
    spheres: &[Sphere],
    d_min: f64,
    d_max: f64,
    opaque: &mut Vec<Chord>,
) -> Option<OpaqueHit> {
    opaque.clear();
    let mut t_o = f64::INFINITY;
    let mut inside = false;
    for c in chords.iter_mut() {
        let raw_in = c.t_in;
        clip_chord(c, d_min, d_max);
        if spheres[c.index as usize].is_opaque() && c.t_in < c.t_out && c.t_in <= t_o {
            if c.t_in < t_o {
                inside = false;
            }
            t_o = c.t_in;
            inside |= raw_in < d_min;
        }
    }
    chords.retain(|c| c.t_in < c.t_out);
    if t_o == f64::INFINITY {
        sort_chords(chords);
        return None;
    }
    for c in chords.iter() {
        if c.t_in == t_o && spheres[c.index as usize].is_opaque() {
            opaque.push(*c);
        }
    }
    opaque.sort_unstable_by_key(|c| c.index);
    chords.retain(|c| c.t_in < t_o && !spheres[c.index as usize].is_opaque());
    for c in chords.iter_mut() {
        if c.t_out > t_o {
            c.t_out = t_o;
            c.len = c.t_out - c.t_in;
        }
    }
    sort_chords(chords);
    Some(OpaqueHit { t: t_o, inside })
}

/// The mean colour of the opaque particles entered at one `t`.
pub fn mean_color(opaque: &[Chord], spheres: &[Sphere]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for o in opaque {
        let s = &spheres[o.index as usize];
        for k in 0..3 {
            c[k] += s.color[k];
        }
    }
    let n = opaque.len() as f64;
    [c[0] / n, c[1] / n, c[2] / n]
}

/// The simple model over pieces (MODEL.md §2) with radiance `background` entering at
/// the far end: `L = B·T(0, D) + Σ_k T(0, t_k) · C_k · Θ_k`, `Θ_k = 1 − e^{−σ_k Δ_k}`.
/// Returns the running sums: `L`, `T(0, D)` and the error terms of docs/MODEL.md §8.
///
/// The transmittance is carried as the product `T(0, t_k+1) = T(0, t_k) · (1 − Θ_k)`,
/// one [`opacity`] per piece; its rounding is absolute (below 1e-16 per piece), which is what
/// the error of a radiance bounded by `L_scale` needs.
pub fn simple_radiance(pieces: &[Piece], background: [f64; 3]) -> Radiance {
    let mut acc = Radiance::default();
    for p in pieces {
        acc.add_piece(p);
    }
    acc.finish(background)
}

/// The running sums of [`simple_radiance`], shared with the secondary rays' sweep
/// ([`super::shadow::SecondarySweep`]) so that pieces of one particle give the same bits, and the error terms that go with them
/// (docs/MODEL.md §9.2, §9.3).
#[derive(Clone, Copy, Debug)]
pub struct Radiance {
    /// `L`, then (after [`Radiance::finish`]) with the background.
    pub l: [f64; 3],
    /// The transmittance so far.
    pub t: f64,
    /// Pieces added: the arithmetic's rounding is `(7n + 8)·u·L_scale` (§9.3).
    pub n: u32,
    /// Weight on the range of the inputs (`max_c (hi_c − lo_c)`): optical depth that
    /// may be wrong, from chord errors and the sums of overlaps (§9.2).
    pub g: f64,
    /// Weight on `L_scale`: the colour sums' relative errors (§9.2).
    pub c: f64,
}

impl Default for Radiance {
    fn default() -> Self {
        Radiance {
            l: [0.0; 3],
            t: 1.0,
            n: 0,
            g: 0.0,
            c: 0.0,
        }
    }
}

impl Radiance {
    /// A piece of optical depth `od` and colour `color`.
    #[inline]
    pub fn add(&mut self, od: f64, color: [f64; 3]) {
        self.add_theta(opacity(od), color);
    }

    /// A piece of the sweep, with its sums' error: `σ_k` off by `rel_err` moves the
    /// optical depth by `rel_err·σ_k·Δ_k`, the colour by `2·rel_err·L_scale`.
    ///
    /// One [`opacity`] per piece: the colour term's `Θ_k` is the one [`Radiance::add`] uses.
    #[inline]
    pub fn add_piece(&mut self, p: &Piece) {
        let od = p.sigma * p.len;
        let theta = opacity(od);
        if p.rel_err > 0.0 {
            self.g += self.t * (p.rel_err * od).min(1.0);
            self.c += self.t * theta * 2.0 * p.rel_err;
        }
        self.add_theta(theta, p.color);
    }

    /// [`Radiance::add`] with `Θ = opacity(od)` already computed.
    #[inline(always)]
    pub(crate) fn add_theta(&mut self, theta: f64, color: [f64; 3]) {
        let w = self.t * theta;
        for c in 0..3 {
            self.l[c] += w * color[c];
        }
        self.t *= 1.0 - theta;
        self.n += 1;
    }

    #[inline]
    pub fn finish(mut self, background: [f64; 3]) -> Radiance {
        for c in 0..3 {
            self.l[c] += self.t * background[c];
        }
        self
    }

    /// The bound on `|L − L_exact|` (largest channel) from these sums: the optical-depth
    /// and colour terms plus the arithmetic's rounding (docs/MODEL.md §9.2, §9.3).
    #[inline]
    pub fn error(&self, range: f64, l_scale: f64) -> f64 {
        range * self.g.min(1.0) + l_scale * (self.c + (7.0 * self.n as f64 + 8.0) * U)
    }
}

#[cfg(test)]
pub(crate) mod tests;
