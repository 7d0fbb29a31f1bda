"""Scenes from ase.Atoms and MDAnalysis: element radii and colours as the formats give them."""

from __future__ import annotations

import numpy as np
import pytest

import kugel


def xyz_text(symbols, positions) -> str:
    lines = [str(len(symbols)), "molecule"]
    lines += [f"{s} {x!r} {y!r} {z!r}" for s, (x, y, z) in zip(symbols, positions.tolist())]
    return "\n".join(lines) + "\n"


CAMERA = kugel.Camera(eye=(0, 0, 20), look_at=(0, 0, 0))


def test_ase_atoms_match_the_xyz_reader(tmp_path):
    ase = pytest.importorskip("ase", reason="ASE is not installed (pip install ase)")
    atoms = ase.Atoms(
        "CH3OHFe",
        positions=[(0, 0, 0), (1.09, 0, 0), (-0.36, 1.03, 0), (-0.36, -0.51, 0.89), (-0.47, -0.67, -1.15), (-1.4, -0.6, -1.2), (3, 1, 0.5)],
    )
    scene = kugel.Scene.from_ase(atoms, camera=CAMERA, opacity=0.8, width=40, height=30, types={"Fe": {"radius": 1.0}})
    path = tmp_path / "mol.xyz"
    path.write_text(xyz_text(atoms.get_chemical_symbols(), atoms.get_positions()))
    from_file = kugel.Scene.from_file(path, camera=CAMERA, opacity=0.8, width=40, height=30, types={"Fe": {"radius": 1.0}})
    assert len(scene) == 7
    assert scene.content_hash() == from_file.content_hash()
    r = kugel.render(scene, accuracy="preview")
    assert r.rgba[..., 3].max() > 0.5


def test_ase_unknown_element_needs_a_radius():
    ase = pytest.importorskip("ase", reason="ASE is not installed (pip install ase)")
    atoms = ase.Atoms("HNd", positions=[(0, 0, 0), (2, 0, 0)])  # Nd is not in the table
    with pytest.raises(ValueError, match=r"atom 1 \('Nd'\) has no radius"):
        kugel.Scene.from_ase(atoms)
    scene = kugel.Scene.from_ase(atoms, radius=1.5)
    assert len(scene) == 2
    with pytest.raises(ValueError, match=r"atoms must be an ase.Atoms"):
        kugel.Scene.from_ase([1, 2, 3])


def test_mdanalysis_universe_matches_the_xyz_reader(tmp_path):
    mda = pytest.importorskip("MDAnalysis", reason="MDAnalysis is not installed (pip install MDAnalysis)")
    symbols = ["O", "H", "H", "C"]
    positions = np.array([[0, 0, 0], [0.757, 0.586, 0], [-0.757, 0.586, 0], [2, 2, 2]], dtype=np.float32)
    u = mda.Universe.empty(4, trajectory=True)
    u.add_TopologyAttr("elements", symbols)
    u.add_TopologyAttr("names", symbols)
    u.atoms.positions = positions
    scene = kugel.Scene.from_mdanalysis(u, camera=CAMERA, width=40, height=30)
    path = tmp_path / "w.xyz"
    # The float32 positions, widened exactly, written with repr.
    path.write_text(xyz_text(symbols, u.atoms.positions.astype(np.float64)))
    assert scene.content_hash() == kugel.Scene.from_file(path, camera=CAMERA, width=40, height=30).content_hash()
    group = kugel.Scene.from_mdanalysis(u.select_atoms("name H"), camera=CAMERA)
    assert len(group) == 2
