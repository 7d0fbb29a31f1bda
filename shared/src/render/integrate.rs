//! The extended model's primary integral (MODEL.md §3, §4, §6): per piece, the simple
//! share in closed form and the extended share by quadrature in the transmittance
//! variable `w`, between the break points of each light's `L_j`, with the error bound.

use super::{PreparedScene, Rules, Sample, Scratch};
use crate::camera::Ray;
use crate::geometry::U;
use crate::model::{tangencies, LightCandidates, LightKind, LitScratch, Piece, SourceScene, SourceScratch};
use crate::quadrature::{apply_rule, weighted, Item, Ladder, LazyIntegrand, Substitution};
use crate::settings::QuadratureMethod;

/// The extended model over the pieces in `sc.pieces`, with the opaque particles of
/// `sc.opaque` (entered at `t_opaque`) at the end.
pub(super) fn integrate_extended(
    scene: &PreparedScene,
    rules: &Rules,
    ray: &Ray,
    lam0: f64,
    t_opaque: Option<f64>,
    sc: &mut Scratch,
) -> Sample {
    // The error budget E = tol · L_scale (MODEL.md §6), shared out below: a tenth for the
    // transmittance cut-off, a hundredth for secondary rays that stop early, the rest
    // for the quadrature.
    let budget = rules.tolerance * scene.l_scale;
    let range = scene.range;
    let walk_err = 0.01 * budget;
    let src = SourceScene {
        walk_stop: if range > 0.0 { walk_err / range } else { 1.0 },
        ..scene.source_scene()
    };
    let at = |t: f64| ray.origin + t * ray.dir;
    // How far the point x(t) may lie from the real one (docs/MODEL.md §9.1).
    let lam_at = |t: f64, x: glam::DVec3| lam0 + 8.0 * U * (t.abs() + x.abs().max_element());
    let mut out = Sample::default();
    // Once the transmittance left is so small that replacing the source by anything
    // within the bounds changes the result by at most a tenth of E, the rest uses the
    // simple source and that bound is added to the estimate.
    let cutoff = 0.1 * budget;
    let pieces = std::mem::take(&mut sc.pieces);
    let n = pieces.len();
    // Optical depth τ_k at each piece's start, and at the end (taus[n]).
    sc.taus.clear();
    let mut tau = 0.0;
    for p in &pieces {
        sc.taus.push(tau);
        tau += p.sigma * p.len;
    }
    sc.taus.push(tau);
    let taus = std::mem::take(&mut sc.taus);
    let cut = (0..n)
        .find(|&k| pieces[k].sigma_ext > 0.0 && libm::exp(-taus[k]) * range <= cutoff)
        .unwrap_or(n);
    if cut < n {
        out.error += libm::exp(-taus[cut]) * range;
    }
    // auto/adaptive: one weight-driven budget for the whole ray (quadrature::weighted);
    // the items (piece, light) are collected here and integrated after the loop.
    let weighted_rule = matches!(rules.method, QuadratureMethod::Auto | QuadratureMethod::Adaptive);
    let mut lit = std::mem::take(&mut sc.source.lit);
    lit.items.clear();
    lit.keys.clear();
    let m = scene.lights.len();
    for k in 0..n {
        let p = &pieces[k];
        let (trans, theta) = (libm::exp(-taus[k]), -libm::expm1(-p.sigma * p.len));
        // The overlap sums' rounding (docs/MODEL.md §9.2): the optical depth and the
        // colours may be off by rel_err of themselves.
        if p.rel_err > 0.0 {
            out.error +=
                trans * ((p.rel_err * p.sigma * p.len).min(1.0) * range + theta * 2.0 * p.rel_err * scene.l_scale);
        }
        if k >= cut || p.sigma_ext == 0.0 {
            // The simple source (all of it, past the cut-off).
            for c in 0..3 {
                out.rgb[c] += trans * p.color[c] * theta;
            }
            continue;
        }
        // The simple-source share of the piece in closed form, the extended share
        // `(σ_ext/σ) · T(0, t_k) ∫_0^{Θ_k} S dw` by quadrature (MODEL.md §4, §6). Each
        // piece is integrated on its own: S jumps at a gap and kinks where a chord
        // starts or ends, and a piece's candidates are the fewest (so the list is
        // complete and every tangency is a break point).
        for c in 0..3 {
            out.rgb[c] += trans * p.emit_simple[c] / p.sigma * theta;
        }
        let frac = p.sigma_ext / p.sigma;
        if weighted_rule {
            // `∫ S dw = (1/m) Σ_j ∫ L_j dw` over `[w(t_k), w(t_k+1)]`: one item per light.
            let (wa, wb) = (-libm::expm1(-taus[k]), -libm::expm1(-taus[k + 1]));
            for j in 0..m {
                lit.items.push(Item {
                    scale: frac / m as f64,
                    wa,
                    wb,
                });
                lit.keys.push((k as u32, j as u32));
            }
            continue;
        }
        piece_candidates(scene, &src, ray, p.t0, p.t1, sc);
        let pm = PieceMap {
            piece: p,
            tau0: taus[k],
            tau1: taus[k + 1],
            lam0,
        };
        // Secondary rays through the tree stop early, each changing S by at most
        // walk_err (SourceScene::light_radiance), over this piece's weight T(0, t_k)·Θ_k.
        if sc.cands.iter().any(|c| c.list().is_none()) {
            out.error += p.sigma_ext / p.sigma * trans * theta * walk_err;
        }
        let (j, err) = if rules.method == QuadratureMethod::Riemann {
            let (j, e) = riemann_piece(&src, rules, ray, &pm, theta, scene, &sc.cands, &mut sc.source, &mut out);
            (j.map(|v| trans * v), trans * e)
        } else {
            integrate_piece(
                &src,
                rules,
                ray,
                &pm,
                range,
                &sc.breaks,
                &sc.cands,
                &mut sc.source,
                &mut out,
            )
        };
        for c in 0..3 {
            out.rgb[c] += frac * j[c];
        }
        out.error += frac * err;
    }
    if !lit.items.is_empty() {
        let items = std::mem::take(&mut lit.items);
        let mut weighted_scratch = std::mem::take(&mut lit.weighted);
        let mut f = LitIntegrand {
            scene,
            src: &src,
            ray,
            pieces: &pieces,
            taus: &taus,
            lam0,
            walk_err,
            lit: &mut lit,
            items: &items,
            source: &mut sc.source,
            evaluations: 0,
            walk: 0.0,
        };
        f.lit.slots.clear();
        f.lit.slots.resize(items.len(), u32::MAX);
        f.lit.used = 0;
        // 88 % of the budget E for the quadrature (MODEL.md §6; 1 % is the primary ray's early stop, §9.7).
        let r = weighted(
            Ladder::shared(),
            rules.top_rung,
            &items,
            0.88 * budget,
            scene.lo,
            scene.hi,
            range,
            &mut f,
            &mut weighted_scratch,
        );
        let (evaluations, walk) = (f.evaluations, f.walk);
        for c in 0..3 {
            out.rgb[c] += r.value[c];
        }
        out.error += r.err + r.eval_err + walk;
        out.estimated |= r.estimated;
        out.intervals += r.intervals;
        out.evaluations += evaluations;
        lit.items = items;
        lit.weighted = weighted_scratch;
    }
    sc.source.lit = lit;
    let cut = cut < n;
    sc.taus = taus;
    sc.pieces = pieces;
    let trans = libm::exp(-tau);
    match t_opaque {
        Some(t) => {
            // T(0, t_e) · S_opaque(x_e), the mean over opaque particles entered together.
            let x_e = at(t);
            let lam_e = lam_at(t, x_e);
            let mut sum = [0.0; 3];
            if !cut && sc.opaque.iter().any(|o| o.ext) {
                piece_candidates(scene, &src, ray, t, t, sc);
                if sc.cands.iter().any(|c| c.list().is_none()) {
                    out.error += trans * walk_err;
                }
            }
            let opaque = std::mem::take(&mut sc.opaque);
            let mut err = 0.0f64;
            for o in &opaque {
                let ext = o.ext;
                let v = if ext && !cut {
                    out.evaluations += scene.lights.len() as u32;
                    let (v, e) = src.source_opaque(x_e, lam_e, ray.dir, o.index, &sc.cands, &mut sc.source);
                    err = err.max(e);
                    v
                } else {
                    scene.spheres[o.index as usize].color
                };
                for c in 0..3 {
                    sum[c] += v[c];
                }
            }
            let n = opaque.len() as f64;
            sc.opaque = opaque;
            for c in 0..3 {
                out.rgb[c] += trans * sum[c] / n;
            }
            out.error += trans * err;
            out.transmittance = 0.0;
        }
        None => {
            for c in 0..3 {
                out.rgb[c] += trans * scene.background[c];
            }
            out.transmittance = trans;
        }
    }
    // The arithmetic's rounding (docs/MODEL.md §9.3): every sum here is of non-negative
    // terms weighted by at most 1 in all, each term with a few roundings of its own; the
    // 128 covers the rules' weights, whose sums are within 90u of 1.
    out.error +=
        (8.0 * n as f64 + 2.0 * out.evaluations as f64 + 64.0 * out.intervals as f64 + 128.0) * U * scene.l_scale;
    out
}

