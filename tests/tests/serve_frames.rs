//! `kugel serve --frames`: an animation as one distributed job of (frame, tile) work
//! units, against one-frame in-process renders of each frame; killed mid-animation and
//! resumed with the same command; `kugel verify` over every frame; bad input.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use kugel_shared::animation::{Animation, FrameSelection};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::image::Image;
use kugel_shared::render::{render_image, PreparedScene};
use kugel_shared::settings::RenderSettings;

use crate::distributed::{bins, manifest_of, serve, wait_tiles_done, worker_with, TOKEN};

const FRAMES: usize = 5;
const ATOMS: usize = 30;

/// A LAMMPS dump of `FRAMES` frames: atoms on a ring that turns and drifts, with `c_pe`.
fn write_dump(dir: &Path) {
    let mut s = String::new();
    for f in 0..FRAMES {
        s += &format!(
            "ITEM: TIMESTEP\n{}\nITEM: NUMBER OF ATOMS\n{ATOMS}\nITEM: BOX BOUNDS pp pp pp\n-4 4\n-4 4\n-4 4\nITEM: ATOMS id type x y z c_pe\n",
            f * 10
        );
        for i in 0..ATOMS {
            let a = i as f64 * std::f64::consts::TAU / ATOMS as f64 + 0.25 * f as f64;
            s += &format!(
                "{} 1 {} {} {} {}\n",
                i + 1,
                2.4 * a.cos(),
                2.4 * a.sin(),
                0.08 * i as f64 - 1.2 + 0.1 * f as f64,
                (i * (f + 1)) as f64 - f as f64
            );
        }
    }
    std::fs::write(dir.join("traj.dump"), s).unwrap();
}

/// The animation's scene: colour by `c_pe` with the data's range over the frames
/// rendered (so every frame depends on the plan), one light.
fn write_scene(dir: &Path) -> PathBuf {
    write_dump(dir);
    let path = dir.join("anim.toml");
    std::fs::write(
        &path,
        r#"
[image]
width = 40
height = 30
background = [0.01, 0.01, 0.02]

[camera]
eye = [0.0, 2.0, 11.0]
look_at = [0.0, 0.0, 0.0]
fov_y_deg = 35.0

[[light]]
kind = "directional"
direction = [0.3, -1.0, -0.5]

[[particles]]
file = "traj.dump"
radius = 0.5
opacity = 0.7
color_by = "c_pe"
colormap = "viridis"
"#,
    )
    .unwrap();
    path
}

/// Each frame of `selection` rendered in process as a still (the one-frame render).
fn one_frame_renders(scene: &Path, selection: FrameSelection) -> Vec<(u64, Image)> {
    let mut a = Animation::load(scene).unwrap();
    let plan = a.plan(Some(selection)).unwrap();
    plan.frames
        .iter()
        .map(|&f| {
            let s = a.scene_at(f, &plan).unwrap();
            let settings = RenderSettings::from_spec(&s.render);
            (
                f,
                render_image(&PreparedScene::new(s, BvhPreset::default()), &settings, 16),
            )
        })
        .collect()
}

fn frame_exr(dir: &Path, f: u64) -> PathBuf {
    dir.join(format!("out_{f:04}.exr"))
}

/// Each frame's EXR is bit-identical to the EXR of its one-frame render.
fn assert_frames_equal_one_frame_renders(dir: &Path, refs: &[(u64, Image)]) {
    for (f, image) in refs {
        let still = dir.join(format!("still_{f}.exr"));
        image.write_exr(&still).unwrap();
        let got = std::fs::read(frame_exr(dir, *f)).unwrap();
        assert!(
            got == std::fs::read(&still).unwrap(),
            "frame {f}: the served EXR differs from the one-frame render"
        );
        assert!(dir.join(format!("out_{f:04}.png")).is_file());
    }
    assert_ne!(refs[0].1.hash(), refs[1].1.hash(), "the frames differ");
}

