"""The same scene from arrays, from TOML and through the CLI: the same image, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

import kugel

from conftest import EXAMPLES

OpenEXR = pytest.importorskip("OpenEXR", reason="OpenEXR reads the CLI's EXR (pip install OpenEXR)")

# examples/quickstart.toml, as arrays.
QUICKSTART = dict(
    width=320,
    height=240,
    samples_per_axis=2,
    background=(0.02, 0.02, 0.03),
    camera=kugel.Camera(eye=(0.0, 1.5, 9.0), look_at=(0, 0, 0), up=(0, 1, 0), fov_y_deg=35.0),
    lights=[
        kugel.Light.directional(direction=(-0.4, -1.0, -0.3), intensity=(1.0, 0.95, 0.9)),
        kugel.Light.point(position=(3.0, 2.5, 3.0), intensity=(0.9, 0.7, 1.0)),
    ],
    centers=np.array([[-1.1, 0.0, 0.0], [1.0, 0.2, -0.4], [0.0, 1.3, 0.6], [0.3, -1.2, 1.4]]),
    radii=np.array([1.3, 1.4, 0.8, 0.5]),
    colors=np.array([[0.9, 0.25, 0.2], [0.2, 0.5, 0.95], [0.95, 0.85, 0.3], [0.85, 0.85, 0.85]]),
    opacities=np.array([0.6, 0.45, 0.8, 1.0]),
)


def read_exr(path) -> np.ndarray:
    """The EXR's RGBA channels, (H, W, 4) float32."""
    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        if "RGBA" in channels:
            return np.asarray(channels["RGBA"].pixels, dtype=np.float32)
        return np.stack([np.asarray(channels[c].pixels, dtype=np.float32) for c in "RGBA"], axis=-1)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a.view(np.uint32), b.view(np.uint32))


@pytest.fixture(scope="module")
def quickstart_cli(cli_render, tmp_path_factory):
    """`kugel render examples/quickstart.toml` (the default, coordinator-and-worker path)."""
    out = tmp_path_factory.mktemp("cli") / "quickstart.exr"
    return cli_render(EXAMPLES / "quickstart.toml", out), out


@pytest.fixture(scope="module")
def quickstart_result():
    return kugel.render(kugel.Scene(**QUICKSTART))


def test_arrays_toml_and_cli_give_one_hash(quickstart_cli, quickstart_result):
    cli_hash, _ = quickstart_cli
    from_toml = kugel.render(kugel.Scene.from_toml(EXAMPLES / "quickstart.toml"))
    assert from_toml.image_hash == cli_hash
    assert quickstart_result.image_hash == cli_hash
    assert kugel.Scene(**QUICKSTART).content_hash() == kugel.Scene.from_toml(EXAMPLES / "quickstart.toml").content_hash()


def test_rgba_is_the_cli_exr_bit_for_bit(quickstart_cli, quickstart_result, tmp_path):
    _, exr = quickstart_cli
    r = quickstart_result
    assert r.rgba.shape == (240, 320, 4) and r.rgba.dtype == np.float32
    assert r.error_bound.shape == (240, 320) and r.error_bound.dtype == np.float64
    assert same_bits(r.rgba, read_exr(exr))
    # save() writes the same files the CLI writes, byte for byte.
    r.save(tmp_path / "py.exr")
    assert (tmp_path / "py.exr").read_bytes() == exr.read_bytes()
    assert (tmp_path / "py.png").read_bytes() == exr.with_suffix(".png").read_bytes()
    assert r._repr_png_() == exr.with_suffix(".png").read_bytes()


def test_result_reports_the_effects(quickstart_result):
    r = quickstart_result
    assert r.effects["model"] == "extended" and r.effects["lights"] == 2
    assert r.effects["global_shadows"] and r.effects["opaque_limit"]
    assert r.settings["accuracy"] == "default"
    assert r.seconds > 0 and 0 <= r.prepare_seconds <= r.seconds
    assert 0 < r.max_error_bound == pytest.approx(float(r.error_bound.max()))
    assert "320x240" in repr(r)


