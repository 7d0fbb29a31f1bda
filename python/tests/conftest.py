"""Shared helpers: the repository's paths and the `kugel` command built from it.

The CLI is `$KUGEL_BIN`, else `target/release/kugel` of the workspace (what
`cargo build --release` or `scripts/test` builds); `render(workers=N)` finds
`kugel-worker` through `$KUGEL_WORKER_BIN`, set here from the same folder.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
_BIN_DIR = ROOT / "target" / "release"


def _binary(env: str, name: str) -> Path:
    path = Path(os.environ.get(env) or _BIN_DIR / name)
    if not path.is_file():
        pytest.fail(
            f"{path} is missing: build it with `cargo build --release -p kugel-coordinator "
            f"-p kugel-worker`, or set {env}",
            pytrace=False,
        )
    return path


@pytest.fixture(scope="session")
def kugel_bin() -> Path:
    worker = _binary("KUGEL_WORKER_BIN", "kugel-worker")
    os.environ.setdefault("KUGEL_WORKER_BIN", str(worker))
    return _binary("KUGEL_BIN", "kugel")


@pytest.fixture(scope="session")
def cli(kugel_bin):
    """Run `kugel ARGS...`; returns (stdout, stderr), failing the test on a non-zero exit."""

    def run(*args: object) -> tuple:
        p = subprocess.run(
            [str(kugel_bin), *map(str, args)],
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "RUST_LOG": "warn"},
        )
        assert p.returncode == 0, f"kugel {' '.join(map(str, args))} failed:\n{p.stderr}"
        return p.stdout, p.stderr

    return run


@pytest.fixture(scope="session")
def cli_render(cli):
    """`kugel render SCENE -o OUT.exr [options]`: the image hash it prints."""

    def render(scene: Path, out: Path, *options: object) -> str:
        _, err = cli("render", scene, "-o", out, *options)
        m = re.search(r"image ([0-9a-f]{64})\s*$", err)
        assert m, f"no image hash in kugel render's output:\n{err}"
        return m.group(1)

    return render


@pytest.fixture(scope="session")
def cli_probe(cli):
    """`kugel probe SCENE --pixel X Y [options]`: its JSON record."""

    def probe(scene: Path, x: int, y: int, *options: object) -> dict:
        out, _ = cli("probe", scene, "--pixel", x, y, *options)
        return json.loads(out)

    return probe
