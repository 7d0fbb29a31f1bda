"""probe equals `kugel probe`; the GIL is released while rendering; Ctrl-C stops a render."""

from __future__ import annotations

import _thread
import threading
import time

import numpy as np
import pytest

import kugel

from conftest import EXAMPLES


def without_seconds(record: dict) -> dict:
    return {k: v for k, v in record.items() if k != "seconds"}


@pytest.mark.parametrize("pixel, options", [((160, 120), {}), ((150, 100), {"accuracy": "reference"}), ((3, 5), {"front_k": 1})])
def test_probe_is_the_cli_record(cli_probe, pixel, options):
    scene = kugel.Scene.from_toml(EXAMPLES / "quickstart.toml")
    flags = [x for k, v in options.items() for x in (f"--{k.replace('_', '-')}", v)]
    cli = cli_probe(EXAMPLES / "quickstart.toml", *pixel, *flags)
    py = kugel.probe(scene, *pixel, **options)
    assert set(py) == set(cli)
    assert without_seconds(py) == without_seconds(cli)


def test_probe_agrees_with_the_rendered_pixel():
    scene = kugel.Scene.from_toml(EXAMPLES / "quickstart.toml")
    r = kugel.render(scene, accuracy="preview")
    p = kugel.probe(scene, 200, 90, accuracy="preview")
    assert np.array_equal(r.rgba[90, 200, :3], np.float32(p["rgb"]))
    assert r.rgba[90, 200, 3] == np.float32(p["alpha"])
    # The stored bound is the probe's f64 bound plus the f32 rounding of the colour,
    # rounded up to an f32 whose lowest bit says whether it is estimated (docs/MODEL.md §9.6).
    e = p["error_bound"] + sum(abs(c - float(np.float32(c))) for c in p["rgb"])
    e *= 1.0 + 8.0 * np.finfo(np.float64).eps
    f = np.float32(e)
    if float(f) < e:
        f = np.nextafter(f, np.float32(np.inf))
    if bool(f.view(np.uint32) & 1) != (p["bound"] == "estimated"):
        f = np.nextafter(f, np.float32(np.inf))
    assert r.error_bound[90, 200] == float(f)
    assert r.error_bound[90, 200] >= p["error_bound"]


def heavy_scene(size, n=300):
    """Seconds of work: many overlapping spheres under two lights at reference accuracy."""
    rng = np.random.default_rng(3)
    return kugel.Scene(
        width=size,
        height=size,
        camera=kugel.Camera(eye=(0, 0, 9), look_at=(0, 0, 0)),
        lights=[kugel.Light.directional(direction=(0.3, -1, -0.4)), kugel.Light.point(position=(1, 2, 3))],
        centers=rng.normal(scale=1.2, size=(n, 3)),
        radii=rng.uniform(0.1, 0.4, n),
        colors=rng.uniform(0, 1, (n, 3)),
        opacities=rng.uniform(0.05, 0.6, n),
    )


def test_the_gil_is_released_while_rendering():
    scene = heavy_scene(160)  # some 0.9 s on 2 cores (96 took 0.31 s: too near the bound below)
    ticks = []
    done = threading.Event()

    def tick():
        while not done.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.005)

    t = threading.Thread(target=tick)
    t.start()
    try:
        t0 = time.perf_counter()
        r = kugel.render(scene)
        t1 = time.perf_counter()
    finally:
        done.set()
        t.join()
    during = [x for x in ticks if t0 < x < t1]
    # A Python thread kept running the whole time the render took.
    assert r.seconds > 0.2
    assert len(during) > 0.5 * (t1 - t0) / 0.005 * 0.5


def test_ctrl_c_stops_a_render_and_the_scene_stays_usable():
    scene = heavy_scene(200, n=400)
    kugel.probe(scene, 0, 0)  # prepare the scene first: the interrupt falls in the render
    timer = threading.Timer(0.5, _thread.interrupt_main)
    t0 = time.perf_counter()
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        kugel.render(scene, accuracy="reference")
    stopped = time.perf_counter() - t0
    timer.cancel()
    # The whole render takes some 15 s on 2 cores; a tile about 0.1 s.
    assert stopped < 3.0, f"the render took {stopped:.1f} s to stop"
    assert kugel.probe(scene, 100, 100, accuracy="preview")["pixel"] == [100, 100]


def test_ctrl_c_during_the_preparation_returns_at_once():
    """The BVH build cannot stop half-way; the interrupt is raised without waiting for it.

    The interrupt is looked for every 50 ms, so the preparation must last well beyond the
    0.05 s at which it comes plus one look: 2M spheres take some 0.6 s on 2 cores (400,000
    took 0.09 s, and a preparation that ends before the look is kept, rightly, and raced
    this test)."""
    rng = np.random.default_rng(5)
    n = 2_000_000
    scene = kugel.Scene(width=8, height=8, centers=rng.uniform(-1, 1, (n, 3)), radii=0.003, opacities=0.5)
    timer = threading.Timer(0.05, _thread.interrupt_main)
    t0 = time.perf_counter()
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        kugel.render(scene)
    stopped = time.perf_counter() - t0
    timer.cancel()
    r = kugel.render(scene)
    assert r.prepare_seconds > 0
    assert stopped < r.prepare_seconds, f"stopped after {stopped:.2f} s, the preparation takes {r.prepare_seconds:.2f} s"
