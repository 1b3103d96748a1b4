"""Dense 3D models for pose verification: loading with errors that say how to build one."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # trimesh takes half a second to import: only loading a mesh needs it
    import trimesh


class DenseModelError(FileNotFoundError):
    """The dense model is missing or unreadable."""


def load_mesh(path: str | Path) -> list[trimesh.Trimesh]:
    """The textured meshes of a PLY/GLB/OBJ dense model, in world coordinates."""
    import trimesh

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
