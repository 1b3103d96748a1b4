"""Dense 3D models for pose verification: loading with errors that say how to build one."""

from __future__ import annotations

from collections import Counter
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
    meshes = _placed_meshes(scene)
    if not meshes:
        raise DenseModelError(f"{path}: the dense model holds no triangles; {hint}")
    return meshes


def _placed_meshes(scene: trimesh.Scene) -> list[trimesh.Trimesh]:
    """The scene's triangle meshes moved to where its graph places them, in the graph's
    order: `scene.dump()`'s, without its copy of every geometry and its texture (0.9 of
    loading a building's model) — a geometry placed once is moved in place."""
    import trimesh

    placed = [scene.graph[node] + (node,) for node in scene.graph.nodes_geometry]
    uses = Counter(name for _, name, _ in placed)
    meshes = []
    for transform, name, node in placed:
        geometry = scene.geometry[name]
        if not isinstance(geometry, trimesh.Trimesh) or not len(geometry.faces):
            continue
        mesh = geometry if uses[name] == 1 else geometry.copy()
        mesh.apply_transform(transform)
        mesh.metadata["name"], mesh.metadata["node"] = name, node
        meshes.append(mesh)
    return meshes
