//! Particle files through the scene loader: the same particles written in different
//! formats load to identical particle arrays and render to bit-identical images.

use std::path::Path;

use kugel_shared::bvh::BvhPreset;
use kugel_shared::formats::{self, mmpld, FormatError};
use kugel_shared::render::{render_image, PreparedScene};
use kugel_shared::scene::{Particle, Scene, SceneError};
use kugel_shared::RenderSettings;

/// Particles whose values every format stores exactly: centres and radii are multiples of
/// 1/16 (exact in f32), colours and opacities are `k/255` (exact in 8 bits, and printed
/// with Rust's round-trip formatting in the text formats).
fn particles() -> Vec<Particle> {
    (0..40u32)
        .map(|i| {
            let f = |k: u32| ((k % 64) as f64 - 32.0) / 16.0;
            let c = |k: u32| (k % 256) as f64 / 255.0;
            Particle {
                center: [f(i * 7), f(i * 13 + 5), f(i * 3 + 11)],
                radius: (4 + i % 5) as f64 / 16.0,
                color: [c(i * 37 + 10), c(i * 91 + 3), c(i * 53 + 200)],
                opacity: c(i * 29 + 40).max(1.0 / 255.0),
            }
        })
        .collect()
}

/// 8-bit value of a `k/255` channel.
fn byte(v: f64) -> u8 {
    (v * 255.0).round() as u8
}

fn csv(ps: &[Particle]) -> String {
    let mut s = String::from("# x,y,z in world units\r\nx,y,z,radius,r,g,b,opacity\r\n");
    for p in ps {
        let [x, y, z] = p.center;
        let [r, g, b] = p.color;
        s += &format!("{x},{y},{z},{},{r},{g},{b},{}\r\n", p.radius, p.opacity);
    }
    s
}

fn lammps(ps: &[Particle]) -> String {
    // Scaled coordinates in a box [-4, 4]^3: xs = (x + 4) / 8 is exact for these values.
    let mut s = format!(
        "ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n{}\nITEM: BOX BOUNDS pp pp pp\n-4 4\n-4 4\n-4 4\nITEM: ATOMS id type xs ys zs radius red green blue opacity\n",
        ps.len()
    );
    for (i, p) in ps.iter().enumerate() {
        let [x, y, z] = p.center.map(|v| (v + 4.0) / 8.0);
        let [r, g, b] = p.color;
        s += &format!("{} 1 {x} {y} {z} {} {r} {g} {b} {}\n", i + 1, p.radius, p.opacity);
    }
    s
}

fn extxyz(ps: &[Particle]) -> String {
    let mut s = format!(
        "{}\nProperties=species:S:1:pos:R:3:radius:R:1:color:R:4 Time=0.0\n",
        ps.len()
    );
    for p in ps {
        let [x, y, z] = p.center;
        let [r, g, b] = p.color;
        s += &format!("Ar {x} {y} {z} {} {r} {g} {b} {}\n", p.radius, p.opacity);
    }
    s
}

fn ply_big_endian(ps: &[Particle]) -> Vec<u8> {
    let mut b = format!(
        "ply\nformat binary_big_endian 1.0\ncomment written by the kugel tests\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float radius\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
        ps.len()
    )
    .into_bytes();
    for p in ps {
        for v in p.center.iter().chain([&p.radius]) {
            b.extend((*v as f32).to_be_bytes());
        }
        b.extend(p.color.map(byte));
        b.push(byte(p.opacity));
    }
    b
}

/// MMPLD 1.3 without frame timestamps, the particles split over two lists.
fn mmpld_two_lists(ps: &[Particle]) -> Vec<u8> {
    let list = |ps: &[Particle]| {
        let mut b = Vec::new();
        for p in ps {
            for v in p.center.iter().chain([&p.radius]) {
                b.extend((*v as f32).to_le_bytes());
            }
            b.extend(p.color.map(byte));
            b.push(byte(p.opacity));
        }
        (2u8, 2u8, 0.0f32, [0u8; 4], b, ps.len() as u64)
    };
    let (a, b) = ps.split_at(ps.len() / 3);
    mmpld::write_for_tests(103, false, &[vec![list(a), list(b)]])
}

fn scene_text(file: &str, extra: &str) -> String {
    format!(
        "[image]\nwidth = 16\nheight = 16\nbackground = [0.05, 0.05, 0.05]\n\n[camera]\neye = [0.0, 0.5, 12.0]\nlook_at = [0.0, 0.0, 0.0]\nfov_y_deg = 30.0\n\n\
         [[light]]\nkind = \"directional\"\ndirection = [-0.3, -1.0, -0.2]\n\n[[particles]]\nfile = \"{file}\"\n{extra}"
    )
}

fn load(dir: &Path, file: &str, bytes: &[u8], extra: &str) -> Result<Scene, SceneError> {
    std::fs::write(dir.join(file), bytes).unwrap();
    Scene::from_toml_str(&scene_text(file, extra), &dir.join("scene.toml"), dir)
}

