"""The synthetic InLoc-like building: floor plan, surfaces, furniture and posters as meshes.

World frame: metres, z up. Floor k has its floor at z = k · FLOOR_HEIGHT and its ceiling
CEILING_HEIGHT above that. Every surface is a textured quad; quads that share a texture are
merged into one mesh, so the model is a few dozen meshes.
"""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass, field

import numpy as np
import trimesh
from PIL import Image

from . import textures as tex

CEILING_HEIGHT = 3.0
FLOOR_HEIGHT = 3.6
WALL_GAP = 0.2  # thickness of the walls between two spaces
DOOR_WIDTH, DOOR_HEIGHT = 1.0, 2.1
CORRIDOR_HALF_WIDTH = 1.2


@dataclass
class Space:
    """A rectangular room or corridor; `openings` maps a side (x0, x1, y0, y1) to door spans;
    `side_styles` gives a side its own wall style and colour (generator version 2's accent
    walls), `side_textures` the texture it gets."""

    name: str
    floor: int
    kind: str
    x0: float
    x1: float
    y0: float
    y1: float
    mapped: bool
    wall_style: str
    wall_color: tuple[float, float, float]
    openings: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    wall_texture: str = ""
    floor_texture: str = ""
    side_styles: dict[str, tuple[str, tuple[float, float, float]]] = field(default_factory=dict)
    side_textures: dict[str, str] = field(default_factory=dict)
    wall_phase: dict[str, float] = field(default_factory=dict)  # metres added to a side's u

    @property
    def z0(self) -> float:
        return self.floor * FLOOR_HEIGHT

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (self.x0 + margin <= x <= self.x1 - margin
                and self.y0 + margin <= y <= self.y1 - margin)


@dataclass
class Box:
    """A piece of furniture: an axis-aligned box standing on the floor."""

    name: str
    space: str
    kind: str
    texture: str
    center: tuple[float, float, float]  # x, y, z of the bottom face's centre
    size: tuple[float, float, float]

    def footprint_overlaps(self, x: float, y: float, margin: float) -> bool:
        return (abs(x - self.center[0]) <= self.size[0] / 2 + margin
                and abs(y - self.center[1]) <= self.size[1] / 2 + margin)

    def overlaps(self, other: Box, margin: float) -> bool:
        dx = abs(self.center[0] - other.center[0])
        dy = abs(self.center[1] - other.center[1])
        return (dx < (self.size[0] + other.size[0]) / 2 + margin
                and dy < (self.size[1] + other.size[1]) / 2 + margin)


@dataclass
class Poster:
    name: str
    space: str
    texture: str
    center: tuple[float, float, float]
    normal: tuple[float, float, float]  # pointing into the space
    width: float
    height: float


@dataclass
class Building:
    spaces: list[Space]
    map_furniture: list[Box]
    query_furniture: list[Box]
    posters: list[Poster]
    textures: dict[str, np.ndarray]
    # textures as JPEG (version 2: four walls a room make PNG textures slow and large)
    jpeg_textures: bool = False

    def space(self, name: str) -> Space:
        return next(s for s in self.spaces if s.name == name)

    def summary(self) -> dict:
        return {
            "spaces": [_space_summary(s) for s in self.spaces],
            "map_furniture": [asdict(b) for b in self.map_furniture],
            "query_furniture": [asdict(b) for b in self.query_furniture],
            "posters": [asdict(p) for p in self.posters],
        }


def _space_summary(space: Space) -> dict:
    """A space as building.json lists it: no openings (the doors say them), and the side
    walls only where a side has its own (so version 1's file is what it always was)."""
    out = {k: v for k, v in asdict(space).items() if k != "openings"}
    for key in ("side_styles", "side_textures", "wall_phase"):
        if not out[key]:
            del out[key]
    return out


# ---------------------------------------------------------------------------------------------
# meshes


