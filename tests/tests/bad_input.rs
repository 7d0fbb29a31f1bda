//! Bad input through the `kugel` command: each case fails at once with an error that
//! names what to fix (never a panic, a hang, or a render whose result is then lost), or,
//! where the input is legal but suspicious, renders and warns.

use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use crate::distributed::{bins, tiny_scene, TOKEN};

/// Run `kugel args` in `dir`, killed after a minute (a hang fails the test).
fn kugel(dir: &Path, args: &[&str]) -> Output {
    let mut child = Command::new(&bins().0)
        .args(args)
        .current_dir(dir)
        .env("KUGEL_WORKER_BIN", &bins().1)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(60) {
            child.kill().unwrap();
            panic!("kugel {args:?} hung");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

/// The command failed cleanly (exit 1, no panic) with a message containing `want`.
fn fails_with(out: &Output, want: &str) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "expected a clean failure: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains(want), "expected {want:?} in: {err}");
    assert!(!err.contains("rendered "), "it rendered before failing: {err}");
    err
}

#[test]
fn outputs_that_cannot_be_written_are_refused_before_the_render() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = tiny_scene(d, 0.0);
    let scene = scene.to_str().unwrap();
    std::fs::create_dir(d.join("folder.exr")).unwrap();
    for mode in [&["--in-process"][..], &[]] {
        let run = |extra: &[&str]| {
            let mut args = vec!["render", scene];
            args.extend_from_slice(mode);
            args.extend_from_slice(extra);
            kugel(d, &args)
        };
        fails_with(&run(&["-o", "folder.exr"]), "folder.exr is a folder");
        fails_with(&run(&["-o", "/dev/null"]), "not an ordinary file");
        fails_with(&run(&["-o", "x.exr", "--png", "folder.exr"]), "folder.exr is a folder");
        fails_with(&run(&["-o", "x.exr", "--png", "none/x.png"]), "does not exist");
        assert!(
            !d.join("x.exr").exists(),
            "nothing is written when a later output is bad"
        );
    }
    // The coordinator refuses before it listens.
    fails_with(
        &kugel(d, &["serve", scene, "-o", "folder.exr", "--listen", "127.0.0.1:0"]),
        "is a folder",
    );
}

#[test]
fn scenes_the_machine_cannot_hold_are_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let text = std::fs::read_to_string(tiny_scene(d, 0.0)).unwrap();
    // An image of 10^10 pixels, 372 GiB, in process as through workers.
    let huge = text
        .replace("width = 64", "width = 100000")
        .replace("height = 48", "height = 100000");
    std::fs::write(d.join("huge.toml"), huge).unwrap();
    for mode in ["--in-process", "--no-png"] {
        fails_with(&kugel(d, &["render", "huge.toml", mode, "-o", "h.exr"]), "GiB");
    }
    // Frame and particle counts past what any list can hold.
    let still = "look_at = [0.0, 0.0, 0.0]\nfov_y_deg = 35.0\n";
    assert!(text.contains(still));
    let orbit = text.replace(
        still,
        "fov_y_deg = 35.0\n[camera.orbit]\ncenter = [0.0, 0.0, 0.0]\nradius = 9.0\ndegrees_per_frame = 10.0\n",
    );
    std::fs::write(d.join("orbit.toml"), orbit).unwrap();
    for frames in ["0..18446744073709551615", "0..4294967296", "5..18446744073709551615:2"] {
        let args = [
            "render",
            "orbit.toml",
            "--in-process",
            "--frames",
            frames,
            "-o",
            "f_#.exr",
        ];
        fails_with(&kugel(d, &args), "frames is too many");
    }
    let args = [
        "bench",
        "scene",
        "mixed",
        "--count",
        "18446744073709551615",
        "--particles",
        "m.csv",
    ];
    fails_with(&kugel(d, &args), "32 bits");
}

