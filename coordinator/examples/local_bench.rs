//! `kugel render --workers 1` against the in-process render: the same scene, tiles and
//! settings, timed end to end (the distributed time includes starting the worker
//! process, sending the scene and building its tree), and the two images compared bit
//! for bit.
//!
//!     cargo build --release -p kugel-worker
//!     cargo run --release -p kugel-coordinator --example local_bench -- [SCENE.toml] [--workers N] [--runs R]
//!
//! Without a scene file, a built-in 200×150 scene with 200 particles and two lights.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{anyhow, bail, Result};
use kugel_coordinator::local::{render_distributed, LocalOptions};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::render::render_image;
use kugel_shared::settings::RenderSettings;
use kugel_shared::{PreparedScene, Scene};

/// A deterministic scene that takes a few seconds on two cores.
fn builtin_scene() -> String {
    let mut text = String::from(
        "[image]\nwidth = 200\nheight = 150\nsamples_per_axis = 1\nbackground = [0.02, 0.02, 0.03]\n\
         [camera]\neye = [0.0, 1.0, 12.0]\nlook_at = [0.0, 0.0, 0.0]\nfov_y_deg = 40.0\n\
         [[light]]\nkind = \"directional\"\ndirection = [-0.4, -1.0, -0.3]\nintensity = [1.0, 0.95, 0.9]\n\
         [[light]]\nkind = \"point\"\nposition = [3.0, 2.5, 3.0]\nintensity = [0.9, 0.7, 1.0]\n",
    );
    let mut x: u64 = 0x2545_F491_4F6C_DD1D;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..200 {
        let c = [next() * 8.0 - 4.0, next() * 6.0 - 3.0, next() * 4.0 - 2.0];
        text.push_str(&format!(
            "[[particle]]\ncenter = [{}, {}, {}]\nradius = {}\ncolor = [{}, {}, {}]\nopacity = {}\n",
            c[0],
            c[1],
            c[2],
            0.2 + 0.4 * next(),
            next(),
            next(),
            next(),
            0.2 + 0.7 * next()
        ));
    }
    text
}

fn main() -> Result<()> {
    let mut scene_path: Option<PathBuf> = None;
    let mut workers = 1;
    let mut runs = 3;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--workers" => workers = it.next().ok_or_else(|| anyhow!("--workers N"))?.parse()?,
            "--runs" => runs = it.next().ok_or_else(|| anyhow!("--runs R"))?.parse()?,
            s if !s.starts_with("--") => scene_path = Some(s.into()),
            other => bail!("unknown option {other}"),
        }
    }
    let dir = tempfile::tempdir()?;
    let path = match scene_path {
        Some(p) => p,
        None => {
            let p = dir.path().join("bench.toml");
            std::fs::write(&p, builtin_scene())?;
            p
        }
    };
    let scene = Scene::load(&path).map_err(|e| anyhow!("{e}"))?;
    let settings = RenderSettings::from_spec(&scene.render);
    let opts = LocalOptions {
        workers,
        ..LocalOptions::default()
    };
    let (mut best_in, mut best_dist) = (f64::INFINITY, f64::INFINITY);
    for run in 0..runs {
        // In-process, as `kugel render` does it: load, build the tree, render on all cores.
        let t = Instant::now();
        let prepared = PreparedScene::new(Scene::load(&path).map_err(|e| anyhow!("{e}"))?, BvhPreset::default());
        let a = render_image(&prepared, &settings, opts.tile_size);
        let t_in = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let b = render_distributed(&path, &settings, &opts)?;
        let t_dist = t.elapsed().as_secs_f64();
        if a.hash() != b.hash() {
            bail!("the images differ: in-process {} vs distributed {}", a.hash(), b.hash());
        }
        println!("run {run}: in-process {t_in:.3} s, distributed ({workers} worker process(es)) {t_dist:.3} s, images identical ({})", a.hash());
        best_in = best_in.min(t_in);
        best_dist = best_dist.min(t_dist);
    }
    println!(
        "best of {runs}: in-process {best_in:.3} s, distributed {best_dist:.3} s: throughput ratio {:.3}",
        best_in / best_dist
    );
    Ok(())
}