/// The candidates of every light for the secondary rays from the primary segment
/// `[t0, t1]` (into `sc.cands`), and per light the break points of `L_j` in `(t0, t1)`,
/// sorted (into `sc.breaks`): the tangencies of every candidate sphere, where the list
/// is complete, and the closest approach to a point light.
fn piece_candidates(scene: &PreparedScene, src: &SourceScene<'_>, ray: &Ray, t0: f64, t1: f64, sc: &mut Scratch) {
    let m = scene.lights.len();
    sc.cands.resize_with(m, LightCandidates::default);
    sc.breaks.resize_with(m, Vec::new);
    for j in 0..m {
        light_candidates(scene, src, ray, t0, t1, j, &mut sc.cands[j], &mut sc.breaks[j]);
    }
}

/// [`piece_candidates`] for light `j` alone.
fn light_candidates(
    scene: &PreparedScene,
    src: &SourceScene<'_>,
    ray: &Ray,
    t0: f64,
    t1: f64,
    j: usize,
    cands: &mut LightCandidates,
    breaks: &mut Vec<f64>,
) {
    let (a, b) = (ray.origin + t0 * ray.dir, ray.origin + t1 * ray.dir);
    breaks.clear();
    src.candidates(a, b, j, cands);
    if let Some(ids) = cands.list() {
        for &i in ids {
            let s = &scene.spheres[i as usize];
            tangencies(
                ray.origin,
                ray.dir,
                &scene.lights[j].kind,
                s.center,
                s.radius,
                t0,
                t1,
                breaks,
            );
        }
    }
    // Where the primary ray passes closest to a point light, the length of the
    // secondary ray has a kink (a cusp if the ray passes through the light).
    if let LightKind::Point { position } = scene.lights[j].kind {
        let t = (position - ray.origin).dot(ray.dir);
        if t > t0 && t < t1 {
            breaks.push(t);
        }
    }
    breaks.sort_unstable_by(f64::total_cmp);
    breaks.dedup();
}

