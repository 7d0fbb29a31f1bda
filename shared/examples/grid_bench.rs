//! Light-grid benchmark: builds the grid of every point light of a scene (again, after
//! the preparation built it once) and replays candidate queries against it.
//!
//! ```text
//! cargo run --release -p kugel-shared --example grid_bench -- SCENE.toml [REPEATS] [QUERIES]
//! ```
//!
//! Per point light it prints the grid's entries (entries per sphere), its memory, the
//! fastest and the median of `REPEATS` builds (default 3), and for `QUERIES` (default
//! 200,000) segments the mean list length, the share that overflowed and the query time.
//! The segments are deterministic: each starts at a sphere's centre (every sphere in turn,
//! strided over the scene) and runs a quarter of its radius in a fixed pseudo-random
//! direction, like the pieces of a primary ray. `lists` is a BLAKE3 hash of every list and
//! overflow: equal hashes from two builds of the renderer mean equal lists.

use std::path::Path;
use std::time::Instant;

use glam::DVec3;
use kugel_shared::bvh::BvhPreset;
use kugel_shared::lightgrid::LightGrid;
use kugel_shared::model::LightKind;
use kugel_shared::render::PreparedScene;
use kugel_shared::Scene;

/// The candidate limit of the renderer's grid queries (`model::GRID_CANDIDATE_LIMIT`).
const LIMIT: usize = 192;

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(path) = args.first() else {
        return Err("usage: grid_bench SCENE.toml [REPEATS] [QUERIES]".into());
    };
    let repeats: usize = args
        .get(1)
        .map_or(Ok(3), |s| s.parse())
        .map_err(|e| format!("REPEATS: {e}"))?;
    let queries: usize = args
        .get(2)
        .map_or(Ok(200_000), |s| s.parse())
        .map_err(|e| format!("QUERIES: {e}"))?;
    let scene = Scene::load(Path::new(path)).map_err(|e| e.to_string())?;
    let t = Instant::now();
    let prepared = PreparedScene::new(scene, BvhPreset::Fast);
    println!(
        "{path}: {} spheres, prepared in {:.2} s",
        prepared.spheres.len(),
        t.elapsed().as_secs_f64()
    );
    let Some(bounds) = prepared.bvh.bounds() else {
        return Err("the scene has no spheres".into());
    };
    let spheres = &prepared.spheres;
    for (j, light) in prepared.lights.iter().enumerate() {
        if !matches!(light.kind, LightKind::Point { .. }) {
            continue;
        }
        let mut times = Vec::new();
        let mut grid = None;
        for _ in 0..repeats.max(1) {
            drop(grid.take());
            let t = Instant::now();
            grid = Some(LightGrid::build(spheres, bounds, &light.kind));
            times.push(t.elapsed().as_secs_f64());
        }
        let grid = grid.expect("built at least once");
        times.sort_by(f64::total_cmp);
        let entries = grid.entry_count();
        println!(
            "light {j}: {entries} entries ({:.3} per sphere), {:.1} MiB, build {:.3} s fastest, {:.3} s median of {}",
            entries as f64 / spheres.len() as f64,
            grid.memory_bytes() as f64 / (1 << 20) as f64,
            times[0],
            times[times.len() / 2],
            times.len()
        );
        // The queries.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let stride = (spheres.len() / queries.max(1)).max(1);
        let mut hasher = blake3::Hasher::new();
        let (mut listed, mut total, mut n) = (0usize, 0usize, 0usize);
        let mut out = Vec::new();
        let t = Instant::now();
        for s in spheres.iter().step_by(stride).take(queries) {
            let d = DVec3::new(next(), next(), next()).normalize_or(DVec3::X);
            let (a, b) = (s.center, s.center + d * (0.25 * s.radius));
            n += 1;
            match grid.segment_candidates(a, b, LIMIT, &mut out) {
                Ok(()) => {
                    listed += 1;
                    total += out.len();
                    hasher.update(&(out.len() as u64).to_le_bytes());
                    for &i in &out {
                        hasher.update(&i.to_le_bytes());
                    }
                }
                Err(_) => {
                    hasher.update(&u64::MAX.to_le_bytes());
                }
            }
        }
        let secs = t.elapsed().as_secs_f64();
        println!(
            "light {j}: {n} queries in {secs:.3} s ({:.0} ns each), {:.4} overflowed, mean list {:.2}, lists {}",
            secs * 1e9 / n.max(1) as f64,
            1.0 - listed as f64 / n.max(1) as f64,
            total as f64 / listed.max(1) as f64,
            &hasher.finalize().to_hex()[..16]
        );
    }
    Ok(())
}
