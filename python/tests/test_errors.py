"""Bad input raises an error that names the argument and the particle index."""

from __future__ import annotations

import os

import numpy as np
import pytest

import kugel

from conftest import EXAMPLES

N = 6


def good(**over):
    args = dict(
        width=16,
        height=12,
        camera=kugel.Camera(eye=(0, 0, 10), look_at=(0, 0, 0)),
        centers=np.zeros((N, 3)),
        radii=np.full(N, 0.5),
        colors=np.full((N, 3), 0.5),
        opacities=np.full(N, 0.5),
    )
    args.update(over)
    return args


def with_value(name, index, value, shape=None):
    a = good()[name].copy()
    a[index] = value
    return {name: a}


@pytest.mark.parametrize(
    "over, pattern",
    [
        (with_value("centers", (3, 1), np.nan), r"centers\[3\] \(particle 3\) must be finite"),
        (with_value("centers", (0, 2), np.inf), r"centers\[0\] \(particle 0\) must be finite"),
        (with_value("radii", 4, -1.0), r"radii\[4\] \(particle 4\) must be finite and > 0, got -1"),
        (with_value("radii", 2, 0.0), r"radii\[2\] \(particle 2\) must be finite and > 0"),
        (with_value("radii", 1, np.nan), r"radii\[1\] \(particle 1\) must be finite and > 0"),
        ({"radii": -0.5}, r"^radii must be finite and > 0, got -0.5"),
        (with_value("colors", (5, 0), -0.1), r"colors\[5\] \(particle 5\) must be finite and >= 0"),
        (with_value("colors", (2, 2), np.nan), r"colors\[2\] \(particle 2\) must be finite and >= 0"),
        (with_value("opacities", 3, 1.5), r"opacities\[3\] \(particle 3\) must be in \[0, 1\], got 1.5"),
        (with_value("opacities", 0, np.nan), r"opacities\[0\] \(particle 0\) must be in \[0, 1\]"),
        ({"opacities": -0.1}, r"^opacities must be in \[0, 1\]"),
        (with_value("centers", (1, 0), 1e300), r"particle 1: center .* outside the representable range"),
        ({"radii": 1e-300}, r"particle 0: radius .* outside the representable range"),
        (with_value("colors", (2, 1), 1e308), r"particle 2: color .* too large"),
        ({"radii": np.full(N - 1, 0.5)}, r"radii has 5 entries but centers has 6 particles"),
        ({"colors": np.full((N + 2, 3), 0.5)}, r"colors has 8 entries but centers has 6 particles"),
        ({"opacities": np.full(2, 0.5)}, r"opacities has 2 entries but centers has 6 particles"),
        ({"centers": np.zeros((N, 3), dtype=np.int64)}, r"centers must be a float64 or float32 array, got dtype int64"),
        ({"radii": np.ones(N, dtype=np.int32)}, r"radii must be a float64 or float32 array, got dtype int32"),
        ({"colors": np.ones((N, 3), dtype=np.complex128)}, r"colors must be a float64 or float32 array"),
        ({"opacities": np.ones(N, dtype=object)}, r"opacities must be a float64 or float32 array"),
        ({"centers": np.zeros((N, 2))}, r"centers must have shape \(N, 3\), got \[6, 2\]"),
        ({"centers": np.zeros(3)}, r"centers must have shape \(N, 3\), got \[3\]"),
        ({"radii": np.ones((N, 1))}, r"radii must have shape \(N,\) or be a scalar"),
        ({"radii": "big"}, r"radii must be numbers or a float array"),
        ({"width": 0}, r"width must be >= 1"),
        ({"height": 2.5}, r"height must be an integer"),
        ({"samples_per_axis": 65}, r"samples_per_axis must be in 1..=64"),
        ({"background": (0, -1, 0)}, r"background must be finite and >= 0"),
        ({"camera": kugel.Camera(eye=(0, 0, 10), look_at=(0, 0, 0), fov_y_deg=200)}, r"fov_y_deg must be in \(0, 180\)"),
        ({"camera": kugel.Camera(eye=(0, 0, 0), look_at=(0, 0, 0))}, r"look_at must differ from eye"),
        ({"camera": kugel.Camera(eye=(0, 0, 10), look_at=(0, 0, 0), up=(0, 0, 1))}, r"up .* must be non-zero and not parallel"),
        ({"camera": "front"}, r"camera must be a kugel.Camera"),
        ({"lights": [kugel.Light.directional(direction=(0, 0, 0))]}, r"light 0 .*direction must be finite and non-zero"),
        ({"lights": [kugel.Light.point(position=(0, 0, 0)), kugel.Light.point(position=(1, 1, 1), intensity=(1, -1, 1))]}, r"light 1 .*intensity must be finite and >= 0"),
        ({"lights": [(0, 1, 0)]}, r"lights\[0\] must be a kugel.Light"),
    ],
)
def test_bad_scene_input_is_a_value_error(over, pattern):
    with pytest.raises(ValueError, match=pattern):
        kugel.Scene(**good(**over))