/// The seed's eq. 13 on one piece, in t: `n` equal steps, the integrand
/// `σ S(x(t)) e^{−σ(t − t_k)}` at each step's start. Returns `J_k` (without the
/// transmittance in front of the piece) and a proven bound on its error: the exact
/// `J_k = ∫_0^{Θ_k} S dw` lies in `[Θ_k·lo_c, Θ_k·hi_c]` per channel (MODEL.md §5), so
/// the sum is at most its distance to the far end of that interval away. The sum itself
/// is not a convex combination and may leave the bounds (MODEL.md §5 exempts it); the
/// bound still binds (docs/MODEL.md §9.6).
fn riemann_piece(
    src: &SourceScene<'_>,
    rules: &Rules,
    ray: &Ray,
    map: &PieceMap<'_>,
    theta: f64,
    scene: &PreparedScene,
    cands: &[LightCandidates],
    scratch: &mut SourceScratch,
    stats: &mut Sample,
) -> ([f64; 3], f64) {
    let p = map.piece;
    let n = rules.riemann_n;
    let dt = p.len / n as f64;
    let mut total = [0.0; 3];
    for i in 0..n {
        let t = p.t0 + i as f64 * dt;
        stats.evaluations += cands.len() as u32;
        let x = ray.origin + t * ray.dir;
        let (s, _) = src.source(x, map.lam_at(t, x), cands, scratch);
        let g = p.sigma * libm::exp(-p.sigma * (t - p.t0)) * dt;
        for c in 0..3 {
            total[c] += g * s[c];
        }
    }
    stats.intervals += 1;
    let err = (0..3)
        .map(|c| {
            (total[c] - theta * scene.lo[c])
                .abs()
                .max((theta * scene.hi[c] - total[c]).abs())
        })
        .fold(0.0, f64::max);
    (total, err * (1.0 + 8.0 * U) + 4.0 * U * theta * scene.l_scale)
}