def _toml_scene(path, *, width, height, camera, lights, centers, radii, colors, opacities, render=""):
    """Write the scene as a scene file, floats as Python's repr (exact round trip)."""
    f = lambda v: "[" + ", ".join(repr(float(x)) for x in v) + "]"  # noqa: E731
    lines = [f"[image]\nwidth = {width}\nheight = {height}\n"]
    lines.append(
        f"[camera]\neye = {f(camera.eye)}\nlook_at = {f(camera.look_at)}\nup = {f(camera.up)}\n"
        f"fov_y_deg = {camera.fov_y_deg!r}\n"
    )
    for light in lights:
        key = "direction" if light.kind == "directional" else "position"
        lines.append(f'[[light]]\nkind = "{light.kind}"\n{key} = {f(light.vector)}\nintensity = {f(light.intensity)}\n')
    for c, r, k, o in zip(centers, radii, colors, opacities):
        lines.append(f"[[particle]]\ncenter = {f(c)}\nradius = {float(r)!r}\ncolor = {f(k)}\nopacity = {float(o)!r}\n")
    lines.append(render)
    path.write_text("\n".join(lines))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_random_arrays_match_the_cli(dtype, cli_render, tmp_path):
    rng = np.random.default_rng(7)
    n = 40
    args = dict(
        width=64,
        height=48,
        camera=kugel.Camera(eye=(0.3, 0.5, 8.0), look_at=(0, 0, 0), fov_y_deg=40),
        lights=[kugel.Light.directional(direction=(0.2, -1, -0.5)), kugel.Light.point(position=(2, 2, 2))],
        centers=rng.normal(size=(n, 3)).astype(dtype),
        radii=rng.uniform(0.1, 0.6, n).astype(dtype),
        colors=rng.uniform(0, 1, (n, 3)).astype(dtype),
        opacities=np.concatenate([[0.0, 1.0], rng.uniform(0, 1, n - 2)]).astype(dtype),
    )
    # Non-contiguous views are read in place, as contiguous arrays are.
    args["centers"] = np.asfortranarray(args["centers"])
    result = kugel.render(kugel.Scene(**args), accuracy="preview", front_k=3)
    _toml_scene(tmp_path / "s.toml", **args)
    cli_hash = cli_render(tmp_path / "s.toml", tmp_path / "s.exr", "--in-process", "--accuracy", "preview", "--front-k", 3)
    assert result.image_hash == cli_hash
    assert same_bits(result.rgba, read_exr(tmp_path / "s.exr"))


def test_scalars_and_one_colour_broadcast():
    n = 5
    centers = np.linspace(-1, 1, 3 * n).reshape(n, 3)
    a = kugel.Scene(width=8, height=8, centers=centers, radii=0.3, colors=(0.5, 0.2, 0.1), opacities=0.4)
    b = kugel.Scene(
        width=8,
        height=8,
        centers=centers,
        radii=np.full(n, 0.3),
        colors=np.tile([0.5, 0.2, 0.1], (n, 1)),
        opacities=np.full(n, 0.4),
        camera=a.camera,
    )
    assert a.content_hash() == b.content_hash()
    assert len(a) == n


def test_from_file_is_the_particles_table(cli_render, tmp_path):
    """Scene.from_file reads a particle file as a [[particles]] table does."""
    xyz = tmp_path / "water.xyz"
    xyz.write_text("3\nwater\nO 0.0 0.0 0.0\nH 0.757 0.586 0.0\nH -0.757 0.586 0.0\n")
    cam = kugel.Camera(eye=(0, 0, 12), look_at=(0, 0.3, 0))
    light = kugel.Light.directional(direction=(0, -1, -1))
    py = kugel.Scene.from_file(xyz, width=48, height=32, camera=cam, lights=[light], opacity=0.7, types={"H": {"radius": 0.9}})
    (tmp_path / "water.toml").write_text(
        "[image]\nwidth = 48\nheight = 32\n[camera]\neye = [0.0, 0.0, 12.0]\nlook_at = [0.0, 0.3, 0.0]\n"
        '[[light]]\nkind = "directional"\ndirection = [0.0, -1.0, -1.0]\n'
        '[[particles]]\nfile = "water.xyz"\nopacity = 0.7\n[particles.types.H]\nradius = 0.9\n'
    )
    assert py.content_hash() == kugel.Scene.from_toml(tmp_path / "water.toml").content_hash()
    assert kugel.render(py).image_hash == cli_render(tmp_path / "water.toml", tmp_path / "w.exr")
    # Without a camera one is fitted to the particles.
    fitted = kugel.Scene.from_file(xyz, opacity=0.7)
    assert len(fitted) == 3 and fitted.camera.look_at[2] == 0.0 and fitted.camera.eye[2] > 0


def test_threads_and_workers_do_not_change_pixels(kugel_bin, quickstart_result):
    scene = kugel.Scene(**QUICKSTART)
    assert kugel.render(scene, threads=1).image_hash == quickstart_result.image_hash
    # Built in Python: written for the workers as a scene file and a CSV of its particles.
    assert kugel.render(scene, workers=2, threads=1).image_hash == quickstart_result.image_hash
    # Read from a scene file: rendered from that file, as `kugel render --workers 1` does.
    from_toml = kugel.Scene.from_toml(EXAMPLES / "quickstart.toml")
    assert kugel.render(from_toml, workers=1).image_hash == quickstart_result.image_hash
    assert kugel.render(scene, tile_size=7, bvh="fastest").image_hash == quickstart_result.image_hash
