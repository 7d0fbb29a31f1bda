//! Animations on small multi-frame files the tests write: `kugel render --frames`
//! against one-frame renders, colour and opacity by attribute, default ranges, missing
//! columns, camera paths, `kugel info` columns and colour bars.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use kugel_shared::animation::{Animation, FrameSelection};
use kugel_shared::bvh::BvhPreset;
use kugel_shared::colormap::{srgb_to_linear, Colormap, Sampler};
use kugel_shared::formats::{self, ParticleSetSpec};
use kugel_shared::render::{render_image, PreparedScene};
use kugel_shared::settings::RenderSettings;
use kugel_shared::Scene;

use crate::distributed::bins;

const FRAMES: usize = 3;
const ATOMS: usize = 24;

/// `c_pe` of atom `i` in frame `f`: frame 0 spans [0, 23], frame 1 [-2, 44], frame 2
/// [-4, 65], so the animation's range is wider than any one frame's.
fn pe(i: usize, f: usize) -> f64 {
    (i * (1 + f)) as f64 - 2.0 * f as f64
}

/// A LAMMPS dump of `FRAMES` frames: atoms on a ring that turns, with `c_pe` and `vx`.
fn write_dump(dir: &Path) -> PathBuf {
    let mut s = String::new();
    for f in 0..FRAMES {
        s += &format!(
            "ITEM: TIMESTEP\n{}\nITEM: NUMBER OF ATOMS\n{ATOMS}\nITEM: BOX BOUNDS pp pp pp\n-4 4\n-4 4\n-4 4\nITEM: ATOMS id type x y z vx c_pe\n",
            f * 100
        );
        for i in 0..ATOMS {
            let a = i as f64 * std::f64::consts::TAU / ATOMS as f64 + 0.3 * f as f64;
            s += &format!(
                "{} {} {} {} {} {} {}\n",
                i + 1,
                1 + i % 2,
                2.5 * a.cos(),
                2.5 * a.sin(),
                0.1 * i as f64 - 1.0,
                0.5 * f as f64,
                pe(i, f)
            );
        }
    }
    let path = dir.join("traj.dump");
    std::fs::write(&path, s).unwrap();
    path
}

fn scene_text(camera: &str, set_extra: &str) -> String {
    format!(
        r#"
[image]
width = 40
height = 30
background = [0.01, 0.01, 0.02]

{camera}

[[light]]
kind = "directional"
direction = [0.3, -1.0, -0.5]

[[particles]]
file = "traj.dump"
radius = 0.55
opacity = 0.7
color_by = "c_pe"
colormap = "inferno"
{set_extra}
"#
    )
}

const STILL: &str = "[camera]\neye = [0.0, 2.0, 12.0]\nlook_at = [0.0, 0.0, 0.0]\nfov_y_deg = 35.0";

fn kugel(dir: &Path, args: &[&str]) -> Output {
    let out = Command::new(&bins().0)
        .args(args)
        .current_dir(dir)
        .env("KUGEL_WORKER_BIN", &bins().1)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    out
}

fn ok(out: Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "kugel failed: {err}");
    err
}

fn render(scene: Scene) -> kugel_shared::image::Image {
    let settings = RenderSettings::from_spec(&scene.render);
    render_image(&PreparedScene::new(scene, BvhPreset::default()), &settings, 16)
}

#[test]
fn each_frame_equals_its_one_frame_render() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    std::fs::write(d.join("anim.toml"), scene_text(STILL, "color_range = [-4.0, 65.0]")).unwrap();
    // The animation through local worker processes...
    let log = ok(kugel(
        d,
        &["render", "anim.toml", "--frames", "all", "-o", "out_####.exr"],
    ));
    assert!(log.contains("rendered 3 frame(s)"), "{log}");
    assert!(log.contains("color_range = [-4, 65] (as given)"), "{log}");
    // ... equals one-frame renders of each frame, in process, bit for bit.
    for f in 0..FRAMES {
        let still = format!("frame{f}.toml");
        std::fs::write(
            d.join(&still),
            scene_text(STILL, &format!("color_range = [-4.0, 65.0]\nframe = {f}")),
        )
        .unwrap();
        let exr = format!("still{f}.exr");
        ok(kugel(d, &["render", &still, "--in-process", "-o", &exr]));
        let a = std::fs::read(d.join(format!("out_{f:04}.exr"))).unwrap();
        let b = std::fs::read(d.join(&exr)).unwrap();
        assert!(a == b, "frame {f}: the --frames EXR differs from the one-frame render");
        assert!(d.join(format!("out_{f:04}.png")).is_file());
    }
    // The frames differ (the atoms move), so the comparison above is not vacuous.
    assert_ne!(
        std::fs::read(d.join("out_0000.exr")).unwrap(),
        std::fs::read(d.join("out_0001.exr")).unwrap()
    );
    // A step: frames 0 and 2 only.
    ok(kugel(
        d,
        &[
            "render",
            "anim.toml",
            "--in-process",
            "--frames",
            "0..2:2",
            "-o",
            "step_##.exr",
        ],
    ));
    assert!(d.join("step_00.exr").is_file() && d.join("step_02.exr").is_file());
    assert!(!d.join("step_01.exr").exists());
    assert_eq!(
        std::fs::read(d.join("step_02.exr")).unwrap(),
        std::fs::read(d.join("out_0002.exr")).unwrap()
    );
}