fn kugel(args: &[&str]) -> std::process::Output {
    std::process::Command::new(&bins().0)
        .args(args)
        .env("KUGEL_TOKEN", TOKEN)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

fn wait_file(path: &Path) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !path.is_file() {
        assert!(Instant::now() < deadline, "{} never appeared", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_distributed_animation_equals_one_frame_renders_and_verify_covers_every_frame() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = write_scene(d);
    let pattern = d.join("out_####.exr");
    let mut c = serve(&[
        "serve",
        scene.to_str().unwrap(),
        "--frames",
        "all",
        "-o",
        pattern.to_str().unwrap(),
        "--tile-size",
        "8",
        "--verify-fraction",
        "0.3",
        "--verify-seed",
        "5",
    ]);
    // Two workers on two hosts, so peer-sample units are confirmed across hosts.
    let mut a = worker_with(&c.addr, "a", &[], &["--source-addr", "127.0.0.2"]);
    let mut b = worker_with(&c.addr, "b", &[], &["--source-addr", "127.0.0.3"]);
    assert!(c.proc.wait(), "{}", c.proc.stderr.text());
    assert!(a.wait() && b.wait());
    let log = c.proc.stderr.text();
    assert!(log.contains("wrote 5 frames"), "{log}");
    assert!(
        log.contains("100 work units (100 rendered in this run, 0 from the journal)"),
        "{log}"
    );
    let refs = one_frame_renders(&scene, FrameSelection::All);
    assert_frames_equal_one_frame_renders(d, &refs);
    // Each worker loaded frames, not tiles: far fewer "frame prepared" than tiles.
    let prepared =
        a.stderr.text().matches("frame prepared").count() + b.stderr.text().matches("frame prepared").count();
    assert!(
        (FRAMES..=30).contains(&prepared),
        "{prepared} frame loads for 130 renders"
    );

    // One manifest for the animation: every frame's image hash and tiles, with provenance.
    let m = manifest_of(&pattern);
    assert_eq!(m.frames.len(), FRAMES);
    for (mf, (f, image)) in m.frames.iter().zip(&refs) {
        assert_eq!(mf.frame, *f);
        assert_eq!(mf.image, PathBuf::from(format!("out_{f:04}.exr")));
        assert_eq!(mf.image_hash, image.hash().to_hex().to_string());
        assert_eq!(mf.tiles.len(), 20);
        assert!(mf.tiles.iter().all(|t| t.provenance.rendered_by.contains('@')));
    }
    let peer = m
        .frames
        .iter()
        .flat_map(|f| &f.tiles)
        .filter(|t| t.provenance.check == "peer");
    assert!(peer.clone().count() > 10);
    assert!(peer.into_iter().all(|t| t.provenance.confirmed_by.len() == 1));

    // verify: every frame's file, then a sample of tiles across several frames.
    let mpath = d.join("out_####.manifest.json");
    let out = kugel(&["verify", mpath.to_str().unwrap(), "--sample", "10", "--seed", "3"]);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    let frames_sampled: std::collections::BTreeSet<&str> = text
        .lines()
        .filter(|l| l.ends_with(": ok"))
        .filter_map(|l| l.split(" tile").next())
        .collect();
    assert!(frames_sampled.len() >= 3, "{text}");
    assert!(text.contains("10 of 100 tiles in"), "{text}");

    // One changed pixel in the last frame's EXR is caught, naming the frame and tile.
    let last = frame_exr(d, 4);
    let mut img = Image::read_exr(&last).unwrap();
    let i = img.pixels.len() - 1;
    img.pixels[i].rgba[1] = f32::from_bits(img.pixels[i].rgba[1].to_bits() ^ 1);
    img.write_exr(&last).unwrap();
    let out = kugel(&["verify", mpath.to_str().unwrap(), "--sample", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("frame 4") && err.contains("[19]"), "{err}");
}

#[test]
fn an_animation_killed_mid_way_resumes_with_the_same_command_and_ends_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = write_scene(d);
    let pattern = d.join("out_####.exr");
    let args = [
        "serve",
        scene.to_str().unwrap(),
        "--frames",
        "0..4",
        "-o",
        pattern.to_str().unwrap(),
        "--tile-size",
        "8",
    ];
    let mut c1 = serve(&args);
    // 45 units: frames 0 and 1 whole, 5 tiles of frame 2.
    let a = worker_with(&c1.addr, "first", &[("KUGEL_WORKER_FAULT", "hang-after:45")], &[]);
    a.stderr.wait_for("hanging after 45 tiles");
    let s = wait_tiles_done(&c1.addr, 45);
    assert_eq!(s["tiles_total"], 100);
    // Results arrive in the order tiles finish, so frame 1 may lack a tile or two; frame
    // 0 is complete, and its file written.
    wait_file(&frame_exr(d, 0));
    c1.proc.sigkill();
    drop(a);
    assert!(!frame_exr(d, 2).exists());
    let written: Vec<u64> = (0..5).filter(|&f| frame_exr(d, f).is_file()).collect();
    let kept: Vec<_> = written
        .iter()
        .map(|&f| std::fs::metadata(frame_exr(d, f)).unwrap().modified().unwrap())
        .collect();

    // Another frame set on this journal is refused, naming the frames.
    let mut other = args.map(str::to_owned);
    other[3] = "0..3".into();
    let other: Vec<&str> = other.iter().map(String::as_str).collect();
    let out = kugel(&[&other[..], &["--listen", "127.0.0.1:0"]].concat());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("its frames is 0..4 (5 frames), this render's is 0..3 (4 frames)"),
        "{err}"
    );

    // The same command resumes: the two written frames are checked and kept.
    let mut c2 = serve(&args);
    let mut b = worker_with(&c2.addr, "second", &[], &[]);
    assert!(c2.proc.wait(), "{}", c2.proc.stderr.text());
    assert!(b.wait());
    c2.proc.stderr.wait_for(&format!(
        "45 of 100 work units (frame, tile) are journalled; {} of 5 frames were complete, with their files checked and kept",
        written.len()
    ));
    c2.proc
        .stderr
        .wait_for("(55 rendered in this run, 45 from the journal)");
    for (f, t) in written.iter().zip(&kept) {
        let now = std::fs::metadata(frame_exr(d, *f)).unwrap().modified().unwrap();
        assert_eq!(now, *t, "frame {f} was written again");
    }
    assert_frames_equal_one_frame_renders(d, &one_frame_renders(&scene, "0..4".parse().unwrap()));
}

#[test]
fn a_frame_past_the_file_is_refused_before_anything_renders() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = write_scene(d);
    let pattern = d.join("out_####.exr");
    let out = kugel(&[
        "serve",
        scene.to_str().unwrap(),
        "--frames",
        "3..9",
        "-o",
        pattern.to_str().unwrap(),
        "--listen",
        "127.0.0.1:0",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("asks for frame 9") && err.contains("has 5 frames"),
        "{err}"
    );
    assert!(!d.join("out_####.journal").exists() && !frame_exr(d, 3).exists());
    // Several frames need a # in -o.
    let out = kugel(&[
        "serve",
        scene.to_str().unwrap(),
        "--frames",
        "all",
        "-o",
        d.join("out.exr").to_str().unwrap(),
        "--listen",
        "127.0.0.1:0",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("has no # for the frame number"));
}
