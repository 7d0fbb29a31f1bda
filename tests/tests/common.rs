//! Scene builders and an independent brute-force implementation of MODEL.md, written
//! from the text without the library's code, to check the renderer against.

use kugel_shared::bvh::BvhPreset;
use kugel_shared::render::{render_pixel, PreparedScene, Rules, Sample, Scratch};
use kugel_shared::scene::{CameraSpec, ImageSpec, Light, Particle, Projection, RenderSpec, Scene};
use kugel_shared::settings::{Accuracy, QuadratureMethod, RenderSettings};

/// A fixed linear congruential generator (Knuth's MMIX constants) for test scenes:
/// uniform numbers in [0, 1) from the top 53 bits of the state, the same sequence for a
/// seed on every machine.
pub fn lcg(seed: u64) -> impl FnMut() -> f64 {
    let mut state = seed;
    move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    }
}

pub fn particle(center: [f64; 3], radius: f64, color: [f64; 3], opacity: f64) -> Particle {
    Particle {
        center,
        radius,
        color,
        opacity,
    }
}

pub fn directional(direction: [f64; 3], intensity: [f64; 3]) -> Light {
    let n = (direction[0] * direction[0] + direction[1] * direction[1] + direction[2] * direction[2]).sqrt();
    Light::Directional {
        direction: [direction[0] / n, direction[1] / n, direction[2] / n],
        intensity,
    }
}

pub fn point(position: [f64; 3], intensity: [f64; 3]) -> Light {
    Light::Point { position, intensity }
}