#[test]
fn a_frame_past_a_file_fails_before_anything_renders() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    std::fs::write(d.join("anim.toml"), scene_text(STILL, "")).unwrap();
    let out = kugel(
        d,
        &[
            "render",
            "anim.toml",
            "--in-process",
            "--frames",
            "0..5",
            "-o",
            "out_####.exr",
        ],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("traj.dump has 3 frames") && err.contains("frame 5"),
        "{err}"
    );
    assert!(!d.join("out_0000.exr").exists(), "nothing may render before the check");
    // Several frames need a # in -o.
    let out = kugel(
        d,
        &[
            "render",
            "anim.toml",
            "--in-process",
            "--frames",
            "0..1",
            "-o",
            "out.exr",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("has no # for the frame number"),
        "{err}"
    );
}

fn set(file: &str) -> ParticleSetSpec {
    ParticleSetSpec {
        file: file.into(),
        radius: Some(0.5),
        ..Default::default()
    }
}

#[test]
fn colour_by_gives_the_map_at_the_range_ends_and_middle() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("e.csv"),
        "x,y,z,Energy\n0,0,0,10\n1,0,0,15\n2,0,0,20\n3,0,0,-4\n4,0,0,99\n",
    )
    .unwrap();
    for map in [Colormap::Viridis, Colormap::Magma, Colormap::RdBu, Colormap::Turbo] {
        let mut s = set("e.csv");
        s.color_by = Some("energy".into());
        s.colormap = Some(map.name().into());
        s.color_range = Some([10.0, 20.0]);
        let ps = formats::load_set(&s, dir.path()).unwrap();
        let sampler = Sampler::new(map);
        let want = [0.0, 0.5, 1.0, 0.0, 1.0].map(|t| sampler.at(t));
        for (i, p) in ps.iter().enumerate() {
            assert_eq!(p.color, want[i], "{map}, particle {i}");
        }
    }
    // viridis' published ends, decoded from sRGB: #440154 and #fee825.
    let mut s = set("e.csv");
    s.color_by = Some("Energy".into());
    s.color_range = Some([10.0, 20.0]);
    let ps = formats::load_set(&s, dir.path()).unwrap();
    let dec = |c: [u8; 3]| c.map(|b| srgb_to_linear(b as f64 / 255.0));
    for (got, want) in [
        (ps[0].color, dec([0x44, 0x01, 0x54])),
        (ps[2].color, dec([0xfe, 0xe8, 0x25])),
    ] {
        for c in 0..3 {
            assert!((got[c] - want[c]).abs() < 1e-6, "{got:?} vs {want:?}");
        }
    }
}

#[test]
fn opacity_by_is_a_clamped_linear_transfer() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("o.csv"),
        "x,y,z,rho\n0,0,0,2\n1,0,0,3\n2,0,0,6\n3,0,0,1\n4,0,0,9\n",
    )
    .unwrap();
    let mut s = set("o.csv");
    s.opacity_by = Some("rho".into());
    s.opacity_range = Some([2.0, 6.0]);
    let ps = formats::load_set(&s, dir.path()).unwrap();
    let theta: Vec<f64> = ps.iter().map(|p| p.opacity).collect();
    assert_eq!(theta, vec![0.0, 0.25, 1.0, 0.0, 1.0]);
    // Default range: the data's [1, 9].
    s.opacity_range = None;
    let ps = formats::load_set(&s, dir.path()).unwrap();
    assert_eq!(ps[3].opacity, 0.0);
    assert_eq!(ps[4].opacity, 1.0);
    assert_eq!(ps[0].opacity, 1.0 / 8.0);
}