class MeshBuilder:
    """Collects textured quads per texture key and turns them into trimesh meshes."""

    def __init__(self) -> None:
        self._quads: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    def quad(self, key: str, corners, uvs, normal) -> None:
        corners = np.asarray(corners, dtype=np.float64)
        uvs = np.asarray(uvs, dtype=np.float64)
        n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        if np.dot(n, normal) < 0:  # make the quad face `normal` (counter-clockwise seen from it)
            corners, uvs = corners[::-1], uvs[::-1]
        self._quads.setdefault(key, []).append((corners, uvs))

    def meshes(self, images: dict[str, np.ndarray], jpeg: bool = False) -> list[trimesh.Trimesh]:
        """A mesh per texture. With `jpeg`, each texture is what JPEG at quality 75 decodes
        to, so that the renders made here and the exported model (which trimesh writes as
        JPEG at that quality) show the same pixels."""
        out = []
        for key in sorted(self._quads):
            quads = self._quads[key]
            vertices = np.concatenate([c for c, _ in quads])
            uv = np.concatenate([u for _, u in quads])
            base = np.arange(len(quads))[:, None] * 4
            faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
            material = trimesh.visual.material.PBRMaterial(
                name=key, baseColorTexture=_texture_image(images[key], jpeg),
                metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True,
            )
            visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
            mesh = trimesh.Trimesh(vertices=vertices, faces=faces, visual=visual, process=False)
            mesh.metadata["name"] = key
            out.append(mesh)
        return out


def _texture_image(pixels: np.ndarray, jpeg: bool) -> Image.Image:
    image = Image.fromarray(pixels)
    if not jpeg:
        return image
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=75)
    return Image.open(io.BytesIO(buffer.getvalue()))


def _wall_quads(mb: MeshBuilder, key: str, space: Space, side: str, tile_w: float) -> None:
    """One side of a space: wall pieces between its openings, and lintels above them."""
    z0, z1 = space.z0, space.z0 + CEILING_HEIGHT
    if side in ("y0", "y1"):
        fixed = space.y0 if side == "y0" else space.y1
        lo, hi = space.x0, space.x1
        normal = (0.0, 1.0 if side == "y0" else -1.0, 0.0)

        def point(s, z):
            return (s, fixed, z)
    else:
        fixed = space.x0 if side == "x0" else space.x1
        lo, hi = space.y0, space.y1
        normal = (1.0 if side == "x0" else -1.0, 0.0, 0.0)

        def point(s, z):
            return (fixed, s, z)

    phase = space.wall_phase.get(side, 0.0)

    def piece(s0, s1, za, zb):
        if s1 - s0 < 1e-6 or zb - za < 1e-6:
            return
        corners = [point(s0, za), point(s1, za), point(s1, zb), point(s0, zb)]
        va, vb = (za - z0) / CEILING_HEIGHT, (zb - z0) / CEILING_HEIGHT
        u0, u1 = (s0 + phase) / tile_w, (s1 + phase) / tile_w
        uvs = [(u0, va), (u1, va), (u1, vb), (u0, vb)]
        mb.quad(key, corners, uvs, normal)

    cursor = lo
    for s0, s1, height in sorted(space.openings.get(side, [])):
        piece(cursor, s0, z0, z1)
        piece(s0, s1, z0 + height, z1)
        cursor = s1
    piece(cursor, hi, z0, z1)


def _horizontal(mb: MeshBuilder, key: str, x0, x1, y0, y1, z, up: bool, period: float) -> None:
    corners = [(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)]
    uvs = [(x / period, y / period) for x, y, _ in corners]
    mb.quad(key, corners, uvs, (0.0, 0.0, 1.0 if up else -1.0))