/// One piece in the global transmittance variable `w = 1 − T(0, t)`: on it
/// `dw = σ_k T(0, t) dt`, so `∫ σ_k S T dt = ∫ S dw` over `[w(t_k), w(t_k+1)]`
/// (MODEL.md §6, with the factor `T(0, t_k)` inside `w`).
struct PieceMap<'a> {
    piece: &'a Piece,
    /// Optical depth at the piece's start and end.
    tau0: f64,
    tau1: f64,
    /// The primary ray's lateral uncertainty at its origin.
    lam0: f64,
}

impl PieceMap<'_> {
    /// How far `x = x(t)` may lie from the real point (docs/MODEL.md §9.1).
    fn lam_at(&self, t: f64, x: glam::DVec3) -> f64 {
        self.lam0 + 8.0 * U * (t.abs() + x.abs().max_element())
    }

    /// `t(w)`: `τ = −log1p(−w)`, `t = t_k + (τ − τ_k)/σ_k`.
    fn t_of_w(&self, w: f64) -> f64 {
        let p = self.piece;
        let tau = -libm::log1p(-w);
        (p.t0 + (tau - self.tau0) / p.sigma).clamp(p.t0, p.t1)
    }

    /// `w(t) = −expm1(−τ(t))` for `t` within the piece.
    fn w_of_t(&self, t: f64) -> f64 {
        let p = self.piece;
        -libm::expm1(-(self.tau0 + p.sigma * (t.clamp(p.t0, p.t1) - p.t0)))
    }
}

/// `J = ∫ S(x(t(w))) dw` over a piece (MODEL.md §6), and a bound on its error (largest
/// channel), by the fixed `gauss` rule between the break points.
///
/// `S = (1/m) Σ_j L_j`, so `J = (1/m) Σ_j ∫ L_j dw`: each light is integrated on its own,
/// between its own break points, within the whole allowance (the mean of the errors is
/// within it too). A light's `L_j` has only its own tangencies, so with several lights
/// its integral needs far fewer sub-intervals than `S` would, and each evaluation is one
/// secondary ray instead of `m`.
fn integrate_piece(
    src: &SourceScene<'_>,
    rules: &Rules,
    ray: &Ray,
    map: &PieceMap<'_>,
    range: f64,
    breaks: &[Vec<f64>],
    cands: &[LightCandidates],
    scratch: &mut SourceScratch,
    stats: &mut Sample,
) -> ([f64; 3], f64) {
    let m = src.lights.len();
    let mut total = [0.0; 3];
    let mut err = 0.0;
    for j in 0..m {
        let (v, e) = integrate_light(src, rules, ray, map, range, j, &breaks[j], &cands[j], scratch, stats);
        for c in 0..3 {
            total[c] += v[c];
        }
        err += e;
    }
    let inv = 1.0 / m as f64;
    (total.map(|v| v * inv), err * inv)
}

