"""Kugel from Python: numpy arrays in, the exact image and its error bounds out.

Kugel renders particle data as spheres of glowing, absorbing gas (the emission-absorption
model), exactly where a closed form exists and by quadrature with an honest error bound
where it does not. The renderer runs in Rust with the GIL released; these are the same
functions ``kugel render`` and ``kugel probe`` call, so a scene gives the same pixels and
the same image hash from Python as from the command line.

Example::

    import numpy as np, kugel
    xyz = np.random.default_rng(1).normal(size=(1000, 3))
    scene = kugel.Scene(
        width=640, height=480,
        camera=kugel.Camera(eye=(0, 0, 12), look_at=(0, 0, 0)),
        lights=[kugel.Light.directional(direction=(0, -1, -1))],
        centers=xyz, radii=0.2, colors=(0.9, 0.5, 0.2), opacities=0.5,
    )
    result = kugel.render(scene)
    result.rgba            # (480, 640, 4) float32
    result.save("out.exr")  # and out.png beside it

See docs/PYTHON.md in the repository for the whole interface.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import _kugel

__all__ = ["Camera", "Light", "Scene", "Result", "render", "probe", "RENDERER_VERSION"]

#: The renderer's version (the Rust crates'), recorded in distributed renders' manifests.
RENDERER_VERSION: str = _kugel.RENDERER_VERSION

Vec3 = Tuple[float, float, float]
PathLike = Union[str, "os.PathLike[str]"]


def _vec3(name: str, value: Any) -> Vec3:
    """Three finite floats, or a ValueError naming ``name``."""
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three numbers [x, y, z], got {value!r}") from None
    if len(v) != 3:
        raise ValueError(f"{name} must be three numbers [x, y, z], got {len(v)}: {value!r}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name} must be finite, got {list(v)}")
    return v  # type: ignore[return-value]


@dataclass(frozen=True)
class Camera:
    """The camera (the scene file's ``[camera]`` table, MODEL.md §7).

    Args:
        eye: camera position, world units.
        look_at: a point the camera looks at; not ``eye``.
        up: default ``(0, 1, 0)``; must not be parallel to ``look_at - eye``.
        fov_y_deg: perspective only: vertical field of view in degrees, in (0, 180);
            default 30.
        projection: ``"perspective"`` (default) or ``"orthographic"``.
        view_height: orthographic only, and required there: the world-space height of
            the image, > 0.
    """

    eye: Vec3
    look_at: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)
    fov_y_deg: float = 30.0
    projection: str = "perspective"
    view_height: Optional[float] = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "eye", _vec3("camera eye", self.eye))
        object.__setattr__(self, "look_at", _vec3("camera look_at", self.look_at))
        object.__setattr__(self, "up", _vec3("camera up", self.up))
        object.__setattr__(self, "fov_y_deg", float(self.fov_y_deg))
        if self.projection not in ("perspective", "orthographic"):
            raise ValueError(
                f'camera projection must be "perspective" or "orthographic", got {self.projection!r}'
            )
        if self.view_height is not None:
            object.__setattr__(self, "view_height", float(self.view_height))
        elif self.projection == "orthographic":
            raise ValueError('camera projection="orthographic" needs view_height (world-space image height)')


@dataclass(frozen=True)
class Light:
    """A light (the scene file's ``[[light]]`` table, MODEL.md §3); no distance fall-off.

    Build one with :meth:`Light.directional` or :meth:`Light.point`.
    """

    kind: str
    vector: Vec3
    intensity: Vec3 = (1.0, 1.0, 1.0)

    @staticmethod
    def directional(direction: Sequence[float], intensity: Sequence[float] = (1.0, 1.0, 1.0)) -> "Light":
        """Light from infinitely far away travelling along ``direction`` (so ``(0, -1, 0)``
        shines downwards; normalised), of linear-RGB intensity ``E >= 0``."""
        return Light("directional", _vec3("light direction", direction), _vec3("light intensity", intensity))

    @staticmethod
    def point(position: Sequence[float], intensity: Sequence[float] = (1.0, 1.0, 1.0)) -> "Light":
        """Light from one point (which may lie inside a particle), equally in all
        directions, of linear-RGB intensity ``E >= 0``."""
        return Light("point", _vec3("light position", position), _vec3("light intensity", intensity))

    def _core(self) -> Tuple[str, Vec3, Vec3]:
        return (self.kind, self.vector, self.intensity)


def _lights(lights: Optional[Sequence[Light]]) -> list:
    out = []
    for j, light in enumerate(lights or ()):
        if not isinstance(light, Light):
            raise ValueError(
                f"lights[{j}] must be a kugel.Light (Light.directional or Light.point), got {type(light).__name__}"
            )
        out.append(light._core())
    return out


def _image(width: int, height: int, samples_per_axis: int, background: Sequence[float]) -> dict:
    for name, v in (("width", width), ("height", height), ("samples_per_axis", samples_per_axis)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an integer, got {v!r}")
        if v < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")
    return {
        "width": int(width),
        "height": int(height),
        "samples_per_axis": int(samples_per_axis),
        "background": _vec3("background", background),
    }


def _array(name: str, value: Any) -> np.ndarray:
    """numpy arrays pass as they are (their dtype is checked in Rust, without a copy);
    lists, tuples and numbers become float64 arrays."""
    if isinstance(value, np.ndarray):
        return value
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be numbers or a float array: {e}") from None


def _camera(camera: Optional[Camera]) -> Optional[Camera]:
    if camera is not None and not isinstance(camera, Camera):
        raise ValueError(f"camera must be a kugel.Camera or None, got {type(camera).__name__}")
    return camera


class Scene:
    """A validated scene: image, camera, lights and particles.

    ``Scene(...)`` builds one from numpy arrays; :meth:`from_toml` reads a scene file,
    :meth:`from_file` a particle file, :meth:`from_ase` and :meth:`from_mdanalysis` take
    those packages' objects. Every value is checked as a scene file's is: a bad one raises
    ``ValueError`` naming the argument and the particle index.

    Args:
        width, height: image size in pixels, >= 1.
        samples_per_axis: a fixed s x s grid of samples per pixel, 1..64 (default 1).
        background: ``I_B``, linear RGB >= 0 (default black).
        camera: a :class:`Camera`; ``None`` fits a perspective camera (30 degrees) on the
            +z side of the particles, looking down -z at the centre of their bounds.
        lights: :class:`Light` objects (default none: the closed form of MODEL.md §2).
        centers: ``(N, 3)`` float64 or float32, world units. Read in place.
        radii: ``(N,)`` or a scalar, > 0.
        colors: ``(N, 3)`` or one colour ``(3,)``, linear RGB >= 0.
        opacities: ``(N,)`` or a scalar, Θ in [0, 1] (the opacity through the centre).

    The prepared scene (spheres, BVH, light grids) is kept after the first render or
    probe, so later ones skip that step; :meth:`release` frees it.
    """

    __slots__ = ("_core",)

    def __init__(
        self,
        *,
        width: int,
        height: int,
        centers: Any,
        radii: Any,
        colors: Any = (1.0, 1.0, 1.0),
        opacities: Any = 1.0,
        camera: Optional[Camera] = None,
        lights: Optional[Sequence[Light]] = None,
        samples_per_axis: int = 1,
        background: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> None:
        self._core = _kugel.SceneCore.from_arrays(
            _image(width, height, samples_per_axis, background),
            _camera(camera),
            _lights(lights),
            _array("centers", centers),
            _array("radii", radii),
            _array("colors", colors),
            _array("opacities", opacities),
        )

    @classmethod
    def _wrap(cls, core: "_kugel.SceneCore") -> "Scene":
        s = cls.__new__(cls)
        s._core = core
        return s

    @classmethod
    def from_toml(cls, path: PathLike) -> "Scene":
        """Read a scene file (TOML, as ``kugel render`` takes), particle files included;
        their paths are relative to the scene file. Errors name the file and field."""
        return cls._wrap(_kugel.SceneCore.from_toml(os.fspath(path)))

    @classmethod
    def from_file(
        cls,
        path: PathLike,
        format: Optional[str] = None,
        frame: int = 0,
        radius: Optional[float] = None,
        color: Optional[Sequence[float]] = None,
        opacity: Optional[float] = None,
        types: Optional[Mapping[str, Mapping[str, Any]]] = None,
        *,
        width: int = 640,
        height: int = 480,
        samples_per_axis: int = 1,
        background: Sequence[float] = (0.0, 0.0, 0.0),
        camera: Optional[Camera] = None,
        lights: Optional[Sequence[Light]] = None,
    ) -> "Scene":
        """Read a particle file (XYZ, LAMMPS dump, PDB, CSV, PLY, MMPLD: docs/FORMATS.md),
        as a scene file's ``[[particles]]`` table does.

        ``format`` (default: from the extension, else the first bytes), ``frame``,
        ``radius``, ``color``, ``opacity`` and ``types`` (``{"O": {"radius": 1.52,
        "color": [1, 0, 0], "opacity": 0.5}}``) mean what they mean there; atomistic
        formats take radii and colours from the element table. The other arguments are
        :class:`Scene`'s.
        """
        if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or frame < 0:
            raise ValueError(f"frame must be an integer >= 0, got {frame!r}")
        set_ = {
            "file": os.fspath(path),
            "format": format,
            "frame": int(frame),
            "radius": None if radius is None else float(radius),
            "color": None if color is None else _vec3("color", color),
            "opacity": None if opacity is None else float(opacity),
            "types": None if types is None else {str(k): dict(v) for k, v in types.items()},
        }
        return cls._wrap(
            _kugel.SceneCore.from_file(
                _image(width, height, samples_per_axis, background), _camera(camera), _lights(lights), set_
            )
        )

    @classmethod
    def from_ase(cls, atoms: Any, **kwargs: Any) -> "Scene":
        """A scene from an ``ase.Atoms``: positions in ångström, radii and colours from
        the element table the particle formats use. See :func:`kugel.adapters.from_ase`
        for the arguments. ASE is imported only here."""
        from .adapters import from_ase

        return from_ase(atoms, **kwargs)

    @classmethod
    def from_mdanalysis(cls, universe_or_atomgroup: Any, **kwargs: Any) -> "Scene":
        """A scene from an MDAnalysis ``Universe`` or ``AtomGroup`` (its current frame,
        or ``frame=``): positions in ångström, radii and colours from the element table.
        See :func:`kugel.adapters.from_mdanalysis`. MDAnalysis is imported only here."""
        from .adapters import from_mdanalysis

        return from_mdanalysis(universe_or_atomgroup, **kwargs)

    def __len__(self) -> int:
        """The number of particles (those with opacity 0 included; they are dropped when
        rendering, which changes no pixel)."""
        return len(self._core)

    @property
    def width(self) -> int:
        return self._core.width

    @property
    def height(self) -> int:
        return self._core.height

    @property
    def samples_per_axis(self) -> int:
        return self._core.samples_per_axis

    @property
    def camera(self) -> Camera:
        """The scene's camera (the fitted one, if none was given)."""
        return Camera(**self._core.camera())

    def content_hash(self) -> str:
        """BLAKE3 (hex) of everything in the scene that can change a pixel: two scenes with
        the same hash render to the same image."""
        return self._core.content_hash()

    def release(self) -> None:
        """Free the prepared scene kept since the last render or probe."""
        self._core.release_prepared()

    def __repr__(self) -> str:
        return (
            f"kugel.Scene({len(self)} particles, {self._core.light_count} lights, "
            f"{self.width}x{self.height}, {self.samples_per_axis}x{self.samples_per_axis} samples)"
        )


class Result:
    """A rendered image.

    Attributes:
        rgba: ``(H, W, 4)`` float32: linear RGB and alpha = 1 - mean T(0, inf), the values
            of the EXR ``kugel render`` writes.
        error_bound: ``(H, W)`` float64: each pixel's error bound, radiance units (the
            largest channel's).
        image_hash: the image's BLAKE3 hash (hex), as ``kugel render`` prints it.
        seconds: preparation (spheres, BVH, light grids) plus rendering, as the CLI's
            "rendered in" figure; ``prepare_seconds`` is the first part (0 when the scene
            was already prepared).
        effects: what was simulated (model, lights, shadows, opaque limit, quadrature).
        settings: the render settings used (accuracy, front_k, quadrature, ...).
    """

    __slots__ = ("rgba", "error_bound", "image_hash", "seconds", "prepare_seconds", "effects", "settings", "_image")

    def __init__(self, rendered: "_kugel.Rendered") -> None:
        image = rendered.image
        self._image = image
        self.rgba: np.ndarray = image.rgba()
        self.error_bound: np.ndarray = image.error_bound()
        self.image_hash: str = image.hash()
        self.seconds: float = rendered.seconds
        self.prepare_seconds: float = rendered.prepare_seconds
        self.effects: dict = json.loads(rendered.effects_json)
        self.settings: dict = json.loads(rendered.settings_json)

    @property
    def width(self) -> int:
        return self._image.width

    @property
    def height(self) -> int:
        return self._image.height

    @property
    def max_error_bound(self) -> float:
        """The largest per-pixel error bound, radiance units."""
        return float(self._image.max_error())

    def save(self, path: PathLike, png: Union[bool, PathLike] = True) -> None:
        """Write the RGBA f32 linear OpenEXR to ``path`` and, as ``kugel render`` does, an
        8-bit sRGB PNG preview beside it (``path`` with extension ``.png``); ``png`` may
        name another path, or be ``False``. Both paths are checked before either file is
        written (a missing folder, a folder or device in the way, the PNG on the EXR's
        path: an error, and nothing written). Both are written to a temporary file and
        renamed: an interrupted save never leaves a corrupt image."""
        path = os.fspath(path)
        if png is True:
            png_path: Optional[str] = os.fspath(Path(path).with_suffix(".png"))
        elif png is False:
            png_path = None
        else:
            png_path = os.fspath(png)
        # Both paths are checked (and must differ) before either file is written.
        self._image.save(path, png_path)

    def _repr_png_(self) -> bytes:
        """The PNG preview, for Jupyter."""
        return self._image.png_bytes()

    def __repr__(self) -> str:
        return (
            f"kugel.Result({self.width}x{self.height}, {self.seconds:.2f} s, "
            f"max error bound {self.max_error_bound:.3e}, image {self.image_hash[:16]}…)"
        )


def _options(accuracy, front_k, quadrature, quadrature_nodes, tolerance, bvh) -> dict:
    return {
        "accuracy": accuracy,
        "front_k": front_k,
        "quadrature": quadrature,
        "quadrature_nodes": quadrature_nodes,
        "tolerance": tolerance,
        "bvh": bvh,
    }


def _check_scene(scene: Any) -> "_kugel.SceneCore":
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a kugel.Scene, got {type(scene).__name__}")
    return scene._core


def _worker_binary() -> None:
    """``render(workers=N)`` starts ``kugel-worker`` processes: the coordinator finds the
    binary through ``$KUGEL_WORKER_BIN``; set it from ``PATH`` when it is unset."""
    if os.environ.get("KUGEL_WORKER_BIN"):
        return
    found = shutil.which("kugel-worker")
    if found is None:
        raise RuntimeError(
            "render(workers=N) needs the kugel-worker binary: build it (cargo build --release "
            "-p kugel-worker) and put it on PATH or set KUGEL_WORKER_BIN to its path"
        )
    os.environ["KUGEL_WORKER_BIN"] = found


def render(
    scene: Scene,
    accuracy: Optional[str] = None,
    front_k: Union[str, int, None] = None,
    quadrature: Optional[str] = None,
    threads: Optional[int] = None,
    workers: Optional[int] = None,
    *,
    quadrature_nodes: Optional[int] = None,
    tolerance: Optional[float] = None,
    bvh: str = "fast",
    tile_size: int = 32,
) -> Result:
    """Render ``scene``; the GIL is released while it runs and Ctrl-C stops it
    (``KeyboardInterrupt``, within one tile's time).

    The settings override the scene's ``[render]`` table as ``kugel render``'s options do;
    ``None`` keeps the scene's value (default ``"default"``, ``"all"``, ``"auto"``).

    Args:
        accuracy: ``"preview"`` (1e-2), ``"default"`` (1e-4) or ``"reference"`` (1e-6):
            the normalised error target (MODEL.md §6).
        front_k: ``"all"`` (the exact model) or an integer k >= 0 (MODEL.md §4).
        quadrature: ``"auto"``, ``"adaptive"``, ``"gauss"`` or ``"riemann"``.
        threads: rendering threads (per worker with ``workers``); default all cores.
        workers: ``None`` renders in this process; ``N`` renders as ``kugel render
            --workers N`` does, as a coordinator with N local ``kugel-worker`` processes
            (found on ``PATH`` or through ``$KUGEL_WORKER_BIN``). Same pixels either way.
        quadrature_nodes: for ``gauss`` and ``riemann``, 1..1024.
        tolerance: for ``adaptive``, in [1e-12, 1).
        bvh: BVH build preset: ``fastest``, ``very-fast``, ``fast``, ``medium``, ``slow`` (speed only).
        tile_size: tile size in pixels (scheduling only, never pixels).
    """
    core = _check_scene(scene)
    if workers is not None:
        _worker_binary()
    rendered = _kugel.render(
        core,
        _options(accuracy, front_k, quadrature, quadrature_nodes, tolerance, bvh),
        threads=threads,
        workers=workers,
        tile_size=tile_size,
    )
    return Result(rendered)


def probe(
    scene: Scene,
    x: int,
    y: int,
    accuracy: Optional[str] = None,
    front_k: Union[str, int, None] = None,
    quadrature: Optional[str] = None,
    *,
    quadrature_nodes: Optional[int] = None,
    tolerance: Optional[float] = None,
    bvh: str = "fast",
    threads: Optional[int] = None,
) -> dict:
    """One pixel (column ``x`` from the left, row ``y`` from the top) as ``kugel probe``
    prints it, as a dict: f64 ``rgb``, ``alpha``, ``error_bound`` (radiance units),
    ``normalized_error_bound``, ``l_scale``, ``quadrature_intervals``,
    ``secondary_rays``, ``effects``, ``settings`` and ``seconds``. The settings are
    :func:`render`'s."""
    core = _check_scene(scene)
    for name, v in (("x", x), ("y", y)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an integer pixel index, got {v!r}")
    text = _kugel.probe(
        core,
        int(x),
        int(y),
        _options(accuracy, front_k, quadrature, quadrature_nodes, tolerance, bvh),
        threads=threads,
    )
    return json.loads(text)
