//! MODEL.md §8: the image bytes do not depend on threads, tile size, tile order or BVH.

use kugel_shared::bvh::{Bvh, BvhPreset};
use kugel_shared::image::{Image, Tile};
use kugel_shared::render::{render_tile, PreparedScene};
use kugel_shared::scene::Scene;
use kugel_shared::settings::RenderSettings;

use crate::common::*;

/// 300 overlapping spheres from a fixed LCG, some opaque, two lights.
pub fn cloud_scene(w: u32, h: u32) -> Scene {
    let mut next = lcg(0x2545_f491_4f6c_dd1du64);
    let ps = (0..300)
        .map(|_| {
            let c = [next() * 4.0 - 2.0, next() * 4.0 - 2.0, next() * 4.0 - 2.0];
            let o = if next() < 0.1 { 1.0 } else { 0.2 + 0.7 * next() };
            particle(c, 0.15 + 0.3 * next(), [next(), next(), next()], o)
        })
        .collect();
    scene(
        w,
        h,
        perspective([1.0, 2.0, 9.0], 35.0),
        [0.02, 0.03, 0.05],
        vec![
            directional([-0.3, -1.0, -0.4], [1.0, 0.9, 0.8]),
            point([3.0, 3.0, 3.0], [0.5, 0.6, 1.0]),
        ],
        ps,
    )
}

fn render_with(p: &PreparedScene, s: &RenderSettings, threads: usize, tile: u32, reverse: bool) -> Image {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let mut tiles = Tile::grid(p.width, p.height, tile);
    if reverse {
        tiles.reverse();
    }
    let mut image = Image::new(p.width, p.height);
    pool.install(|| {
        use rayon::prelude::*;
        let done: Vec<_> = tiles.par_iter().map(|&t| render_tile(p, s, t)).collect();
        for t in &done {
            image.insert(t);
        }
    });
    image
}

#[test]
fn bytes_do_not_depend_on_threads_tiles_order_or_bvh() {
    let s = RenderSettings::default();
    let base = PreparedScene::new(cloud_scene(24, 16), BvhPreset::Fast);
    let want = render_with(&base, &s, 1, 32, false);
    assert!(want.pixels.iter().any(|p| p.rgba[3] > 0.0), "the scene is visible");
    for (threads, tile, reverse) in [(2, 32, false), (2, 1, true), (3, 7, false), (1, 5, true)] {
        assert_eq!(
            render_with(&base, &s, threads, tile, reverse).hash(),
            want.hash(),
            "threads {threads}, tile {tile}, reversed {reverse}"
        );
    }
    for preset in BvhPreset::ALL {
        let mut p = PreparedScene::new(cloud_scene(24, 16), preset);
        assert_eq!(
            render_with(&p, &s, 2, 8, false).hash(),
            want.hash(),
            "BVH preset {preset:?}"
        );
        // The clustered trees that scenes of a hundred thousand (4) and of millions (8)
        // of particles get.
        for cluster in [4, 8] {
            p.bvh = Bvh::build_clustered(&p.spheres, preset, cluster);
            assert_eq!(p.bvh.cluster(), cluster, "the tree reports its clustering");
            assert_eq!(
                render_with(&p, &s, 2, 8, false).hash(),
                want.hash(),
                "BVH over clusters of {cluster}, preset {preset:?}"
            );
        }
    }
}

/// The light grids are built on the first lit render only (render/prepare.rs): a
/// closed-form render and a closed-form probe build none and hold no more memory, and a
/// lit render gives the same bits whether the grids were built up front on this thread
/// or lazily by the first tile on a pool's worker, while other tiles wait for them.
#[test]
fn light_grids_are_built_only_by_lit_renders_and_change_no_bits() {
    let lit = RenderSettings::default();
    let closed = RenderSettings {
        front_k: kugel_shared::settings::FrontK::First(0),
        ..RenderSettings::default()
    };
    let lazy = PreparedScene::new(cloud_scene(24, 16), BvhPreset::Fast);
    let before = lazy.memory_bytes();
    assert!(!lazy.uses_light_grids(&closed) && lazy.uses_light_grids(&lit));
    let flat = render_with(&lazy, &closed, 2, 8, false);
    kugel_shared::api::probe_record(&lazy, &closed, 12, 8).unwrap();
    lazy.ready_for(&closed);
    assert!(lazy.built_light_grids().is_none(), "the closed form built a light grid");
    assert_eq!(lazy.memory_bytes(), before, "the closed form's memory grew");
    // Lazily, inside the tiles of a two-thread pool.
    let image = render_with(&lazy, &lit, 2, 4, false);
    let grids = lazy.built_light_grids().expect("a lit render builds the grids");
    assert_eq!(
        grids.iter().flatten().count(),
        2,
        "both lights of the small scene get a grid"
    );
    assert!(lazy.memory_bytes() > before, "the grids count in the memory");
    // Up front, then rendered on one thread.
    let eager = PreparedScene::new(cloud_scene(24, 16), BvhPreset::Fast);
    eager.ready_for(&lit);
    assert_eq!(eager.memory_bytes(), lazy.memory_bytes());
    assert_eq!(render_with(&eager, &lit, 1, 32, false).hash(), image.hash());
    assert_ne!(flat.hash(), image.hash(), "the lit render differs from the closed form");
}
