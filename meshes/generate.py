"""Regenerate the committed test meshes and height maps in this folder.

Run from anywhere: ``python meshes/generate.py``. Everything is deterministic,
so rerunning gives byte-identical files.
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # the repository root, for an uninstalled clbump

from clbump import heightmaps, shapes  # noqa: E402


def main() -> None:
    meshes = {
        "cylinder.obj": shapes.cylinder(),
        "plane.obj": shapes.plane(divisions=1),
        "plane16.obj": shapes.plane(divisions=16),
        "sphere.obj": shapes.uv_sphere(segments=64, rings=32),
        "torus.obj": shapes.torus(),
    }
    images = {
        # world-square texels on the cylinder (1024:320 ~ 2 pi : 2), bricks 2:1, bevel slopes ~0.5
        "bricks.png": heightmaps.bricks(1024, 320, rows=10, columns=16, mortar=0.08, bevel=0.2),
        "dimples.png": heightmaps.dimples(512, 512),
        "ramp_u.png": heightmaps.ramp(64, 64, axis="u"),
        "ramp_v.png": heightmaps.ramp(64, 64, axis="v"),
    }
    for name, mesh in meshes.items():
        path = os.path.join(HERE, name)
        shapes.write_obj(path, mesh)
        print(f"{path}: {mesh.n_vertices} vertices, {mesh.n_faces} triangles")
    for name, h in images.items():
        path = os.path.join(HERE, name)
        heightmaps.write_png16(path, h)
        print(f"{path}: {h.shape[1]}x{h.shape[0]} 16-bit grey")


if __name__ == "__main__":
    main()
