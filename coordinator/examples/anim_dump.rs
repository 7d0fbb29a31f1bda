//! Write a multi-frame LAMMPS dump and a scene that colours it by `c_pe`, for the
//! animation measurements in docs/PERFORMANCE.md.
//!
//! `cargo run --release -p kugel-coordinator --example anim_dump -- DIR ATOMS FRAMES`
//! writes `DIR/traj.dump` (atoms on a jittered lattice in a unit-density box, drifting a
//! little each frame, with `c_pe` a smooth function of position and time) and
//! `DIR/anim.toml` (320x240, one directional light, `color_by = "c_pe"`). Deterministic:
//! positions come from a SplitMix64 stream seeded by the atom index.

use std::io::{BufWriter, Write};
use std::path::PathBuf;

fn splitmix(mut z: u64) -> f64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
}

fn main() -> std::io::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 4 {
        eprintln!("usage: anim_dump DIR ATOMS FRAMES");
        std::process::exit(2);
    }
    let dir = PathBuf::from(&args[1]);
    let atoms: usize = args[2].parse().expect("ATOMS is an integer");
    let frames: usize = args[3].parse().expect("FRAMES is an integer");
    std::fs::create_dir_all(&dir)?;
    let side = (atoms as f64).cbrt();
    let half = side / 2.0;
    let mut w = BufWriter::with_capacity(1 << 22, std::fs::File::create(dir.join("traj.dump"))?);
    for f in 0..frames {
        writeln!(w, "ITEM: TIMESTEP\n{}\nITEM: NUMBER OF ATOMS\n{atoms}", f * 100)?;
        writeln!(w, "ITEM: BOX BOUNDS pp pp pp\n{0} {1}\n{0} {1}\n{0} {1}", -half, half)?;
        writeln!(w, "ITEM: ATOMS id type x y z c_pe")?;
        let t = f as f64 * 0.05;
        for i in 0..atoms {
            let r = |k: u64| splitmix((i as u64) * 8 + k);
            let p = [r(0), r(1), r(2)].map(|u| (u - 0.5) * side);
            let d = [r(3), r(4), r(5)].map(|u| (u - 0.5) * 0.02 * f as f64);
            let q = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
            let pe = (q[0] * 0.7 + t).sin() + (q[1] * 0.5).cos() * q[2] / side;
            writeln!(
                w,
                "{} {} {:.5} {:.5} {:.5} {:.5}",
                i + 1,
                1 + i % 3,
                q[0],
                q[1],
                q[2],
                pe
            )?;
        }
    }
    w.flush()?;
    let scene = format!(
        r#"[image]
width = 320
height = 240

[camera]
eye = [0.0, {e:.3}, {z:.3}]
look_at = [0.0, 0.0, 0.0]
fov_y_deg = 40.0

[[light]]
kind = "directional"
direction = [0.4, -1.0, -0.6]

[[particles]]
file = "traj.dump"
radius = 0.45
opacity = 0.35
color_by = "c_pe"
colormap = "viridis"
color_range = [-2.0, 2.0]
"#,
        e = side * 0.6,
        z = side * 1.9
    );
    std::fs::write(dir.join("anim.toml"), scene)?;
    Ok(())
}