/// A perspective camera at `eye` looking at the origin.
pub fn perspective(eye: [f64; 3], fov: f64) -> CameraSpec {
    CameraSpec {
        projection: Projection::Perspective,
        eye,
        look_at: [0.0, 0.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov_y_deg: fov,
        view_height: None,
    }
}

/// An orthographic camera on the +z axis looking down −z, `height` world units tall.
pub fn orthographic(z: f64, height: f64) -> CameraSpec {
    CameraSpec {
        projection: Projection::Orthographic,
        eye: [0.0, 0.0, z],
        look_at: [0.0, 0.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov_y_deg: 30.0,
        view_height: Some(height),
    }
}

pub fn scene(
    w: u32,
    h: u32,
    camera: CameraSpec,
    background: [f64; 3],
    lights: Vec<Light>,
    particles: Vec<Particle>,
) -> Scene {
    Scene {
        image: ImageSpec {
            width: w,
            height: h,
            samples_per_axis: 1,
            background,
        },
        camera,
        lights,
        particles,
        render: RenderSpec::default(),
    }
}

pub fn prepare(scene: Scene) -> PreparedScene {
    PreparedScene::new(scene, BvhPreset::Fast)
}

pub fn reference() -> RenderSettings {
    RenderSettings::default().with_accuracy(Accuracy::Reference)
}

pub fn with_method(method: QuadratureMethod, nodes: u32) -> RenderSettings {
    RenderSettings {
        quadrature: method,
        quadrature_nodes: nodes,
        ..RenderSettings::default()
    }
}

pub fn pixel(p: &PreparedScene, s: &RenderSettings, i: u32, j: u32) -> Sample {
    render_pixel(p, s, &Rules::new(s), i, j, &mut Scratch::default())
}

/// Ray `o + t d` and the sphere's open ball: the chord `(t_in, t_out)`, computed the
/// textbook way (fine for the well-conditioned test geometry).
fn chord(o: [f64; 3], d: [f64; 3], p: &Particle) -> Option<(f64, f64)> {
    let f = [o[0] - p.center[0], o[1] - p.center[1], o[2] - p.center[2]];
    let b = f[0] * d[0] + f[1] * d[1] + f[2] * d[2];
    let c = f[0] * f[0] + f[1] * f[1] + f[2] * f[2] - p.radius * p.radius;
    let disc = b * b - c;
    if disc <= 0.0 {
        return None;
    }
    let s = disc.sqrt();
    Some((-b - s, -b + s))
}

fn sigma(p: &Particle) -> f64 {
    -(-p.opacity).ln_1p() / (2.0 * p.radius)
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn at(o: [f64; 3], d: [f64; 3], t: f64) -> [f64; 3] {
    [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]
}

/// The simple model (MODEL.md §2) along `o + t d`, `t ∈ [0, len]`, with background `bg`,
/// by stepping through the sorted chord end points. An opaque particle on the way ends
/// the ray with its colour as the background (MODEL.md §5; several entered at one `t`:
/// their mean). `skip`: a particle left out.
fn brute_simple_skip(ps: &[Particle], o: [f64; 3], d: [f64; 3], len: f64, bg: [f64; 3], skip: usize) -> [f64; 3] {
    // Where the first opaque particle starts, and its colour (the mean of ties).
    let mut end = len;
    let mut back = bg;
    let mut ties = 0.0;
    for (i, p) in ps.iter().enumerate() {
        if p.opacity < 1.0 || i == skip {
            continue;
        }
        if let Some((a, b)) = chord(o, d, p) {
            let a = a.max(0.0);
            if a < b && a <= end {
                if a < end || ties == 0.0 {
                    end = a;
                    back = [0.0; 3];
                    ties = 0.0;
                }
                ties += 1.0;
                for c in 0..3 {
                    back[c] += p.color[c];
                }
            }
        }
    }
    if ties > 0.0 {
        back = back.map(|v| v / ties);
    }
    let mut cuts = vec![0.0, end];
    let mut chords = Vec::new();
    for (i, p) in ps.iter().enumerate() {
        if p.opacity >= 1.0 || i == skip {
            continue;
        }
        if let Some((a, b)) = chord(o, d, p) {
            let (a, b) = (a.max(0.0), b.min(end));
            if a < b {
                cuts.push(a);
                cuts.push(b);
                chords.push((a, b, p));
            }
        }
    }
    cuts.sort_by(f64::total_cmp);
    let mut tau: f64 = 0.0;
    let mut l = [0.0; 3];
    for w in cuts.windows(2) {
        let (t0, t1) = (w[0], w[1]);
        if t1 <= t0 {
            continue;
        }
        let mid = 0.5 * (t0 + t1);
        let (mut s, mut e) = (0.0, [0.0; 3]);
        for (a, b, p) in &chords {
            if *a < mid && mid < *b {
                s += sigma(p);
                for c in 0..3 {
                    e[c] += sigma(p) * p.color[c];
                }
            }
        }
        if s > 0.0 {
            let th = 1.0 - (-s * (t1 - t0)).exp();
            for c in 0..3 {
                l[c] += (-tau).exp() * e[c] / s * th;
            }
            tau += s * (t1 - t0);
        }
    }
    for c in 0..3 {
        l[c] += (-tau).exp() * back[c];
    }
    l
}

/// `L_j(x)` of MODEL.md §3 for one light (the light's intensity where `x` is a point
/// light's position), leaving particle `skip` out.
fn brute_light(ps: &[Particle], l: &Light, x: [f64; 3], skip: usize) -> [f64; 3] {
    match l {
        Light::Directional { direction, intensity } => brute_simple_skip(
            ps,
            x,
            [-direction[0], -direction[1], -direction[2]],
            1e30,
            *intensity,
            skip,
        ),
        Light::Point { position, intensity } => {
            let v = sub(*position, x);
            let n = dot(v, v).sqrt();
            if n == 0.0 {
                *intensity
            } else {
                brute_simple_skip(ps, x, [v[0] / n, v[1] / n, v[2] / n], n, *intensity, skip)
            }
        }
    }
}

/// `S(x)` of MODEL.md §3.
pub fn brute_source(ps: &[Particle], lights: &[Light], x: [f64; 3]) -> [f64; 3] {
    let mut s = [0.0; 3];
    for l in lights {
        let v = brute_light(ps, l, x, usize::MAX);
        for c in 0..3 {
            s[c] += v[c] / lights.len() as f64;
        }
    }
    s
}

/// `S_opaque(x_e)` of MODEL.md §5 for opaque particle `host` entered at `x_e` by a ray
/// along `d`, written from the formula.
fn brute_source_opaque(ps: &[Particle], lights: &[Light], host: usize, x_e: [f64; 3], d: [f64; 3]) -> [f64; 3] {
    let p = &ps[host];
    let nv = sub(x_e, p.center);
    let nl = dot(nv, nv).sqrt();
    let n = nv.map(|v| v / nl);
    let mu_v = -dot(d, n);
    let mut s = [0.0; 3];
    for l in lights {
        let to = match l {
            Light::Directional { direction, .. } => direction.map(|v| -v),
            Light::Point { position, .. } => {
                let v = sub(*position, x_e);
                let len = dot(v, v).sqrt();
                v.map(|c| c / len)
            }
        };
        let mu_j = dot(to, n);
        let term = if mu_j > 0.0 {
            let lj = brute_light(ps, l, x_e, host);
            [0, 1, 2].map(|c| mu_j / (mu_j + mu_v) * lj[c] + mu_v / (mu_j + mu_v) * p.color[c])
        } else {
            p.color
        };
        for c in 0..3 {
            s[c] += term[c] / lights.len() as f64;
        }
    }
    s
}

/// The brute force's answer and its checked accuracy.
#[derive(Clone, Copy, Debug)]
pub struct Brute {
    pub rgb: [f64; 3],
    /// `|R(2n) − R(n)|` (largest channel) of the Richardson-extrapolated midpoint sums
    /// (see [`brute_pixel_checked`]): the composite midpoint rule with smoothed ends
    /// converges like `n^-2` on every sub-interval between break points (measured: the
    /// difference falls by 4.0 per doubling), so `R` converges like `n^-4` and its
    /// error is far below this difference.
    pub accuracy: f64,
}

/// Every `t` at which a secondary ray from `o + t d` to `light` may be tangent to a
/// particle (a superset of the break points of MODEL.md §6: both roots of each
/// quadratic, whether or not the tangent point lies between `x` and the light), and the
/// closest approach to a point light. Textbook formulas, written for the test.
fn brute_breaks(ps: &[Particle], light: &Light, o: [f64; 3], d: [f64; 3], out: &mut Vec<f64>) {
    let roots = |a: f64, b: f64, c: f64, out: &mut Vec<f64>| {
        if a.abs() < 1e-300 {
            return;
        }
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            out.push((-b - disc.sqrt()) / (2.0 * a));
            out.push((-b + disc.sqrt()) / (2.0 * a));
        }
    };
    for p in ps {
        match light {
            Light::Directional { direction, .. } => {
                // |q⊥(t)|² = r², q(t) = x(t) − M, ⊥ to the light's direction.
                let l = *direction;
                let q0 = sub(o, p.center);
                let perp = |v: [f64; 3]| {
                    let k = dot(v, l);
                    [v[0] - k * l[0], v[1] - k * l[1], v[2] - k * l[2]]
                };
                let (a0, a1) = (perp(q0), perp(d));
                roots(dot(a1, a1), 2.0 * dot(a0, a1), dot(a0, a0) - p.radius * p.radius, out);
            }
            Light::Point { position, .. } => {
                // (|p|² − r²)|y|² − (p·y)² = 0, y(t) = x(t) − P, p = M − P.
                let pv = sub(p.center, *position);
                let k = dot(pv, pv) - p.radius * p.radius;
                let y0 = sub(o, *position);
                let (py0, py1) = (dot(pv, y0), dot(pv, d));
                roots(
                    k * dot(d, d) - py1 * py1,
                    2.0 * (k * dot(y0, d) - py0 * py1),
                    k * dot(y0, y0) - py0 * py0,
                    out,
                );
            }
        }
    }
    if let Light::Point { position, .. } = light {
        out.push(dot(sub(*position, o), d));
    }
}

/// The pixel radiance of MODEL.md §3–5 along one primary ray: each piece of constant
/// medium split at every break point of every light, the composite midpoint rule with
/// `n` steps in `u` per sub-interval (sub-intervals no thicker than optical depth 1/2),
/// `w = 3u² − 2u³` smoothing both ends, in each sub-interval's `w = 1 − exp(−σ(t − t_a))`; opaque particles end the ray with `S_opaque` (MODEL.md
/// §5). `ext[i]`: particle `i` uses the extended source (front-k, MODEL.md §4); `None`:
/// all do. Run at `n`, `2n` and `4n`, which gives its accuracy.
pub fn brute_pixel_checked(
    ps: &[Particle],
    lights: &[Light],
    o: [f64; 3],
    d: [f64; 3],
    bg: [f64; 3],
    n: usize,
    ext: Option<&[bool]>,
) -> Brute {
    // The midpoint rule's error expands in even powers of 1/n (Euler–Maclaurin), so one
    // Richardson step removes the n^-2 term: R(n) = (4·B(2n) − B(n))/3. R(2n) is the
    // answer, |R(2n) − R(n)| (far above R(2n)'s own error) its accuracy.
    let b1 = brute_pixel_ext(ps, lights, o, d, bg, n, ext);
    let b2 = brute_pixel_ext(ps, lights, o, d, bg, 2 * n, ext);
    let b4 = brute_pixel_ext(ps, lights, o, d, bg, 4 * n, ext);
    let r1 = [0, 1, 2].map(|c| (4.0 * b2[c] - b1[c]) / 3.0);
    let r2 = [0, 1, 2].map(|c| (4.0 * b4[c] - b2[c]) / 3.0);
    Brute {
        rgb: r2,
        accuracy: max_abs_diff(r1, r2),
    }
}

fn brute_pixel_ext(
    ps: &[Particle],
    lights: &[Light],
    o: [f64; 3],
    d: [f64; 3],
    bg: [f64; 3],
    n: usize,
    ext: Option<&[bool]>,
) -> [f64; 3] {
    let is_ext = |i: usize| ext.is_none_or(|e| e[i]) && !lights.is_empty();
    // The first opaque entry.
    let mut t_e = f64::INFINITY;
    let mut hosts: Vec<usize> = Vec::new();
    for (i, p) in ps.iter().enumerate() {
        if p.opacity < 1.0 {
            continue;
        }
        if let Some((a, b)) = chord(o, d, p) {
            let a = a.max(0.0);
            if a < b && a <= t_e {
                if a < t_e {
                    hosts.clear();
                }
                t_e = a;
                hosts.push(i);
            }
        }
    }
    let mut cuts = vec![0.0];
    if t_e.is_finite() {
        cuts.push(t_e);
    }
    let mut chords = Vec::new();
    for (i, p) in ps.iter().enumerate() {
        if p.opacity >= 1.0 {
            continue;
        }
        if let Some((a, b)) = chord(o, d, p) {
            let (a, b) = (a.max(0.0), b.min(t_e));
            if a < b {
                cuts.push(a);
                cuts.push(b);
                chords.push((a, b, i));
            }
        }
    }
    cuts.sort_by(f64::total_cmp);
    let mut breaks = Vec::new();
    for l in lights {
        brute_breaks(ps, l, o, d, &mut breaks);
    }
    breaks.sort_by(f64::total_cmp);
    let mut tau: f64 = 0.0;
    let mut out = [0.0; 3];
    for w in cuts.windows(2) {
        let (t0, t1) = (w[0], w[1]);
        if t1 <= t0 {
            continue;
        }
        let mid = 0.5 * (t0 + t1);
        let inside: Vec<usize> = chords
            .iter()
            .filter(|(a, b, _)| *a < mid && mid < *b)
            .map(|c| c.2)
            .collect();
        let s: f64 = inside.iter().map(|&i| sigma(&ps[i])).sum();
        if s == 0.0 {
            continue;
        }
        let s_ext: f64 = inside.iter().filter(|&&i| is_ext(i)).map(|&i| sigma(&ps[i])).sum();
        let mut simple = [0.0; 3];
        for &i in inside.iter().filter(|&&i| !is_ext(i)) {
            for c in 0..3 {
                simple[c] += sigma(&ps[i]) * ps[i].color[c] / s;
            }
        }
        let theta = 1.0 - (-s * (t1 - t0)).exp();
        let mut acc = [0.0; 3];
        if s_ext > 0.0 {
            // Sub-intervals between the break points inside the piece, none thicker than
            // an optical depth of 1/2: on each, in its own w = 1 − exp(−σ(t − t_a)), the
            // integrand is smooth and dt/dw stays within a factor 1.65.
            let mut edges = vec![t0];
            let steps = (s * (t1 - t0) / 0.5).ceil() as usize;
            for k in 1..steps {
                edges.push(t0 + (t1 - t0) * k as f64 / steps as f64);
            }
            edges.extend(breaks.iter().copied().filter(|&t| t > t0 && t < t1));
            edges.push(t1);
            edges.sort_by(f64::total_cmp);
            for e in edges.windows(2) {
                let (ta, tb) = (e[0], e[1]);
                if tb <= ta {
                    continue;
                }
                let ta_trans = (-s * (ta - t0)).exp();
                let th = 1.0 - (-s * (tb - ta)).exp();
                for k in 0..n {
                    let u = (k as f64 + 0.5) / n as f64;
                    let (sm, dsm) = (u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u));
                    let wv = th * sm;
                    let t = ta - (-wv).ln_1p() / s;
                    let src = brute_source(ps, lights, at(o, d, t));
                    for c in 0..3 {
                        acc[c] += ta_trans * src[c] * th * dsm / n as f64;
                    }
                }
            }
        }
        for c in 0..3 {
            out[c] += (-tau).exp() * (acc[c] * s_ext / s + simple[c] * theta);
        }
        tau += s * (t1 - t0);
    }
    let back = if t_e.is_finite() {
        let x_e = at(o, d, t_e);
        let mut m = [0.0; 3];
        for &h in &hosts {
            let v = if is_ext(h) {
                brute_source_opaque(ps, lights, h, x_e, d)
            } else {
                ps[h].color
            };
            for c in 0..3 {
                m[c] += v[c] / hosts.len() as f64;
            }
        }
        m
    } else {
        bg
    };
    for c in 0..3 {
        out[c] += (-tau).exp() * back[c];
    }
    out
}

pub fn max_abs_diff(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|c| (a[c] - b[c]).abs()).fold(0.0, f64::max)
}

/// A general scene (overlaps, a point light and a directional light, shadows cast by
/// one particle on another), checked against the brute force by `model.rs` and `bounds.rs`.
pub fn general_scene() -> kugel_shared::Scene {
    scene(
        8,
        6,
        perspective([0.3, 0.4, 6.0], 40.0),
        [0.05, 0.05, 0.1],
        vec![
            directional([-0.5, -1.0, -0.2], [1.0, 0.9, 0.7]),
            point([2.0, 2.5, 1.5], [0.6, 0.8, 1.0]),
        ],
        vec![
            particle([-0.5, 0.0, 0.0], 1.0, [0.9, 0.2, 0.1], 0.7),
            particle([0.6, 0.2, -0.3], 0.9, [0.1, 0.5, 0.9], 0.5),
            particle([0.1, 1.4, 0.2], 0.5, [0.9, 0.9, 0.2], 0.95),
            particle([0.2, -0.6, 1.1], 0.35, [0.3, 0.9, 0.3], 0.3),
        ],
    )
}