@pytest.mark.parametrize(
    "make, pattern",
    [
        (lambda: kugel.Camera(eye=(0, np.nan, 1), look_at=(0, 0, 0)), r"camera eye must be finite"),
        (lambda: kugel.Camera(eye=(0, 1), look_at=(0, 0, 0)), r"camera eye must be three numbers"),
        (lambda: kugel.Camera(eye=(0, 0, 1), look_at=(0, 0, 0), projection="fisheye"), r"projection must be"),
        (lambda: kugel.Camera(eye=(0, 0, 1), look_at=(0, 0, 0), projection="orthographic"), r"needs view_height"),
        (lambda: kugel.Light.point(position=(0, 0, "x")), r"light position must be three numbers"),
    ],
)
def test_bad_camera_or_light_is_a_value_error(make, pattern):
    with pytest.raises(ValueError, match=pattern):
        make()


def test_orthographic_view_height_is_checked():
    cam = kugel.Camera(eye=(0, 0, 1), look_at=(0, 0, 0), projection="orthographic", view_height=-2)
    with pytest.raises(ValueError, match=r"view_height must be finite and > 0"):
        kugel.Scene(**good(camera=cam))


@pytest.mark.parametrize(
    "options, pattern",
    [
        ({"accuracy": "best"}, r"accuracy must be preview, default or reference"),
        ({"front_k": -1}, r"front_k must be \"all\" or an integer >= 0, got -1"),
        ({"front_k": "some"}, r"front_k must be \"all\" or an integer >= 0"),
        ({"quadrature": "simpson"}, r"quadrature must be auto, adaptive, gauss or riemann"),
        ({"quadrature_nodes": 0}, r"quadrature_nodes must be in 1..=1024"),
        ({"tolerance": 2.0}, r"tolerance must be in \[1e-12, 1\)"),
        ({"bvh": "best"}, r"bvh must be fastest, very-fast, fast, medium or slow, got \"best\""),
        ({"threads": 0}, r"threads must be at least 1"),
        ({"workers": 0}, r"workers must be at least 1"),
        ({"tile_size": 0}, r"tile_size must be at least 1"),
    ],
)
def test_bad_render_options_are_value_errors(options, pattern):
    scene = kugel.Scene(**good())
    with pytest.raises(ValueError, match=pattern):
        kugel.render(scene, **options)


def test_probe_outside_the_image_and_bad_scene():
    scene = kugel.Scene(**good())
    with pytest.raises(ValueError, match=r"pixel \(16, 0\) is outside the 16x12 image"):
        kugel.probe(scene, 16, 0)
    with pytest.raises(ValueError, match=r"pixel \(0, -1\) is outside"):
        kugel.probe(scene, 0, -1)
    with pytest.raises(ValueError, match=r"x must be an integer"):
        kugel.probe(scene, 1.5, 0)
    with pytest.raises(ValueError, match=r"scene must be a kugel.Scene"):
        kugel.render("examples/quickstart.toml")


def test_scene_files_report_file_and_field(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nowhere.toml"):
        kugel.Scene.from_toml(tmp_path / "nowhere.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[image]\nwidth = 4\nheight = 4\n[camera]\neye = [0.0, 0.0, 5.0]\nlook_at = [0.0, 0.0, 0.0]\n"
        "[[particle]]\ncenter = [0.0, 0.0, 0.0]\nradius = -1.0\ncolor = [1.0, 1.0, 1.0]\nopacity = 0.5\n"
    )
    with pytest.raises(ValueError, match=r"bad.toml: particle 0 .*radius must be finite and > 0"):
        kugel.Scene.from_toml(bad)
    with pytest.raises(FileNotFoundError, match=r"missing.xyz"):
        kugel.Scene.from_file(tmp_path / "missing.xyz", radius=1.0)
    with pytest.raises(ValueError, match=r"frame must be an integer >= 0"):
        kugel.Scene.from_file(EXAMPLES / "quickstart.toml", frame=-1)


def test_save_into_a_missing_folder_writes_nothing(tmp_path):
    r = kugel.render(kugel.Scene(**good()))
    with pytest.raises(FileNotFoundError, match=r"does not exist"):
        r.save(tmp_path / "no" / "such" / "out.exr")
    assert list(tmp_path.iterdir()) == []


def test_save_over_a_folder_or_a_device_is_refused(tmp_path):
    r = kugel.render(kugel.Scene(**good()))
    (tmp_path / "out.exr").mkdir()
    with pytest.raises(IsADirectoryError, match=r"is a folder"):
        r.save(tmp_path / "out.exr")
    if os.path.exists("/dev/null"):
        with pytest.raises(OSError, match=r"not an ordinary file"):
            r.save("/dev/null")
    assert [p.name for p in tmp_path.iterdir()] == ["out.exr"]


def test_render_limits_are_named_before_anything_runs():
    with pytest.raises(ValueError, match=r"100000 x 100000 needs .* GiB"):
        kugel.render(kugel.Scene(**good(width=100000, height=100000)))
    with pytest.raises(ValueError, match=r"threads=1099511627776: at most 1024"):
        kugel.render(kugel.Scene(**good()), threads=2**40)
    with pytest.raises(ValueError, match=r"workers=1000000: at most 256"):
        kugel.render(kugel.Scene(**good()), workers=10**6)


def test_save_checks_both_paths_before_writing_either(tmp_path):
    r = kugel.render(kugel.Scene(**good()))
    with pytest.raises(FileNotFoundError, match=r"does not exist"):
        r.save(tmp_path / "a.exr", png=tmp_path / "nope" / "a.png")
    with pytest.raises(ValueError, match=r"both be written to"):
        r.save(tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"both be written to"):
        r.save(tmp_path / "x.exr", png=tmp_path / "x.exr")
    assert list(tmp_path.iterdir()) == []
    r.save(tmp_path / "x.exr")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.exr", "x.png"]
