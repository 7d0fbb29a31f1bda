"""Type stubs of the ``kugel`` package (python/kugel/__init__.py holds the docstrings)."""

import os
from typing import Any, Literal, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

from . import _kugel

__all__ = ["Camera", "Light", "Scene", "Result", "render", "probe", "RENDERER_VERSION"]

RENDERER_VERSION: str

Vec3 = Tuple[float, float, float]
PathLike = Union[str, os.PathLike[str]]
Accuracy = Literal["preview", "default", "reference"]
Quadrature = Literal["auto", "adaptive", "gauss", "riemann"]
BvhPreset = Literal["fastest", "very-fast", "fast", "medium", "slow"]
FloatArray = Union[npt.NDArray[np.float64], npt.NDArray[np.float32]]

class Camera:
    eye: Vec3
    look_at: Vec3
    up: Vec3
    fov_y_deg: float
    projection: Literal["perspective", "orthographic"]
    view_height: Optional[float]
    def __init__(
        self,
        eye: Sequence[float],
        look_at: Sequence[float],
        up: Sequence[float] = (0.0, 1.0, 0.0),
        fov_y_deg: float = 30.0,
        projection: Literal["perspective", "orthographic"] = "perspective",
        view_height: Optional[float] = None,
    ) -> None: ...

class Light:
    kind: Literal["directional", "point"]
    vector: Vec3
    intensity: Vec3
    @staticmethod
    def directional(direction: Sequence[float], intensity: Sequence[float] = (1.0, 1.0, 1.0)) -> Light: ...
    @staticmethod
    def point(position: Sequence[float], intensity: Sequence[float] = (1.0, 1.0, 1.0)) -> Light: ...

class Scene:
    def __init__(
        self,
        *,
        width: int,
        height: int,
        centers: Union[FloatArray, Sequence[Sequence[float]]],
        radii: Union[FloatArray, float],
        colors: Union[FloatArray, Sequence[float]] = (1.0, 1.0, 1.0),
        opacities: Union[FloatArray, float] = 1.0,
        camera: Optional[Camera] = None,
        lights: Optional[Sequence[Light]] = None,
        samples_per_axis: int = 1,
        background: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> None: ...
    @classmethod
    def from_toml(cls, path: PathLike) -> Scene: ...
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
    ) -> Scene: ...
    @classmethod
    def from_ase(
        cls,
        atoms: Any,
        *,
        radius: Optional[float] = None,
        color: Optional[Sequence[float]] = None,
        opacity: Optional[float] = None,
        types: Optional[Mapping[str, Mapping[str, Any]]] = None,
        radius_scale: float = 1.0,
        **scene: Any,
    ) -> Scene: ...
    @classmethod
    def from_mdanalysis(
        cls,
        universe_or_atomgroup: Any,
        *,
        frame: Optional[int] = None,
        radius: Optional[float] = None,
        color: Optional[Sequence[float]] = None,
        opacity: Optional[float] = None,
        types: Optional[Mapping[str, Mapping[str, Any]]] = None,
        radius_scale: float = 1.0,
        **scene: Any,
    ) -> Scene: ...
    def __len__(self) -> int: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def samples_per_axis(self) -> int: ...
    @property
    def camera(self) -> Camera: ...
    def content_hash(self) -> str: ...
    def release(self) -> None: ...

class Result:
    rgba: npt.NDArray[np.float32]
    error_bound: npt.NDArray[np.float64]
    image_hash: str
    seconds: float
    prepare_seconds: float
    effects: dict
    settings: dict
    def __init__(self, rendered: _kugel.Rendered) -> None: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def max_error_bound(self) -> float: ...
    def save(self, path: PathLike, png: Union[bool, PathLike] = True) -> None: ...
    def _repr_png_(self) -> bytes: ...

def render(
    scene: Scene,
    accuracy: Optional[Accuracy] = None,
    front_k: Union[Literal["all"], int, None] = None,
    quadrature: Optional[Quadrature] = None,
    threads: Optional[int] = None,
    workers: Optional[int] = None,
    *,
    quadrature_nodes: Optional[int] = None,
    tolerance: Optional[float] = None,
    bvh: BvhPreset = "fast",
    tile_size: int = 32,
) -> Result: ...
def probe(
    scene: Scene,
    x: int,
    y: int,
    accuracy: Optional[Accuracy] = None,
    front_k: Union[Literal["all"], int, None] = None,
    quadrature: Optional[Quadrature] = None,
    *,
    quadrature_nodes: Optional[int] = None,
    tolerance: Optional[float] = None,
    bvh: BvhPreset = "fast",
    threads: Optional[int] = None,
) -> dict: ...
