"""Scenes from ASE and MDAnalysis objects.

Positions are in ångström, as both packages give them; each atom's radius and colour
come, as for the atomistic particle formats (docs/FORMATS.md), from, first match wins:

1. ``types[symbol]`` (``{"O": {"radius": 1.4, "color": [1, 0, 0], "opacity": 0.5}}``),
   keyed by the element symbol as the package gives it;
2. the element table the formats use (``shared/src/formats/elements.rs``: Bondi's van der
   Waals radii, Jmol's colours in linear RGB), times ``radius_scale`` for radii;
3. the set's defaults ``radius``, ``color`` (default white) and ``opacity`` (default 1).

An atom with no radius from any of them is a ``ValueError`` naming its index and symbol.
Each package is imported only when its adapter is called.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import numpy as np

from . import _kugel

__all__ = ["from_ase", "from_mdanalysis", "per_atom"]


def per_atom(
    symbols: Sequence[str],
    radius: Optional[float] = None,
    color: Optional[Sequence[float]] = None,
    opacity: Optional[float] = None,
    types: Optional[Mapping[str, Mapping[str, Any]]] = None,
    radius_scale: float = 1.0,
) -> tuple:
    """``(radii (N,), colors (N, 3), opacities (N,))`` for atoms of these element symbols,
    by the precedence above; looks each distinct symbol up once."""
    symbols = np.asarray(symbols, dtype=object).astype(str)
    unique, inverse = np.unique(symbols, return_inverse=True)
    types = dict(types or {})
    r_u = np.empty(len(unique))
    c_u = np.empty((len(unique), 3))
    o_u = np.empty(len(unique))
    for k, sym in enumerate(unique.tolist()):
        over = dict(types.get(sym, {}))
        unknown = set(over) - {"radius", "color", "opacity"}
        if unknown:
            raise ValueError(f"types[{sym!r}]: unknown field(s) {sorted(unknown)}: use radius, color, opacity")
        element = _kugel.element(sym)
        r = over.get("radius")
        if r is None and element is not None:
            r = element[0] * radius_scale
        if r is None:
            r = radius
        if r is None:
            i = int(np.flatnonzero(inverse == k)[0])
            raise ValueError(
                f"atom {i} ({sym!r}) has no radius: {sym!r} is not in the element table; "
                f"give types={{{sym!r}: {{'radius': ...}}}} or radius=..."
            )
        c = over.get("color")
        if c is None and element is not None:
            c = element[1]
        if c is None:
            c = color if color is not None else (1.0, 1.0, 1.0)
        o = over.get("opacity", opacity if opacity is not None else 1.0)
        r_u[k], c_u[k], o_u[k] = float(r), np.asarray(c, dtype=np.float64), float(o)
    return r_u[inverse], c_u[inverse], o_u[inverse]


def _scene(positions: np.ndarray, symbols: Sequence[str], kwargs: dict):
    from . import Scene

    radii, colors, opacities = per_atom(
        symbols,
        radius=kwargs.pop("radius", None),
        color=kwargs.pop("color", None),
        opacity=kwargs.pop("opacity", None),
        types=kwargs.pop("types", None),
        radius_scale=kwargs.pop("radius_scale", 1.0),
    )
    kwargs.setdefault("width", 640)
    kwargs.setdefault("height", 480)
    return Scene(centers=positions, radii=radii, colors=colors, opacities=opacities, **kwargs)


def from_ase(atoms: Any, **kwargs: Any):
    """A :class:`kugel.Scene` from an ``ase.Atoms`` (positions in ångström).

    Keyword arguments: ``radius``, ``color``, ``opacity``, ``types``, ``radius_scale``
    (see the module's precedence rules), and :class:`kugel.Scene`'s image, camera and
    lights (default 640x480, a fitted camera, no lights).
    """
    import ase  # noqa: F401  (imported only when this adapter is used)

    if not isinstance(atoms, ase.Atoms):
        raise ValueError(f"atoms must be an ase.Atoms, got {type(atoms).__name__}")
    positions = np.ascontiguousarray(atoms.get_positions(), dtype=np.float64)
    return _scene(positions, atoms.get_chemical_symbols(), dict(kwargs))


def _mda_symbols(group: Any) -> Sequence[str]:
    """Element symbols from the topology, else guessed from atom names as MDAnalysis
    guesses them."""
    try:
        elements = group.elements
        if len(elements) and all(str(e).strip() for e in elements):
            return [str(e).strip() for e in elements]
    except Exception:  # noqa: BLE001  (NoDataError: the topology has no elements)
        pass
    try:
        from MDAnalysis.guesser.default_guesser import DefaultGuesser

        guess = DefaultGuesser(None).guess_atom_element
    except ImportError:  # MDAnalysis before 2.8
        from MDAnalysis.topology.guessers import guess_atom_element as guess
    return [guess(name) for name in group.names]


def from_mdanalysis(universe_or_atomgroup: Any, frame: Optional[int] = None, **kwargs: Any):
    """A :class:`kugel.Scene` from an MDAnalysis ``Universe`` (all atoms) or
    ``AtomGroup``, at its current frame or at ``frame`` (the trajectory is moved there).

    Keyword arguments as :func:`from_ase`.
    """
    import MDAnalysis as mda  # imported only when this adapter is used

    if isinstance(universe_or_atomgroup, mda.Universe):
        group = universe_or_atomgroup.atoms
    elif isinstance(universe_or_atomgroup, mda.AtomGroup):
        group = universe_or_atomgroup
    else:
        raise ValueError(
            f"universe_or_atomgroup must be an MDAnalysis Universe or AtomGroup, got "
            f"{type(universe_or_atomgroup).__name__}"
        )
    if frame is not None:
        group.universe.trajectory[frame]
    # float32, as MDAnalysis holds them: read in place, widened to f64 in Rust.
    return _scene(group.positions, _mda_symbols(group), dict(kwargs))