/// `∫ L_j(x(t(w))) dw` over a piece, and a bound on its error (largest channel).
fn integrate_light(
    src: &SourceScene<'_>,
    rules: &Rules,
    ray: &Ray,
    map: &PieceMap<'_>,
    range: f64,
    j: usize,
    breaks: &[f64],
    cands: &LightCandidates,
    scratch: &mut SourceScratch,
    stats: &mut Sample,
) -> ([f64; 3], f64) {
    let w_start = -libm::expm1(-map.tau0);
    let w_end = -libm::expm1(-map.tau1);
    let evaluations = std::cell::Cell::new(0u32);
    // The largest error bound of any L_j value used: with positive weights summing to
    // the sub-interval's width, the rule's value moves by at most width times that.
    let eval_err = std::cell::Cell::new(0.0f64);
    let mut eval = |w: f64| {
        evaluations.set(evaluations.get() + 1);
        let t = map.t_of_w(w);
        let x = ray.origin + t * ray.dir;
        let (v, e) = src.light_radiance(x, map.lam_at(t, x), j, cands, None, scratch);
        eval_err.set(eval_err.get().max(e));
        v
    };
    let mut subs = Vec::new();
    sub_intervals(map, breaks, false, &mut subs);
    let mut total = [0.0; 3];
    let mut err = 0.0;
    for sub in &subs {
        let (wa, wb) = (sub.wa, sub.wb);
        stats.intervals += 1;
        let full = apply_rule(&rules.gauss.nodes, &rules.gauss.weights, 0.0, 1.0, sub, &mut eval);
        // The rule's value and the exact integral both lie within the width times the
        // bounds of S: a proven cap on the estimate (docs/MODEL.md §9.6).
        let proven = (wb - wa) * range;
        let e = match &rules.gauss_half {
            Some(h) => {
                let coarse = apply_rule(&h.nodes, &h.weights, 0.0, 1.0, sub, &mut eval);
                let est = (0..3).map(|c| (full[c] - coarse[c]).abs()).fold(0.0, f64::max);
                if est < proven {
                    stats.estimated = true;
                    est
                } else {
                    proven
                }
            }
            None => proven,
        };
        for c in 0..3 {
            total[c] += full[c];
        }
        err += e;
    }
    stats.evaluations += evaluations.get();
    (total, err + (w_end - w_start) * eval_err.get())
}

/// The sub-intervals of a piece between the break points `breaks` (sorted, in t), in w
/// (into `out`, cleared first), covering `[w(t_k), w(t_k+1)]` in order: an end at a break
/// point is smoothed (`L_j` behaves like a square root there, MODEL.md §6), the piece's
/// own ends only with `smooth_ends`. The weighted rule smooths them too where the list
/// holds no opaque sphere: `L_j` is smooth up to a piece's end from inside, so the
/// substitution costs it little there, and with both ends smoothed every sub-interval
/// vanishes at its ends and takes the Lobatto rules (`quadrature::nested`, docs/MODEL.md
/// §9.8).
fn sub_intervals(map: &PieceMap<'_>, breaks: &[f64], smooth_ends: bool, out: &mut Vec<Substitution>) {
    out.clear();
    let (t_start, t_end) = (map.piece.t0, map.piece.t1);
    let w_start = -libm::expm1(-map.tau0);
    let w_end = -libm::expm1(-map.tau1);
    let lo = breaks.partition_point(|&t| t <= t_start);
    let hi = breaks.partition_point(|&t| t < t_end);
    let (mut wa, mut left) = (w_start, smooth_ends);
    for &t in &breaks[lo..hi] {
        let w = map.w_of_t(t);
        if w > wa && w < w_end {
            out.push(Substitution {
                wa,
                wb: w,
                left,
                right: true,
            });
            (wa, left) = (w, true);
        }
    }
    if w_end > wa {
        out.push(Substitution {
            wa,
            wb: w_end,
            left,
            right: smooth_ends,
        });
    }
}

/// The lit integral's items for [`weighted`]: item `n` is `∫ L_j dw` over piece `k`
/// for `(k, j) = keys[n]`, split at its break points on first use.
struct LitIntegrand<'a, 'b> {
    scene: &'a PreparedScene,
    src: &'a SourceScene<'b>,
    ray: &'a Ray,
    pieces: &'a [Piece],
    taus: &'a [f64],
    lam0: f64,
    walk_err: f64,
    lit: &'a mut LitScratch,
    items: &'a [Item],
    source: &'a mut SourceScratch,
    evaluations: u32,
    /// The stopped secondary rays' share of the bound (docs/MODEL.md §9.6).
    walk: f64,
}