/// The image's BLAKE3 hash, in hex.
fn image_hash(scene: Scene) -> String {
    let prepared = PreparedScene::new(scene, BvhPreset::Fast);
    render_image(&prepared, &RenderSettings::default(), 8)
        .hash()
        .to_hex()
        .to_string()
}

#[test]
fn the_same_particles_in_five_formats_render_identically() {
    let dir = tempfile::tempdir().unwrap();
    let want = particles();
    let files: [(&str, Vec<u8>); 5] = [
        ("p.csv", csv(&want).into_bytes()),
        ("p.dump", lammps(&want).into_bytes()),
        ("p.extxyz", extxyz(&want).into_bytes()),
        ("p.ply", ply_big_endian(&want)),
        ("p.mmpld", mmpld_two_lists(&want)),
    ];
    let mut hashes = Vec::new();
    for (name, bytes) in &files {
        let scene = load(dir.path(), name, bytes, "").unwrap_or_else(|e| panic!("{name}: {e}"));
        for (i, (got, want)) in scene.particles.iter().zip(&want).enumerate() {
            assert_eq!(got, want, "{name}: particle {i}");
        }
        assert_eq!(scene.particles.len(), want.len(), "{name}");
        if hashes.is_empty() {
            // The comparison means something only if the particles show.
            let mut empty = scene.clone();
            empty.particles.clear();
            assert_ne!(
                image_hash(empty),
                image_hash(scene.clone()),
                "the test scene renders no particles"
            );
        }
        hashes.push((name, image_hash(scene)));
    }
    for (name, h) in &hashes[1..] {
        assert_eq!(*h, hashes[0].1, "{name} renders differently from {}", hashes[0].0);
    }
}

#[test]
fn pdb_and_xyz_agree_through_the_element_table() {
    let dir = tempfile::tempdir().unwrap();
    let atoms = [
        ("N", [-1.25, 0.5, 0.0]),
        ("C", [0.0, 0.0, 0.125]),
        ("O", [1.375, -0.25, 0.5]),
        ("S", [0.5, 1.5, -1.0]),
    ];
    let mut pdb = String::from("HEADER    KUGEL TEST\nREMARK   1 four atoms\n");
    let mut xyz = format!("{}\nplain xyz\n", atoms.len());
    for (i, (e, [x, y, z])) in atoms.iter().enumerate() {
        pdb += &format!(
            "ATOM  {:>5} {:<4} ALA A   1    {x:>8.3}{y:>8.3}{z:>8.3}  1.00  0.00          {e:>2}\n",
            i + 1,
            format!(" {e}")
        );
        xyz += &format!("{e} {x} {y} {z}\n");
    }
    pdb += "END\n";
    let extra = "opacity = 0.5\n";
    let a = load(dir.path(), "m.pdb", pdb.as_bytes(), extra).unwrap();
    let b = load(dir.path(), "m.xyz", xyz.as_bytes(), extra).unwrap();
    assert_eq!(a.particles, b.particles);
    let o = formats::elements::lookup("O").unwrap();
    assert_eq!(a.particles[2].radius, o.vdw_radius);
    assert_eq!(a.particles[2].color, o.color_linear());
    assert_eq!(image_hash(a), image_hash(b));
}

#[test]
fn errors_reach_the_scene_with_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let e = load(dir.path(), "bad.csv", b"x,y,z\n1,2,3\n", "").unwrap_err();
    let m = e.to_string();
    assert!(
        m.contains("scene.toml") && m.contains("bad.csv") && m.contains("line 2") && m.contains("radius"),
        "{m}"
    );
    assert!(matches!(
        e,
        SceneError::Format {
            source: FormatError::MissingValue { .. },
            ..
        }
    ));
    // The set's default radius fixes it.
    let s = load(dir.path(), "bad.csv", b"x,y,z\n1,2,3\n", "radius = 0.5\n").unwrap();
    assert_eq!(s.particles[0].radius, 0.5);
    // An unknown key in [[particles]] is a scene error, not a silent default.
    let e = load(dir.path(), "bad.csv", b"x,y,z\n1,2,3\n", "radios = 0.5\n").unwrap_err();
    assert!(matches!(e, SceneError::Parse { .. }), "{e}");
}

#[test]
fn scene_types_table_overrides_per_type() {
    let dir = tempfile::tempdir().unwrap();
    let dump = "ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n3\nITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n0 1\n\
                ITEM: ATOMS id type x y z\n1 1 0 0 0\n2 2 1 0 0\n3 3 0 1 0\n";
    let extra = "radius = 0.25\ncolor = [0.5, 0.5, 0.5]\n[particles.types]\n1 = { radius = 0.6, color = [0.9, 0.1, 0.1] }\n\"2\" = { opacity = 0.2 }\n";
    let s = load(dir.path(), "run42.dump", dump.as_bytes(), extra).unwrap();
    let got: Vec<(f64, [f64; 3], f64)> = s.particles.iter().map(|p| (p.radius, p.color, p.opacity)).collect();
    assert_eq!(
        got,
        vec![
            (0.6, [0.9, 0.1, 0.1], 1.0),
            (0.25, [0.5, 0.5, 0.5], 0.2),
            (0.25, [0.5, 0.5, 0.5], 1.0)
        ]
    );
}