#[test]
fn the_default_range_is_the_datas_over_the_frames_rendered() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    let text = scene_text(STILL, "");
    let mut anim = Animation::from_toml_str(&text, &d.join("a.toml"), d).unwrap();
    let plan = anim.plan(Some(FrameSelection::All)).unwrap();
    let (lo, hi) = (0..FRAMES)
        .flat_map(|f| (0..ATOMS).map(move |i| pe(i, f)))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    assert_eq!(plan.ranges[0][0], Some([lo, hi]));
    assert_eq!(plan.ranges_from_data[0], [true, false]);
    // Only frames 0..1: a narrower range.
    let plan01 = anim.plan(Some("0..1".parse().unwrap())).unwrap();
    assert_eq!(plan01.ranges[0][0], Some([pe(0, 1), pe(ATOMS - 1, 1)]));
    // A still render takes its own frame's range: the lowest atom gets the map's start.
    let still = Scene::from_toml_str(&text, &d.join("a.toml"), d).unwrap();
    let sampler = Sampler::new(Colormap::Inferno);
    assert_eq!(still.particles[0].color, sampler.at(0.0));
    assert_eq!(still.particles[ATOMS - 1].color, sampler.at(1.0));
    // In the animation the same atom of frame 0 is not at the top of the range.
    let frame0 = anim.scene_at(0, &plan).unwrap();
    assert_eq!(frame0.particles[0].color, sampler.at((pe(0, 0) - lo) / (hi - lo)));
    assert_ne!(frame0.particles[ATOMS - 1].color, sampler.at(1.0));
}

#[test]
fn a_missing_column_names_the_file_and_its_columns() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    std::fs::write(d.join("bad.toml"), scene_text(STILL, "").replace("c_pe\"", "c_ke\"")).unwrap();
    let out = kugel(d, &["render", "bad.toml", "--in-process", "-o", "bad.exr"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("traj.dump") && err.contains("color_by = \"c_ke\"") && err.contains("id, type, x, y, z, vx, c_pe"),
        "{err}"
    );
    // The other formats name their columns as well.
    std::fs::write(
        d.join("a.xyz"),
        "1\nProperties=species:S:1:pos:R:3:force:R:3 energy=1\nO 0 0 0 1 2 3\n",
    )
    .unwrap();
    let mut s = set("a.xyz");
    s.color_by = Some("charge".into());
    let e = formats::load_set(&s, d).unwrap_err().to_string();
    assert!(
        e.contains("a.xyz") && e.contains("pos[0], pos[1], pos[2], force[0], force[1], force[2]"),
        "{e}"
    );
    assert!(!e.contains("species"), "{e}");
    s.color_by = Some("force[2]".into());
    assert_eq!(
        formats::load_set(&s, d).unwrap()[0].color,
        Sampler::new(Colormap::Viridis).at(0.0)
    );
}

#[test]
fn info_lists_the_columns_and_the_colour_bar_names_the_range() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    std::fs::write(d.join("anim.toml"), scene_text(STILL, "color_range = [-4.0, 65.0]")).unwrap();
    let out = kugel(d, &["info", "anim.toml"]);
    assert!(out.status.success());
    let info = String::from_utf8_lossy(&out.stdout);
    assert!(
        info.contains("traj.dump (lammps-dump, 3 frame(s)); columns: id type x y z vx c_pe"),
        "{info}"
    );
    ok(kugel(
        d,
        &[
            "render",
            "anim.toml",
            "--in-process",
            "--frames",
            "1",
            "-o",
            "one.exr",
            "--colorbar",
            "bar.svg",
        ],
    ));
    let svg = std::fs::read_to_string(d.join("bar.svg")).unwrap();
    assert!(
        svg.contains("c_pe (inferno)") && svg.contains(">-4<") && svg.contains(">30.5<") && svg.contains(">65<"),
        "{svg}"
    );
}

const KEYS: &str = r#"[camera]
fov_y_deg = 35.0
[[camera.key]]
frame = 0
eye = [0.0, 2.0, 12.0]
look_at = [0.0, 0.0, 0.0]
[[camera.key]]
frame = 2
eye = [9.0, 3.0, 6.0]
look_at = [0.5, 0.0, 0.0]
up = [0.1, 1.0, 0.0]
fov_y_deg = 30.0
[[camera.key]]
frame = 5
eye = [-6.0, 8.0, -6.0]
look_at = [0.0, 0.5, 0.0]"#;