impl LitIntegrand<'_, '_> {
    fn map(&self, k: usize) -> PieceMap<'_> {
        PieceMap {
            piece: &self.pieces[k],
            tau0: self.taus[k],
            tau1: self.taus[k + 1],
            lam0: self.lam0,
        }
    }
}

impl LazyIntegrand for LitIntegrand<'_, '_> {
    fn expand(&mut self, item: usize, maps: &mut Vec<Substitution>) {
        let (k, j) = self.lit.keys[item];
        let (k, j) = (k as usize, j as usize);
        let slot = self.lit.used;
        self.lit.used += 1;
        if self.lit.pool.len() <= slot {
            self.lit.pool.resize_with(slot + 1, LightCandidates::default);
        }
        self.lit.slots[item] = slot as u32;
        let p = &self.pieces[k];
        let mut breaks = std::mem::take(&mut self.lit.breaks);
        light_candidates(
            self.scene,
            self.src,
            self.ray,
            p.t0,
            p.t1,
            j,
            &mut self.lit.pool[slot],
            &mut breaks,
        );
        // Secondary rays through the tree stop early, each changing L_j by at most
        // walk_err (SourceScene::light_radiance), over the item's weight.
        if self.lit.pool[slot].list().is_none() {
            let it = &self.items[item];
            self.walk += it.scale * (it.wb - it.wa) * self.walk_err;
        }
        // A translucent list: `L_j` is continuous on the piece, and its own ends are smoothed
        // too (the Lobatto rules, `LazyIntegrand::continuous`).
        let smooth_ends = self.continuous(item);
        let mut subs = std::mem::take(&mut self.lit.subs);
        sub_intervals(&self.map(k), &breaks, smooth_ends, &mut subs);
        maps.append(&mut subs);
        self.lit.subs = subs;
        self.lit.breaks = breaks;
    }

    /// `L_j` jumps where the secondary ray starts to meet an opaque sphere (at a tangency,
    /// a break point) and also where the entries of two opaque spheres on it cross, which
    /// is no break point. So only a list known to hold no opaque sphere makes it continuous
    /// (`LightCandidates::translucent`, which also holds for the list of a piece so short
    /// that its ends are one point, whose `opaque` is never set), and a ray without a list
    /// may meet anything.
    fn continuous(&self, item: usize) -> bool {
        self.lit.pool[self.lit.slots[item] as usize].translucent()
    }

    fn eval(&mut self, item: usize, w: f64) -> ([f64; 3], f64) {
        let mut out = [([0.0; 3], 0.0)];
        self.eval_batch(item, &[w], &mut out);
        out[0]
    }

    fn eval_batch(&mut self, item: usize, ws: &[f64], out: &mut [([f64; 3], f64)]) {
        self.evaluations += ws.len() as u32;
        let (k, j) = self.lit.keys[item];
        let slot = self.lit.slots[item] as usize;
        // In parts of BATCH_MAX, as `light_radiance_batch` takes them anyway.
        const PART: usize = crate::model::batch::BATCH_MAX;
        for (ws, out) in ws.chunks(PART).zip(out.chunks_mut(PART)) {
            let (mut xs, mut lams) = ([glam::DVec3::ZERO; PART], [0.0; PART]);
            let map = self.map(k as usize);
            for (n, &w) in ws.iter().enumerate() {
                let t = map.t_of_w(w);
                xs[n] = self.ray.origin + t * self.ray.dir;
                lams[n] = map.lam_at(t, xs[n]);
            }
            let n = ws.len();
            // One ray goes the way of `light_radiance` itself (`light_radiance_batch`).
            self.src
                .light_radiance_batch(&xs[..n], &lams[..n], j as usize, &self.lit.pool[slot], self.source, out);
        }
    }
}

#[cfg(test)]
mod tests;
