#!/usr/bin/env python3
"""Write a LAMMPS dump trajectory for benchmarks of `kugel serve --frames`.

    python3 scripts/make_lammps_trajectory.py OUT.dump --atoms 1000000 --frames 100

Atoms sit on a jittered cubic lattice in a box of side 100 and drift by a small
per-atom velocity each frame, with a `c_pe` column (a smooth function of position) to
colour by. Deterministic (fixed seed), so two runs write the same bytes.
"""
import argparse
import math
import random


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--atoms", type=int, default=1_000_000)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    rng = random.Random(a.seed)
    n = a.atoms
    side = max(1, round(n ** (1 / 3)))
    step = 100.0 / side
    pos = []
    vel = []
    for i in range(n):
        x, y, z = i % side, (i // side) % side, i // (side * side)
        pos.append(((x + rng.random() * 0.5) * step, (y + rng.random() * 0.5) * step, (z + rng.random() * 0.5) * step))
        vel.append(((rng.random() - 0.5) * 0.05, (rng.random() - 0.5) * 0.05, (rng.random() - 0.5) * 0.05))
    with open(a.out, "w") as f:
        for fr in range(a.frames):
            lines = [
                f"ITEM: TIMESTEP\n{fr * 100}\nITEM: NUMBER OF ATOMS\n{n}\n"
                "ITEM: BOX BOUNDS pp pp pp\n0 100\n0 100\n0 100\nITEM: ATOMS id type x y z c_pe\n"
            ]
            for i in range(n):
                x, y, z = pos[i]
                vx, vy, vz = vel[i]
                x, y, z = x + vx * fr, y + vy * fr, z + vz * fr
                pe = math.sin(0.1 * x) + math.cos(0.07 * y) + 0.01 * z
                lines.append(f"{i + 1} {1 + i % 2} {x:.4f} {y:.4f} {z:.4f} {pe:.4f}\n")
            f.write("".join(lines))


if __name__ == "__main__":
    main()
