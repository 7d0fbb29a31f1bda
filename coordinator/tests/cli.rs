//! The `kugel` binary as a user runs it: bad input gets a clear error, a non-zero exit
//! code and no output file; good input renders and probes.

use std::path::Path;
use std::process::Command;

const GOOD: &str = r#"
[image]
width = 8
height = 6

[camera]
eye = [0.0, 0.0, 6.0]
look_at = [0.0, 0.0, 0.0]

[[light]]
kind = "point"
position = [2.0, 2.0, 2.0]
intensity = [1.0, 0.9, 0.8]

[[particle]]
center = [0.0, 0.0, 0.0]
radius = 1.0
color = [0.9, 0.2, 0.1]
opacity = 0.6
"#;

fn kugel(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_kugel"))
        .args(args)
        .output()
        .expect("the kugel binary runs")
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_str().unwrap().to_owned()
}

#[test]
fn renders_exr_and_png_and_probes() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write(dir.path(), "s.toml", GOOD);
    let out = dir.path().join("o.exr");
    let r = kugel(&["render", &scene, "-o", out.to_str().unwrap(), "--threads", "2"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(out.exists() && dir.path().join("o.png").exists());
    let summary = String::from_utf8_lossy(&r.stderr);
    assert!(
        summary.contains("pixels/s") && summary.contains("model extended"),
        "{summary}"
    );

    // The default path (a coordinator and one worker process) and the in-process path
    // give the same image; the summary line ends with its hash.
    let image_hash = |r: &std::process::Output| {
        let e = String::from_utf8_lossy(&r.stderr).to_string();
        e.rsplit("image ").next().unwrap().trim().to_owned()
    };
    let direct = dir.path().join("direct.exr");
    let d = kugel(&[
        "render",
        &scene,
        "-o",
        direct.to_str().unwrap(),
        "--in-process",
        "--no-png",
    ]);
    assert!(d.status.success(), "{}", String::from_utf8_lossy(&d.stderr));
    assert_eq!(image_hash(&r).len(), 64);
    assert_eq!(image_hash(&r), image_hash(&d));
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(&direct).unwrap(),
        "the EXR files are byte-identical"
    );

    let p = kugel(&["probe", &scene, "--pixel", "4", "3", "--accuracy", "reference"]);
    assert!(p.status.success(), "{}", String::from_utf8_lossy(&p.stderr));
    let v: serde_json::Value = serde_json::from_slice(&p.stdout).expect("probe prints JSON");
    let rgb = v["rgb"].as_array().unwrap();
    assert_eq!(rgb.len(), 3);
    assert!(rgb.iter().all(|c| c.as_f64().unwrap() > 0.0));
    assert!(v["alpha"].as_f64().unwrap() > 0.5);
    assert!(v["error_bound"].as_f64().unwrap() <= 1e-6);
    assert_eq!(v["effects"]["model"], "extended");

    let i = kugel(&["info", &scene]);
    let text = String::from_utf8_lossy(&i.stdout);
    assert!(
        i.status.success() && text.contains("particles  1") && text.contains("global"),
        "{text}"
    );
}

/// Each bad scene: (what to change in GOOD, a word the error must contain).
#[test]
fn bad_input_is_refused_clearly_with_no_output() {
    let cases: &[(&str, &str, &str)] = &[
        ("radius = 1.0", "radius = -1.0", "particle 0"),
        ("radius = 1.0", "radius = nan", "radius"),
        ("center = [0.0, 0.0, 0.0]", "center = [inf, 0.0, 0.0]", "center"),
        ("opacity = 0.6", "opacity = 1.5", "opacity"),
        ("opacity = 0.6", "", "opacity"),
        ("opacity = 0.6", "opacity = 0.6\nopactiy = 0.5", "opactiy"),
        ("intensity = [1.0, 0.9, 0.8]", "intensity = [1.0, nan, 0.8]", "light 0"),
        ("width = 8", "width = 0", "width"),
        ("kind = \"point\"", "kind = \"spot\"", "spot"),
        ("[camera]", "[camera]\nfov_y_deg = 200.0", "fov_y_deg"),
        (
            "[image]",
            "[image]\nsamples_per_axis = 2\nsamples_per_axis = 3",
            "samples_per_axis",
        ),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (from, to, needle) in cases {
        assert!(GOOD.contains(from), "test case {from:?} does not apply");
        let scene = write(dir.path(), "bad.toml", &GOOD.replacen(from, to, 1));
        let out = dir.path().join("bad.exr");
        let r = kugel(&["render", &scene, "-o", out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{to:?} was accepted");
        assert!(
            err.contains(needle) && err.contains("bad.toml"),
            "{to:?}: the error must name {needle:?} and the file: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            !out.exists() && !dir.path().join("bad.png").exists(),
            "{to:?} left an output file"
        );
    }
    let missing = kugel(&["render", "/nonexistent/scene.toml", "-o", "/tmp/never.exr"]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/scene.toml"));
    let scene = write(dir.path(), "ok.toml", GOOD);
    let outside = kugel(&["probe", &scene, "--pixel", "8", "0"]);
    assert!(!outside.status.success() && String::from_utf8_lossy(&outside.stderr).contains("outside"));
}
