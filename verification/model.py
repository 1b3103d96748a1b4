"""Dense 3D models for pose verification: loading with errors that say how to build one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh


class DenseModelError(FileNotFoundError):
    """The dense model is missing or unreadable."""


def load_mesh(path: str | Path) -> list[trimesh.Trimesh]:
    """The textured meshes of a PLY/GLB/OBJ dense model, in world coordinates."""
    path = Path(path)
    hint = ("make one with `trustloc dataset synthetic` (synthetic buildings ship "
            "model/mesh.glb)")
    if not path.is_file():
        raise DenseModelError(f"{path}: dense model is missing; {hint}")
    try:
        scene = trimesh.load(path, force="scene")
    except Exception as err:  # trimesh raises many types on bad files
        raise DenseModelError(f"{path}: cannot read the dense model ({err}); {hint}") from None
    meshes = [m for m in scene.dump() if isinstance(m, trimesh.Trimesh) and len(m.faces)]
    if not meshes:
        raise DenseModelError(f"{path}: the dense model holds no triangles; {hint}")
    return meshes


def triangle_soup(meshes: list[trimesh.Trimesh]):
    """All meshes' vertices (float32) and faces (uint32) concatenated, for ray casting."""

    vertices, faces, offset = [], [], 0
    for mesh in meshes:
        vertices.append(np.asarray(mesh.vertices, dtype=np.float32))
        faces.append(np.asarray(mesh.faces, dtype=np.uint32) + offset)
        offset += len(mesh.vertices)
    return np.concatenate(vertices), np.concatenate(faces)
