//! Scene builders and an independent brute-force implementation of MODEL.md, written
//! from the text without the library's code, to check the renderer against.

use kugel_shared::bvh::BvhPreset;
use kugel_shared::render::{render_pixel, PreparedScene, Rules, Sample, Scratch};
use kugel_shared::scene::{CameraSpec, ImageSpec, Light, Particle, Projection, RenderSpec, Scene};
use kugel_shared::settings::{Accuracy, QuadratureMethod, RenderSettings};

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

/// The simple model (MODEL.md §2) along `o + t d`, `t ∈ [0, len]`, with background `bg`,
/// by stepping through the sorted chord end points. No opaque particles.
pub fn brute_simple(ps: &[Particle], o: [f64; 3], d: [f64; 3], len: f64, bg: [f64; 3]) -> [f64; 3] {
    let mut cuts = vec![0.0, len];
    let mut chords = Vec::new();
    for p in ps {
        if let Some((a, b)) = chord(o, d, p) {
            let (a, b) = (a.max(0.0), b.min(len));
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
        l[c] += (-tau).exp() * bg[c];
    }
    l
}

/// `S(x)` of MODEL.md §3 for semi-transparent particles.
pub fn brute_source(ps: &[Particle], lights: &[Light], x: [f64; 3]) -> [f64; 3] {
    let mut s = [0.0; 3];
    for l in lights {
        let v = match l {
            Light::Directional { direction, intensity } => {
                brute_simple(ps, x, [-direction[0], -direction[1], -direction[2]], 1e30, *intensity)
            }
            Light::Point { position, intensity } => {
                let v = [position[0] - x[0], position[1] - x[1], position[2] - x[2]];
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                if n == 0.0 {
                    *intensity
                } else {
                    brute_simple(ps, x, [v[0] / n, v[1] / n, v[2] / n], n, *intensity)
                }
            }
        };
        for c in 0..3 {
            s[c] += v[c] / lights.len() as f64;
        }
    }
    s
}

/// The pixel radiance of MODEL.md §3 along one primary ray by the composite midpoint
/// rule with `n` steps per piece, in `w = 1 − exp(−σ(t − t_k))`: brute force.
pub fn brute_pixel(ps: &[Particle], lights: &[Light], o: [f64; 3], d: [f64; 3], bg: [f64; 3], n: usize) -> [f64; 3] {
    let mut cuts = vec![0.0];
    let mut chords = Vec::new();
    for p in ps {
        if let Some((a, b)) = chord(o, d, p) {
            let a = a.max(0.0);
            if a < b {
                cuts.push(a);
                cuts.push(b);
                chords.push((a, b, p));
            }
        }
    }
    cuts.sort_by(f64::total_cmp);
    let mut tau: f64 = 0.0;
    let mut out = [0.0; 3];
    for w in cuts.windows(2) {
        let (t0, t1) = (w[0], w[1]);
        if t1 <= t0 {
            continue;
        }
        let mid = 0.5 * (t0 + t1);
        let s: f64 = chords
            .iter()
            .filter(|(a, b, _)| *a < mid && mid < *b)
            .map(|(_, _, p)| sigma(p))
            .sum();
        if s == 0.0 {
            continue;
        }
        let theta = 1.0 - (-s * (t1 - t0)).exp();
        let mut acc = [0.0; 3];
        for i in 0..n {
            let wv = theta * (i as f64 + 0.5) / n as f64;
            let t = t0 - (-wv).ln_1p() / s;
            let x = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
            let src = brute_source(ps, lights, x);
            for c in 0..3 {
                acc[c] += src[c] * theta / n as f64;
            }
        }
        for c in 0..3 {
            out[c] += (-tau).exp() * acc[c];
        }
        tau += s * (t1 - t0);
    }
    for c in 0..3 {
        out[c] += (-tau).exp() * bg[c];
    }
    out
}

pub fn max_abs_diff(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|c| (a[c] - b[c]).abs()).fold(0.0, f64::max)
}
