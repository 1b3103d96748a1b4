"""Floor plan of the synthetic building, drawn from a seed.

Two floors with the same plan (like InLoc's DUC1/DUC2): a corridor with rooms on both sides.
Floor 0 also has a wing beyond the corridor's end that no database image sees.
Both floors share most wall styles, furniture and some posters, so that the floors alias.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from . import textures as tex
from .building import (
    CORRIDOR_HALF_WIDTH,
    DOOR_HEIGHT,
    DOOR_WIDTH,
    FLOOR_HEIGHT,
    WALL_GAP,
    Box,
    Building,
    Poster,
    Space,
)


@dataclass(frozen=True)
class PlanSettings:
    rooms_per_side: int
    wing_rooms_per_side: int = 1
    room_width: tuple[float, float] = (4.0, 8.0)
    room_depth: tuple[float, float] = (4.5, 7.0)
    wing_length: float = 9.0
    same_style_across_floors: float = 0.7
    same_poster_across_floors: float = 0.5
    repeated_poster_share: float = 0.35
    num_repeated_posters: int = 4
    moved_furniture_share: float = 0.3
    clutter_per_space: float = 1.0


FURNITURE = {  # kind: (size x, y, z), texture kind, against a wall
    "desk": ((1.4, 0.7, 0.75), "wood", False),
    "table": ((1.8, 0.9, 0.74), "wood", False),
    "sofa": ((1.8, 0.8, 0.8), "fabric", True),
    "cabinet": ((0.9, 0.5, 1.2), "cabinet", True),
    "bookshelf": ((1.0, 0.35, 1.9), "bookshelf", True),
}
CLUTTER = {"carton": ((0.5, 0.4, 0.4), "cardboard"), "person": ((0.45, 0.3, 1.7), "fabric"),
           "stand": ((0.6, 0.6, 1.3), "cabinet")}


def _rng_color(rng: np.random.Generator, lo: float = 120, hi: float = 240) -> tuple:
    return tuple(float(c) for c in rng.uniform(lo, hi, size=3))


def _on_wall(space: Space, side: str, s: float, z: float, offset: float = 0.01):
    """Centre and inward normal of a flat thing on a wall of `space`, at position `s` along
    the wall and height `z`, `offset` in front of it."""
    if side in ("y0", "y1"):
        y = space.y0 + offset if side == "y0" else space.y1 - offset
        return (s, y, z), (0.0, 1.0 if side == "y0" else -1.0, 0.0)
    x = space.x0 + offset if side == "x0" else space.x1 - offset
    return (x, s, z), (1.0 if side == "x0" else -1.0, 0.0, 0.0)


def _partition(rng: np.random.Generator, n: int, lo: float, hi: float) -> list[float]:
    return [float(rng.uniform(lo, hi)) for _ in range(n)]


class _PlanMaker:
    def __init__(self, seed: int, settings: PlanSettings) -> None:
        self.rng = np.random.default_rng(seed)
        self.s = settings
        self.spaces: list[Space] = []
        self.doors: list[dict] = []
        self.boxes: list[Box] = []
        self.posters: list[Poster] = []
        self.textures: dict[str, np.ndarray] = {}
        self.poster_widths: dict[str, float] = {}

    # -- rooms and corridors ------------------------------------------------------------------
    def floor_layout(self, floor: int, wing: bool) -> None:
        """A corridor with rooms of drawn widths and depths on both sides, and on floor 0
        the unmapped wing beyond the corridor's far end."""
        s, rng = self.s, self.rng
        widths = {side: _partition(rng, s.rooms_per_side, *s.room_width) for side in ("n", "s")}
        depths = {side: _partition(rng, s.rooms_per_side, *s.room_depth) for side in ("n", "s")}
        length = max(sum(w) + WALL_GAP * (len(w) - 1) for w in widths.values())
        corridor = self.add_space(f"F{floor}_corridor", floor, "corridor", 0.0, length,
                                  -CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH, True)
        for side in ("n", "s"):
            x = 0.0
            for k, (w, d) in enumerate(zip(widths[side], depths[side], strict=True)):
                self.add_side_room(f"F{floor}_room_{side}{k}", floor, corridor, side, x, x + w,
                                   d, True)
                x += w + WALL_GAP
        if wing:
            self.add_wing(corridor, length)

    def add_wing(self, corridor: Space, length: float) -> None:
        s, rng = self.s, self.rng
        wx0 = length + WALL_GAP
        wing = self.add_space("F0_wing_corridor", 0, "corridor", wx0, wx0 + s.wing_length,
                              -CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH, False)
        self.connect(corridor, "x1", wing, "x0", -0.8, 0.8, 2.4)
        for side in ("n", "s"):
            x = wx0
            n = s.wing_rooms_per_side
            room_w = (s.wing_length - WALL_GAP * (n - 1)) / n
            for k in range(s.wing_rooms_per_side):
                depth = float(rng.uniform(*s.room_depth))
                self.add_side_room(f"F0_wing_room_{side}{k}", 0, wing, side, x, x + room_w, depth,
                                   False)
                x += room_w + WALL_GAP

    def add_space(self, name, floor, kind, x0, x1, y0, y1, mapped) -> Space:
        style = str(self.rng.choice(tex.WALL_STYLES)) if kind == "room" else "plain"
        space = Space(name, floor, kind, x0, x1, y0, y1, mapped, style, _rng_color(self.rng))
        self.spaces.append(space)
        return space

    def add_side_room(self, name, floor, corridor, side, x0, x1, depth, mapped) -> Space:
        if side == "n":
            y0, y1 = corridor.y1 + WALL_GAP, corridor.y1 + WALL_GAP + depth
        else:
            y0, y1 = corridor.y0 - WALL_GAP - depth, corridor.y0 - WALL_GAP
        x1 = min(x1, corridor.x1)
        room = self.add_space(name, floor, "room", x0, x1, y0, y1, mapped)
        door_x = float(self.rng.uniform(x0 + 0.4, x1 - 0.4 - DOOR_WIDTH))
        if side == "n":
            self.connect(corridor, "y1", room, "y0", door_x, door_x + DOOR_WIDTH, DOOR_HEIGHT)
        else:
            self.connect(corridor, "y0", room, "y1", door_x, door_x + DOOR_WIDTH, DOOR_HEIGHT)
        return room

    def connect(self, a: Space, side_a: str, b: Space, side_b: str, s0, s1, height) -> None:
        a.openings.setdefault(side_a, []).append((s0, s1, height))
        b.openings.setdefault(side_b, []).append((s0, s1, height))
        wall_a = getattr(a, side_a)
        wall_b = getattr(b, side_b)
        axis = "x" if side_a in ("y0", "y1") else "y"
        self.doors.append({"floor": a.floor, "axis": axis, "s0": s0, "s1": s1, "height": height,
                           "a": min(wall_a, wall_b), "b": max(wall_a, wall_b),
                           "spaces": [a.name, b.name]})

    # -- furniture ------------------------------------------------------------------------------
    def furnish(self, space: Space) -> None:
        if space.kind != "room":
            return
        n = int(self.rng.integers(2, 6))
        for k in range(n):
            kind = str(self.rng.choice(list(FURNITURE)))
            self.place_box(space, f"{space.name}_{kind}{k}", kind, self.boxes)

    def place_box(self, space: Space, name: str, kind: str, boxes: list[Box],
                  size=None, texture_kind=None, against_wall=None,
                  texture: str | None = None) -> Box | None:
        """Place a box at random where it blocks no door and keeps clear of the others;
        `texture` fixes its texture (else one of its kind's three, drawn)."""
        rng = self.rng
        if size is None:
            size, texture_kind, against_wall = FURNITURE[kind]
        for _ in range(30):
            sx, sy, sz = size
            if against_wall:
                side = str(rng.choice(["x0", "x1", "y0", "y1"]))
                if side in ("x0", "x1"):
                    sx, sy = sy, sx
                x = float(rng.uniform(space.x0 + sx / 2, space.x1 - sx / 2))
                y = float(rng.uniform(space.y0 + sy / 2, space.y1 - sy / 2))
                if side == "x0":
                    x = space.x0 + sx / 2 + 0.03
                elif side == "x1":
                    x = space.x1 - sx / 2 - 0.03
                elif side == "y0":
                    y = space.y0 + sy / 2 + 0.03
                else:
                    y = space.y1 - sy / 2 - 0.03
            else:
                if rng.random() < 0.5:
                    sx, sy = sy, sx
                x = float(rng.uniform(space.x0 + sx / 2 + 0.6, space.x1 - sx / 2 - 0.6))
                y = float(rng.uniform(space.y0 + sy / 2 + 0.6, space.y1 - sy / 2 - 0.6))
            drawn = f"furniture_{texture_kind}_{int(rng.integers(3))}"
            box = Box(name, space.name, kind, texture or drawn, (x, y, space.z0), (sx, sy, sz))
            if self.blocks_door(space, box) or any(box.overlaps(o, 0.4) for o in boxes
                                                   if o.space == space.name):
                continue
            boxes.append(box)
            return box
        return None

    def blocks_door(self, space: Space, box: Box) -> bool:
        for door in self.doors:
            if space.name not in door["spaces"]:
                continue
            if door["axis"] == "x":
                dx, dy = (door["s0"] + door["s1"]) / 2, (door["a"] + door["b"]) / 2
            else:
                dx, dy = (door["a"] + door["b"]) / 2, (door["s0"] + door["s1"]) / 2
            if box.footprint_overlaps(dx, dy, 1.3):
                return True
        return False

    # -- posters --------------------------------------------------------------------------------
    def hang_posters(self, space: Space, repeated: list[str]) -> None:
        rng = self.rng
        for side in ("x0", "x1", "y0", "y1"):
            horizontal = side in ("y0", "y1")
            lo, hi = (space.x0, space.x1) if horizontal else (space.y0, space.y1)
            blocked = self.blocked_spans(space, side)
            slot = 3.0 if space.kind == "room" else 4.0
            for k in range(int((hi - lo) // slot)):
                if rng.random() > 0.7:
                    continue
                width = float(rng.uniform(0.6, 1.1))
                s = float(lo + slot * k + rng.uniform(width / 2 + 0.2, slot - width / 2 - 0.2))
                if any(b0 < s + width / 2 and s - width / 2 < b1 for b0, b1 in blocked):
                    continue
                key = self.poster_texture(repeated)
                width = self.poster_widths.setdefault(key, width)  # copies share their size
                img = self.textures[key]
                height = width * img.shape[0] / img.shape[1]
                z = space.z0 + float(rng.uniform(1.3, 1.8))
                center, normal = _on_wall(space, side, s, z)
                self.posters.append(Poster(f"{space.name}_poster_{side}{k}", space.name, key,
                                           center, normal, width, height))

    def blocked_spans(self, space: Space, side: str) -> list[tuple[float, float]]:
        """Spans of a wall where no poster may hang: its doors, with a margin."""
        return [(s0 - 0.3, s1 + 0.3) for s0, s1, _ in space.openings.get(side, [])]

    def poster_texture(self, repeated: list[str]) -> str:
        if self.rng.random() < self.s.repeated_poster_share:
            return str(self.rng.choice(repeated))
        key = f"poster_unique_{len(self.textures)}"
        self.textures[key] = tex.procedural_poster(self.rng)
        return key

    # -- the second floor -----------------------------------------------------------------------
    def copy_floor(self, repeated: list[str]) -> None:
        """Floor 1: floor 0's mapped plan shifted up, with some styles and posters changed."""
        rng, s = self.rng, self.s
        renames = {}
        for space in [sp for sp in self.spaces if sp.floor == 0 and sp.mapped]:
            new = copy.deepcopy(space)
            new.name = space.name.replace("F0_", "F1_", 1)
            new.floor = 1
            if "x1" in new.openings and new.kind == "corridor":  # no wing upstairs
                del new.openings["x1"]
            if new.kind == "room" and rng.random() > s.same_style_across_floors:
                new.wall_style = str(rng.choice(tex.WALL_STYLES))
                new.wall_color = _rng_color(rng)
            renames[space.name] = new.name
            self.spaces.append(new)
        for door in [d for d in self.doors if d["floor"] == 0]:
            if all(n in renames for n in door["spaces"]):
                self.doors.append({**door, "floor": 1,
                                   "spaces": [renames[n] for n in door["spaces"]]})
        for box in [b for b in self.boxes if b.space in renames]:
            if rng.random() < 0.7:
                self.boxes.append(Box(box.name.replace("F0_", "F1_", 1), renames[box.space],
                                      box.kind, box.texture,
                                      (box.center[0], box.center[1], box.center[2] + FLOOR_HEIGHT),
                                      box.size))
        for poster in [p for p in self.posters if p.space in renames]:
            key = poster.texture
            if rng.random() > s.same_poster_across_floors:
                key = self.poster_texture(repeated)
            c = poster.center
            width = self.poster_widths.setdefault(key, poster.width)
            height = width * self.textures[key].shape[0] / self.textures[key].shape[1]
            self.posters.append(Poster(poster.name.replace("F0_", "F1_", 1), renames[poster.space],
                                       key, (c[0], c[1], c[2] + FLOOR_HEIGHT), poster.normal,
                                       width, height))
        for space in self.spaces:
            if space.floor == 1 and space.kind == "room" and not any(
                    b.space == space.name for b in self.boxes):
                self.furnish(space)

    # -- query-time changes ---------------------------------------------------------------------
    def query_changes(self) -> list[Box]:
        """Furniture as the queries see it: some moved, clutter added that the map lacks."""
        rng = self.rng
        boxes: list[Box] = []
        for box in self.boxes:
            if rng.random() < self.s.moved_furniture_share:
                space = next(sp for sp in self.spaces if sp.name == box.space)
                for _ in range(20):
                    d = rng.uniform(-0.8, 0.8, size=2)
                    moved = Box(box.name, box.space, box.kind, box.texture,
                                (box.center[0] + d[0], box.center[1] + d[1], box.center[2]),
                                box.size)
                    inside = (space.x0 <= moved.center[0] - moved.size[0] / 2
                              and moved.center[0] + moved.size[0] / 2 <= space.x1
                              and space.y0 <= moved.center[1] - moved.size[1] / 2
                              and moved.center[1] + moved.size[1] / 2 <= space.y1)
                    if inside and not any(moved.overlaps(o, 0.05) for o in boxes
                                          if o.space == box.space):
                        boxes.append(moved)
                        break
                else:
                    boxes.append(box)
            else:
                boxes.append(box)
        for space in self.spaces:
            for k in range(int(rng.poisson(self.s.clutter_per_space))):
                kind = str(rng.choice(list(CLUTTER)))
                size, tkind = CLUTTER[kind]
                self.place_box(space, f"{space.name}_clutter{k}", kind, boxes, size, tkind,
                               bool(rng.random() < 0.3))
        return boxes

    # -- textures -------------------------------------------------------------------------------
    def make_textures(self, repeated: list[str]) -> None:
        rng = self.rng
        self.textures["ceiling"] = tex.ceiling_tiles(rng)
        self.textures["floor_corridor"] = tex.floor_tiles(rng, np.array([200.0, 195.0, 180.0]))
        self.textures["door_frame"] = tex.plain_wall(rng, np.array([110.0, 100.0, 90.0]), 1.0)
        for kind in ("wood", "fabric", "cabinet", "bookshelf", "cardboard"):
            for k in range(3):
                self.textures[f"furniture_{kind}_{k}"] = tex.furniture(kind, rng)
        for i, key in enumerate(repeated):
            self.textures[key] = tex.sample_poster(i)

    def space_textures(self) -> None:
        """Give every space its wall and floor texture; identical styles share one texture."""
        carpet_colors = [np.array(c) for c in ((120.0, 60.0, 60.0), (70.0, 90.0, 130.0),
                                               (100.0, 110.0, 80.0), (130.0, 130.0, 140.0))]
        walls: dict[tuple, str] = {}
        carpets: dict[str, str] = {}
        def texture_of(style: str, color: tuple, instance: str | None) -> str:
            key = (style, color, instance)
            if key not in walls:
                walls[key] = f"wall_{style}_{len(walls)}"
                self.textures[walls[key]] = tex.wall(style, self.rng, np.array(color),
                                                     self.plain_width_m)
            return walls[key]

        for space in self.spaces:
            self.wall_styles(space)
            space.wall_texture = texture_of(space.wall_style, space.wall_color,
                                            self.wall_instance(space))
            for side, (style, color) in sorted(space.side_styles.items()):
                space.side_textures[side] = texture_of(style, tuple(color),
                                                       self.wall_instance(space, side))
            if space.kind == "corridor":
                space.floor_texture = "floor_corridor"
                continue
            base = self.carpet_key(space)
            if base not in carpets:
                carpets[base] = f"carpet_{len(carpets)}"
                color = carpet_colors[int(self.rng.integers(len(carpet_colors)))]
                self.textures[carpets[base]] = tex.carpet(self.rng, color)
            space.floor_texture = carpets[base]

    def carpet_key(self, space: Space) -> str:
        """Rooms with one key share a carpet: here the same room on both floors."""
        return space.name.split("_", 1)[1]

    plain_width_m = 2.0  # painted walls repeat their pixels every 2 m

    def wall_instance(self, space: Space, side: str | None = None) -> str | None:
        """Walls with one style, colour and instance share one texture: here every wall
        of one style and colour."""
        return None

    def wall_styles(self, space: Space) -> None:
        """Sides with a style of their own (`Space.side_styles`): here none."""


def make_plan(seed: int, settings: PlanSettings) -> tuple[Building, list[dict]]:
    """Generator version 1: floor 1 is a copy of floor 0 (exact twins across the floors)."""
    maker = _PlanMaker(seed, settings)
    repeated = [f"poster_repeated_{i}" for i in range(settings.num_repeated_posters)]
    maker.make_textures(repeated)
    maker.floor_layout(0, wing=True)
    for space in list(maker.spaces):
        maker.furnish(space)
        maker.hang_posters(space, repeated)
    maker.copy_floor(repeated)
    maker.space_textures()
    query_boxes = maker.query_changes()
    building = Building(maker.spaces, maker.boxes, query_boxes, maker.posters, maker.textures)
    return building, maker.doors


# -- generator version 2 ----------------------------------------------------------------------


@dataclass(frozen=True)
class PlanSettingsV2(PlanSettings):
    """Version 2: each floor has its own plan; rooms draw their walls from a small building
    palette, a share of them are the "standard office" (one style, one furniture kit,
    arranged anew in each), and every room's four walls differ (door, window over a
    radiator, whiteboard, accent wall)."""

    repeated_poster_share: float = 0.2
    palette_size: int = 4
    standard_office_share: float = 0.4
    whiteboard_share: float = 0.8


STANDARD_KIT = (("desk", "furniture_wood_0"), ("desk", "furniture_wood_0"),
                ("cabinet", "furniture_cabinet_0"), ("bookshelf", "furniture_bookshelf_0"))
OPPOSITE = {"x0": "x1", "x1": "x0", "y0": "y1", "y1": "y0"}


class _PlanMakerV2(_PlanMaker):
    s: PlanSettingsV2

    def __init__(self, seed: int, settings: PlanSettingsV2) -> None:
        super().__init__(seed, settings)
        # the first entry is the standard office's paint; the others the building's styles
        self.palette = [("plain", _rng_color(self.rng))] + [
            (str(self.rng.choice(tex.WALL_STYLES)), _rng_color(self.rng))
            for _ in range(settings.palette_size - 1)]
        self.standard: set[str] = set()
        self.fixtures: dict[tuple[str, str], list[tuple[float, float]]] = {}

    def make_textures(self, repeated: list[str]) -> None:
        super().make_textures(repeated)
        self.textures["ceiling"] = tex.ceiling_tiles_v2(self.rng)
        self.textures["radiator"] = tex.radiator(self.rng)

    def add_space(self, name, floor, kind, x0, x1, y0, y1, mapped) -> Space:
        space = super().add_space(name, floor, kind, x0, x1, y0, y1, mapped)
        if kind == "room":
            if self.rng.random() < self.s.standard_office_share:
                self.standard.add(name)
                k = 0
            else:
                k = 1 + int(self.rng.integers(len(self.palette) - 1))
            space.wall_style, space.wall_color = self.palette[k]
        return space

    def furnish(self, space: Space) -> None:
        if space.name not in self.standard:
            super().furnish(space)
            return
        for k, (kind, texture) in enumerate(STANDARD_KIT):
            self.place_box(space, f"{space.name}_{kind}{k}", kind, self.boxes, texture=texture)

    def carpet_key(self, space: Space) -> str:
        return "standard" if space.name in self.standard else space.name

    plain_width_m = 6.0  # painted walls are nearly textureless, and do not repeat within 6 m

    def wall_instance(self, space: Space, side: str | None = None) -> str | None:
        """Every wall has its own texture of its space's style (paint, bricks or panels have
        no pixels that repeat from wall to wall, even in the standard offices)."""
        return space.name if side is None else f"{space.name}/{side}"

    def wall_styles(self, space: Space) -> None:
        """Each side its own instance of the space's style, unless it has an accent."""
        for side in ("x0", "x1", "y0", "y1"):
            space.side_styles.setdefault(side, (space.wall_style, space.wall_color))

    def blocked_spans(self, space: Space, side: str) -> list[tuple[float, float]]:
        return super().blocked_spans(space, side) + self.fixtures.get((space.name, side), [])

    def dress_walls(self, space: Space) -> None:
        """Make the four walls of a room differ: the door's, a window (each with its own
        view) over a radiator opposite it, a whiteboard on one side wall, an accent wall
        on the other."""
        if space.kind != "room":
            return
        rng = self.rng
        door_side = next(iter(space.openings))
        outer = OPPOSITE[door_side]
        sides = [sd for sd in ("x0", "x1", "y0", "y1") if sd not in (door_side, outer)]
        board_side, accent_side = (sides if rng.random() < 0.5 else sides[::-1])
        width = min(2.2, 0.45 * self.wall_length(space, outer))
        self.fixture(space, outer, "window", width, 1.4, 1.6,
                     tex.window_view(rng, width, 1.4))
        self.fixture(space, outer, "radiator", 1.0, 0.6, 0.45, None,
                     at=self.fixtures[space.name, outer][-1])
        if rng.random() < self.s.whiteboard_share:
            width = float(rng.uniform(1.3, 2.0))
            self.fixture(space, board_side, "whiteboard", width, 1.1, 1.45,
                         tex.whiteboard(rng, width, 1.1))
        others = [p for p in self.palette if p != (space.wall_style, space.wall_color)]
        space.side_styles[accent_side] = others[int(rng.integers(len(others)))]
        for side in ("x0", "x1", "y0", "y1"):  # no two walls show the same stretch of texture
            space.wall_phase[side] = float(rng.uniform(0.0, 20.0))

    @staticmethod
    def wall_length(space: Space, side: str) -> float:
        return space.x1 - space.x0 if side in ("y0", "y1") else space.y1 - space.y0

    def fixture(self, space: Space, side: str, kind: str, width: float, height: float,
                z: float, image: np.ndarray | None, at: tuple[float, float] | None = None):
        """A flat fixture on a wall (drawn along it unless `at`: below another one)."""
        lo, hi = (space.x0, space.x1) if side in ("y0", "y1") else (space.y0, space.y1)
        if at is None:
            s = float(self.rng.uniform(lo + width / 2 + 0.3, hi - width / 2 - 0.3))
        else:
            s = (at[0] + at[1]) / 2
        key = kind if image is None else f"{kind}_{len(self.textures)}"
        if image is not None:
            self.textures[key] = image
        center, normal = _on_wall(space, side, s, space.z0 + z)
        self.posters.append(Poster(f"{space.name}_{kind}_{side}", space.name, key, center,
                                   normal, width, height))
        self.fixtures.setdefault((space.name, side), []).append((s - width / 2 - 0.2,
                                                                 s + width / 2 + 0.2))


def make_plan_v2(seed: int, settings: PlanSettingsV2) -> tuple[Building, list[dict]]:
    """Generator version 2: two floors with their own plans (InLoc's DUC1/DUC2: one style,
    their own layouts), similar rooms rather than identical ones."""
    maker = _PlanMakerV2(seed, settings)
    repeated = [f"poster_repeated_{i}" for i in range(settings.num_repeated_posters)]
    maker.make_textures(repeated)
    maker.floor_layout(0, wing=True)
    maker.floor_layout(1, wing=False)
    for space in list(maker.spaces):
        maker.furnish(space)
        maker.dress_walls(space)
        maker.hang_posters(space, repeated)
    maker.space_textures()
    query_boxes = maker.query_changes()
    building = Building(maker.spaces, maker.boxes, query_boxes, maker.posters, maker.textures,
                        jpeg_textures=True)
    return building, maker.doors