#[test]
fn a_camera_path_passes_through_its_keys_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    // Pin the particles to frame 1: the camera path alone animates the scene.
    let text = scene_text(KEYS, "color_range = [-4.0, 65.0]\nframe = 1");
    let mut anim = Animation::from_toml_str(&text, &d.join("a.toml"), d).unwrap();
    let plan = anim.plan(Some(FrameSelection::All)).unwrap();
    assert_eq!(plan.frames, (0..6).collect::<Vec<_>>(), "all = up to the last key");
    for (frame, eye, look_at, up, fov) in [
        (2, [9.0, 3.0, 6.0], [0.5, 0.0, 0.0], [0.1, 1.0, 0.0], 30.0),
        (5, [-6.0, 8.0, -6.0], [0.0, 0.5, 0.0], [0.0, 1.0, 0.0], 35.0),
    ] {
        let scene = anim.scene_at(frame, &plan).unwrap();
        assert_eq!(
            (
                scene.camera.eye,
                scene.camera.look_at,
                scene.camera.up,
                scene.camera.fov_y_deg
            ),
            (eye, look_at, up, fov)
        );
        // And the image is the one of a still camera at the key.
        let still = STILL
            .replace("[0.0, 2.0, 12.0]", &format!("{eye:?}"))
            .replace("[0.0, 0.0, 0.0]", &format!("{look_at:?}"))
            .replace("fov_y_deg = 35.0", &format!("fov_y_deg = {fov:?}\nup = {up:?}"));
        let still = Scene::from_toml_str(
            &scene_text(&still, "color_range = [-4.0, 65.0]\nframe = 1"),
            &d.join("s.toml"),
            d,
        )
        .unwrap();
        assert_eq!(render(scene).hash(), render(still).hash(), "frame {frame}");
    }
    // Between keys the camera moves: frames 3 and 4 differ from their neighbours.
    let eyes: Vec<[f64; 3]> = (0..6).map(|f| anim.scene_at(f, &plan).unwrap().camera.eye).collect();
    for w in eyes.windows(2) {
        assert_ne!(w[0], w[1]);
    }
}

#[test]
fn an_orbit_animates_a_single_frame_scene() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("p.csv"), "x,y,z,t\n0,0,0,0\n1.5,0,0,1\n0,1.5,0,2\n").unwrap();
    let text = r#"
[image]
width = 24
height = 24
[camera]
eye = [0.0, 0.0, 8.0]
[camera.orbit]
center = [0.0, 0.0, 0.0]
radius = 8.0
degrees_per_frame = 90.0
[[particles]]
file = "p.csv"
radius = 0.6
color_by = "t"
"#;
    std::fs::write(d.join("orbit.toml"), text).unwrap();
    let log = ok(kugel(
        d,
        &[
            "render",
            "orbit.toml",
            "--in-process",
            "--frames",
            "all",
            "-o",
            "o_#.exr",
        ],
    ));
    assert!(log.contains("rendered 4 frame(s)"), "{log}");
    let a = std::fs::read(d.join("o_0.exr")).unwrap();
    let b = std::fs::read(d.join("o_1.exr")).unwrap();
    assert_ne!(a, b, "the orbit moves the camera");
    // Frame 0 of the orbit is the still camera at [camera] eye.
    let still = text.replace(
        "[camera.orbit]\ncenter = [0.0, 0.0, 0.0]\nradius = 8.0\ndegrees_per_frame = 90.0\n",
        "look_at = [0.0, 0.0, 0.0]\nup = [0.0, 1.0, 0.0]\n",
    );
    std::fs::write(d.join("still.toml"), still).unwrap();
    ok(kugel(d, &["render", "still.toml", "--in-process", "-o", "s.exr"]));
    assert_eq!(a, std::fs::read(d.join("s.exr")).unwrap());
}

