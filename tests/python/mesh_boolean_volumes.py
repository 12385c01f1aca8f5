#!/usr/bin/env python3
"""Exact boolean volumes of mesh pairs, for checking flexrec-recon's volumetric Jaccard index.

Usage: mesh_boolean_volumes.py A1.obj B1.obj [A2.obj B2.obj ...]

Prints one JSON list with, for each pair, the volumes (in the meshes' units cubed) of A, B,
A ∩ B and A ∪ B, computed by manifold3d's exact mesh booleans (double precision, `Mesh64`) on meshes
loaded with trimesh (vertices kept as written: no merging, no repair). Exits 1 naming the file of a mesh that is not
a closed manifold, since booleans of such meshes mean nothing.
"""

import json
import sys

import manifold3d
import numpy as np
import trimesh


def load(path):
    mesh = trimesh.load(path, process=False, force="mesh")
    if not mesh.is_watertight:
        sys.exit(f"{path}: not watertight ({len(mesh.faces)} faces)")
    try:
        manifold = manifold3d.Manifold(
            manifold3d.Mesh64(
                vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
                tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64),
            )
        )
    except manifold3d.ManifoldError as e:
        sys.exit(f"{path}: manifold3d rejects it: {e}")
    if manifold.status() != manifold3d.Error.NoError:
        sys.exit(f"{path}: manifold3d rejects it ({manifold.status()})")
    return manifold


def main(paths):
    if len(paths) == 0 or len(paths) % 2 != 0:
        sys.exit(__doc__)
    results = []
    for a_path, b_path in zip(paths[0::2], paths[1::2]):
        a, b = load(a_path), load(b_path)
        results.append(
            {
                "a": a_path,
                "b": b_path,
                "volume_a": a.volume(),
                "volume_b": b.volume(),
                "intersection": (a ^ b).volume(),
                "union": (a + b).volume(),
            }
        )
    json.dump(results, sys.stdout)
    print()


if __name__ == "__main__":
    main(sys.argv[1:])