def _door_reveal(mb: MeshBuilder, door: dict, z0: float) -> None:
    """Jambs, soffit and threshold of an opening through the gap between two walls."""
    key = "door_frame"
    s0, s1, height = door["s0"], door["s1"], door["height"]
    a, b = door["a"], door["b"]
    if door["axis"] == "x":  # opening in a wall that runs along x, crossing y from a to b
        for s, nx in ((s0, 1.0), (s1, -1.0)):
            mb.quad(key, [(s, a, z0), (s, b, z0), (s, b, z0 + height), (s, a, z0 + height)],
                    [(0, 0), (1, 0), (1, 1), (0, 1)], (nx, 0.0, 0.0))
        _horizontal(mb, key, s0, s1, a, b, z0 + height, False, 1.0)
        _horizontal(mb, "door_frame", s0, s1, a, b, z0, True, 1.0)
    else:
        for s, ny in ((s0, 1.0), (s1, -1.0)):
            mb.quad(key, [(a, s, z0), (b, s, z0), (b, s, z0 + height), (a, s, z0 + height)],
                    [(0, 0), (1, 0), (1, 1), (0, 1)], (0.0, ny, 0.0))
        _horizontal(mb, key, a, b, s0, s1, z0 + height, False, 1.0)
        _horizontal(mb, key, a, b, s0, s1, z0, True, 1.0)


def _box_quads(mb: MeshBuilder, box: Box) -> None:
    cx, cy, cz = box.center
    sx, sy, sz = box.size
    x0, x1, y0, y1, z0, z1 = cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2, cz, cz + sz
    key = box.texture
    _horizontal(mb, key, x0, x1, y0, y1, z1, True, 1.0)
    for y, ny in ((y0, -1.0), (y1, 1.0)):
        mb.quad(key, [(x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1)],
                [(0, 0), (sx, 0), (sx, sz), (0, sz)], (0.0, ny, 0.0))
    for x, nx in ((x0, -1.0), (x1, 1.0)):
        mb.quad(key, [(x, y0, z0), (x, y1, z0), (x, y1, z1), (x, y0, z1)],
                [(0, 0), (sy, 0), (sy, sz), (0, sz)], (nx, 0.0, 0.0))


def _poster_quad(mb: MeshBuilder, poster: Poster) -> None:
    c, n = np.asarray(poster.center), np.asarray(poster.normal)
    along = np.cross((0.0, 0.0, 1.0), n)  # to the right, seen from the front
    hw, hh = poster.width / 2, poster.height / 2
    up = np.array([0.0, 0.0, 1.0])
    corners = [c - along * hw - up * hh, c + along * hw - up * hh,
               c + along * hw + up * hh, c - along * hw + up * hh]
    mb.quad(poster.texture, corners, [(0, 0), (1, 0), (1, 1), (0, 1)], n)  # v up, as trimesh


def structure_builder(building: Building, doors: list[dict]) -> MeshBuilder:
    mb = MeshBuilder()
    for space in building.spaces:
        for side in ("x0", "x1", "y0", "y1"):
            wall_key = space.side_textures.get(side, space.wall_texture)
            tile_w = building.textures[wall_key].shape[1] / tex.PX_PER_M
            _wall_quads(mb, wall_key, space, side, tile_w)
        floor_key = space.floor_texture
        period = building.textures[floor_key].shape[1] / tex.PX_PER_M
        _horizontal(mb, floor_key, space.x0, space.x1, space.y0, space.y1, space.z0, True, period)
        _horizontal(mb, "ceiling", space.x0, space.x1, space.y0, space.y1,
                    space.z0 + CEILING_HEIGHT, False, 2.4)
    for door in doors:
        _door_reveal(mb, door, door["floor"] * FLOOR_HEIGHT)
    for poster in building.posters:
        _poster_quad(mb, poster)
    return mb


def furniture_meshes(building: Building, boxes: list[Box]) -> list[trimesh.Trimesh]:
    mb = MeshBuilder()
    for box in boxes:
        _box_quads(mb, box)
    return mb.meshes(building.textures, building.jpeg_textures)