#[test]
fn binary_formats_colour_by_their_properties() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let want = [0.0, 0.5, 1.0].map(|t| Sampler::new(Colormap::Plasma).at(t));
    // MMPLD, two frames of float xyzr with f32 intensities 0, 2, 4 (frame 0) and 4, 2, 0.
    let list = |vals: [f32; 3]| {
        let mut b = Vec::new();
        for (i, v) in vals.iter().enumerate() {
            for x in [i as f32, 0.0, 0.0, 0.5, *v] {
                b.extend(x.to_le_bytes());
            }
        }
        (2u8, 3u8, 0.0f32, [0u8; 4], b, 3u64)
    };
    let bytes = formats::mmpld::write_for_tests(103, true, &[vec![list([0.0, 2.0, 4.0])], vec![list([4.0, 2.0, 0.0])]]);
    std::fs::write(d.join("i.mmpld"), bytes).unwrap();
    let mut s = set("i.mmpld");
    s.color_by = Some("intensity".into());
    s.colormap = Some("plasma".into());
    s.color_range = Some([0.0, 4.0]);
    let colours: Vec<_> = formats::load_set(&s, d).unwrap().iter().map(|p| p.color).collect();
    assert_eq!(colours, want.to_vec());
    s.frame = Some(1);
    let colours: Vec<_> = formats::load_set(&s, d).unwrap().iter().map(|p| p.color).collect();
    assert_eq!(colours, vec![want[2], want[1], want[0]]);
    let info = formats::describe(&s, d).unwrap();
    assert_eq!((info.frames, info.columns.clone()), (2, vec!["intensity".to_owned()]));
    s.color_by = Some("temperature".into());
    let e = formats::load_set(&s, d).unwrap_err().to_string();
    assert!(e.contains("i.mmpld") && e.contains("its columns are: intensity"), "{e}");
    // Binary little-endian PLY with a double `temp` property.
    let mut ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty double temp\nend_header\n".to_vec();
    for (i, t) in [300.0f64, 350.0, 400.0].iter().enumerate() {
        for x in [i as f32, 0.0, 0.0] {
            ply.extend(x.to_le_bytes());
        }
        ply.extend(t.to_le_bytes());
    }
    std::fs::write(d.join("t.ply"), ply).unwrap();
    let mut s = set("t.ply");
    s.color_by = Some("temp".into());
    s.colormap = Some("plasma".into());
    // Default range: the data's [300, 400].
    let colours: Vec<_> = formats::load_set(&s, d).unwrap().iter().map(|p| p.color).collect();
    assert_eq!(colours, want.to_vec());
}

#[test]
fn frames_read_from_their_seek_equal_frames_read_from_the_top() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    let mut xyz = String::new();
    for f in 0..FRAMES {
        xyz += &format!(
            "\n2\nProperties=species:S:1:pos:R:3:q:R:1 time={f}\nO 0 0 {f} 1\nH 1 0 0 {}\n",
            f * 2
        );
    }
    std::fs::write(d.join("t.xyz"), xyz).unwrap();
    for (file, by) in [("traj.dump", "c_pe"), ("t.xyz", "q")] {
        let mut s = set(file);
        s.color_by = Some(by.into());
        s.color_range = Some([0.0, 10.0]);
        let info = formats::describe(&s, d).unwrap();
        assert_eq!(info.frames, FRAMES, "{file}");
        assert_eq!(info.seeks.len(), FRAMES, "{file}");
        for f in 0..FRAMES {
            s.frame = Some(f);
            s.seek = None;
            let top = formats::load_set(&s, d).unwrap();
            s.seek = Some(info.seeks[f]);
            assert_eq!(formats::load_set(&s, d).unwrap(), top, "{file} frame {f}");
            // A seek for another frame is ignored, not misread.
            s.seek = Some(info.seeks[(f + 1) % FRAMES]);
            assert_eq!(formats::load_set(&s, d).unwrap(), top, "{file} frame {f}");
        }
        // Errors keep their true line numbers when read from a seek.
        let bad = std::fs::read_to_string(d.join(file)).unwrap();
        let lines: Vec<&str> = bad.lines().collect();
        let last = lines.len();
        let mut broken = lines[..last - 1].join("\n");
        broken += "\nnot a number here at all\n";
        std::fs::write(d.join(format!("bad-{file}")), broken).unwrap();
        let mut s = set(&format!("bad-{file}"));
        s.frame = Some(FRAMES - 1);
        s.seek = Some(info.seeks[FRAMES - 1]);
        let e = formats::load_set(&s, d).unwrap_err().to_string();
        assert!(e.contains(&format!("line {last}")), "{file}: {e}");
    }
}

#[test]
fn video_without_ffmpeg_is_refused_before_rendering() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_dump(d);
    std::fs::write(d.join("anim.toml"), scene_text(STILL, "")).unwrap();
    // A PATH with no ffmpeg on it.
    let empty = d.join("empty-path");
    std::fs::create_dir(&empty).unwrap();
    let out = Command::new(&bins().0)
        .args([
            "render",
            "anim.toml",
            "--in-process",
            "--frames",
            "all",
            "-o",
            "v_####.exr",
            "--video",
            "v.mp4",
        ])
        .current_dir(d)
        .env("PATH", &empty)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("ffmpeg is not on the PATH"),
        "{err}"
    );
    assert!(!d.join("v_0000.exr").exists());
}
