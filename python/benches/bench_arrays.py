"""From numpy arrays to an image: the time spent outside the renderer, and the render time
against `kugel render --in-process` on the same scene, measured side by side in one run.

    python python/benches/bench_arrays.py [--count 1000000] [--size 480x270] [--reps 2] [--threads N]

The scene is `kugel bench scene perf` (docs/PERFORMANCE.md): its particles are read from
the CSV it writes into numpy arrays (not timed: that is the user's data), then

- `Scene(...)`: conversion and validation of the arrays (timed, `--reps` times);
- `render(scene)` on a fresh scene, so that its preparation (spheres, BVH, light grids) is
  included as in the CLI's "rendered in" figure: `result.seconds` is the renderer's time,
  the rest of the call's wall time (settings, threads, the image to numpy, the hash) is
  outside it;
- `kugel render perf.toml --in-process`, alternating with the Python renders; its
  "rendered ... in X s" figure.

The image hashes must agree (the script fails otherwise).
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

import kugel

ROOT = Path(__file__).resolve().parents[2]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=1_000_000)
    ap.add_argument("--size", default="480x270")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="rendering threads for both (default: all cores)")
    ap.add_argument("--kugel", type=Path, default=ROOT / "target" / "release" / "kugel")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="kugel-bench-"))
    csv, toml_path = tmp / "perf.csv", tmp / "perf.toml"
    toml_text = subprocess.run(
        [args.kugel, "bench", "scene", "perf", "--count", str(args.count), "--size", args.size, "--particles", csv],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    toml_path.write_text(toml_text)
    spec = tomllib.loads(toml_text)
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    arrays = dict(
        centers=np.ascontiguousarray(data[:, 0:3]),
        radii=np.ascontiguousarray(data[:, 3]),
        colors=np.ascontiguousarray(data[:, 4:7]),
        opacities=np.ascontiguousarray(data[:, 7]),
    )
    del data
    im, cam = spec["image"], spec["camera"]
    lights = [
        kugel.Light.directional(l["direction"], l["intensity"])
        if l["kind"] == "directional"
        else kugel.Light.point(l["position"], l["intensity"])
        for l in spec.get("light", [])
    ]
    header = dict(
        width=im["width"],
        height=im["height"],
        samples_per_axis=im["samples_per_axis"],
        background=im["background"],
        camera=kugel.Camera(eye=cam["eye"], look_at=cam["look_at"], up=cam["up"], fov_y_deg=cam["fov_y_deg"]),
        lights=lights,
    )

    def scene():
        t0 = time.perf_counter()
        s = kugel.Scene(**header, **arrays)
        return s, time.perf_counter() - t0

    convert = [scene()[1] for _ in range(max(args.reps, 3))]
    print(f"{args.count} particles, {args.size}, {len(lights)} light(s); kugel {kugel.RENDERER_VERSION}")
    print(f"Scene(...) from arrays (conversion + validation): {', '.join(f'{t:.3f}' for t in convert)} s")

    cli_times, py_times, outside, hashes = [], [], [], set()
    for rep in range(args.reps):
        err = subprocess.run(
            [args.kugel, "render", toml_path, "-o", tmp / "cli.exr", "--in-process", "--no-png"]
            + ([] if args.threads is None else ["--threads", str(args.threads)]),
            check=True,
            capture_output=True,
            text=True,
        ).stderr
        m = re.search(r"rendered \S+ in ([0-9.]+) s \(in process; load ([0-9.]+) s.*image ([0-9a-f]{64})", err)
        assert m, err
        cli_times.append(float(m.group(1)))
        hashes.add(m.group(3))
        s, t_scene = scene()
        t0 = time.perf_counter()
        r = kugel.render(s, threads=args.threads)
        wall = time.perf_counter() - t0
        py_times.append(r.seconds)
        outside.append((t_scene, wall - r.seconds))
        hashes.add(r.image_hash)
        print(
            f"rep {rep}: CLI rendered in {cli_times[-1]:.2f} s (its CSV load {float(m.group(2)):.2f} s); "
            f"Python rendered in {r.seconds:.2f} s (prepare {r.prepare_seconds:.2f} s), outside the renderer "
            f"{t_scene:.3f} s Scene(...) + {wall - r.seconds:.3f} s render call = {t_scene + wall - r.seconds:.3f} s"
        )
        del s, r
    ratios = [p / c for p, c in zip(py_times, cli_times)]
    print(
        f"median render: Python {statistics.median(py_times):.2f} s, CLI {statistics.median(cli_times):.2f} s; "
        f"Python/CLI per rep {', '.join(f'{x:.3f}' for x in ratios)} (median {statistics.median(ratios):.3f}); "
        f"outside the renderer at most {max(a + b for a, b in outside):.3f} s"
    )
    if len(hashes) != 1:
        print(f"image hashes differ: {sorted(hashes)}", file=sys.stderr)
        return 1
    print(f"one image hash: {hashes.pop()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