#[test]
fn particle_files_that_are_not_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let text = "[image]\nwidth = 8\nheight = 8\n[camera]\neye = [0.0, 0.0, 5.0]\nlook_at = [0.0, 0.0, 0.0]\n[[particles]]\nfile = \"p.csv\"\nradius = 0.5\n";
    std::fs::write(d.join("s.toml"), text).unwrap();
    std::fs::create_dir(d.join("p.csv")).unwrap();
    for mode in ["--in-process", "--no-png"] {
        fails_with(&kugel(d, &["render", "s.toml", mode, "-o", "o.exr"]), "is a folder");
    }
    std::fs::remove_dir(d.join("p.csv")).unwrap();
    // A FIFO would block the open until some writer came.
    #[cfg(unix)]
    {
        let made = Command::new("mkfifo").arg(d.join("p.csv")).status();
        if made.is_ok_and(|s| s.success()) {
            for mode in ["--in-process", "--no-png"] {
                fails_with(
                    &kugel(d, &["render", "s.toml", mode, "-o", "o.exr"]),
                    "not an ordinary file",
                );
            }
            std::fs::remove_file(d.join("p.csv")).unwrap();
        }
    }
    // An empty file is legal (no particles) but says so.
    std::fs::write(d.join("p.csv"), "x,y,z\n").unwrap();
    for mode in ["--in-process", "--no-png"] {
        let out = kugel(d, &["render", "s.toml", mode, "-o", "o.exr"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        assert!(err.contains("warning: the scene has no visible particle"), "{err}");
    }
}

#[test]
fn values_out_of_range_name_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let text = std::fs::read_to_string(tiny_scene(d, 0.0)).unwrap();
    for (from, to, want) in [
        (
            "eye = [0.0, 1.5, 9.0]",
            "eye = [0.0, 1.5, 9.0, 1.0]",
            "exactly three numbers",
        ),
        (
            "color = [0.9, 0.25, 0.2]",
            "color = [0.9, 0.25, 0.2, 0.5]",
            "exactly three numbers",
        ),
        (
            "intensity = [1.0, 0.95, 0.9]",
            "intensity = [1e308, 0.95, 0.9]",
            "too large",
        ),
        (
            "background = [0.02, 0.02, 0.03]",
            "background = [0.02, 1e31, 0.03]",
            "too large",
        ),
    ] {
        assert!(text.contains(from), "{from}");
        std::fs::write(d.join("b.toml"), text.replace(from, to)).unwrap();
        fails_with(&kugel(d, &["render", "b.toml", "--in-process", "-o", "b.exr"]), want);
    }
    let scene = tiny_scene(d, 0.0);
    let scene = scene.to_str().unwrap();
    for (args, want) in [
        (
            vec!["render", scene, "--in-process", "--threads", "100000", "-o", "t.exr"],
            "at most 1024",
        ),
        (
            vec!["render", scene, "--workers", "100000", "-o", "t.exr"],
            "at most 256",
        ),
        (
            vec!["render", scene, "--threads", "5000", "-o", "t.exr"],
            "at most 1024",
        ),
        (vec!["bench", "primary", scene, "--samples-per-axis", "0"], "1..=64"),
        (vec!["bench", "primary", scene, "--samples-per-axis", "1000"], "1..=64"),
        (vec!["bench", "accuracy", scene, "--tolerances", "nan"], "--tolerances"),
        (vec!["bench", "accuracy", scene, "--riemann", "0"], "--riemann"),
        (
            vec!["bench", "accuracy", scene, "--reference-tolerance", "0"],
            "--reference-tolerance",
        ),
        (
            vec!["bench", "accuracy", scene, "--target-error", "nan"],
            "--target-error",
        ),
    ] {
        fails_with(&kugel(d, &args), want);
    }
    // A worker started with no thread to render on, or a million.
    for t in ["0", "1000000"] {
        let out = Command::new(&bins().1)
            .args(["--connect", "127.0.0.1:9", "--threads", t])
            .env("KUGEL_TOKEN", TOKEN)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(err.contains("a worker renders with 1 to 1024 threads"), "{err}");
    }
}
