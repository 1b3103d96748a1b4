"""A continuous walk through the synthetic building, as a hand-held RGB-D camera records it:
the frames `trustloc track` fuses (`trustloc dataset synthetic OUT --trajectory`).

Two legs, one per floor (the building has no stairs, so the walk "takes the lift": the second
leg starts elsewhere, and the odometry has to find that break itself):
- floor 0: from the mapped corridor near its east end into the unmapped wing's corridor (a
  look around), back out into the mapped room nearest the wing (a look around);
- floor 1: from a mapped room across the corridor into the room opposite (a look around).
Each leg is planned on an occupancy grid (walls, door openings and the query-time furniture,
with a body's margin), walked at WALK_STEP_M a frame with the heading looking ahead along the
path, turning at most WALK_TURN_DEG a frame, with a head bob in height, pitch and roll.
About 385–485 frames on the default building (seeds 0–3), depending on its plan.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from .building import Building, Space

WALK_STEP_M = 0.1
WALK_TURN_DEG = 4.0
EYE_HEIGHT = 1.5
GRID_M = 0.1
BODY_MARGIN_M = 0.4  # from walls and furniture
LOOKAHEAD_M = 0.6


@dataclass(frozen=True)
class WalkFrame:
    space: str
    mapped: bool
    leg: int
    view: tuple  # (centre, yaw°, pitch°, roll°) as `generate.pose_from_angles` takes them


def _shifted_pairs(index: np.ndarray, di: int, dj: int) -> tuple[np.ndarray, np.ndarray]:
    """index[i, j] and index[i + di, j + dj] over every (i, j) where both exist."""
    h, w = index.shape
    i0, i1, j0, j1 = max(0, -di), h - max(0, di), max(0, -dj), w - max(0, dj)
    return index[i0:i1, j0:j1], index[i0 + di:i1 + di, j0 + dj:j1 + dj]


class _FloorGrid:
    """Free cells of one floor: inside a space (away from its walls and the query-time
    furniture) or in a door's opening and the approach to it."""

    def __init__(self, building: Building, doors: list[dict], floor: int) -> None:
        self.spaces = [s for s in building.spaces if s.floor == floor]
        x0 = min(s.x0 for s in self.spaces) - 1.0
        y0 = min(s.y0 for s in self.spaces) - 1.0
        x1 = max(s.x1 for s in self.spaces) + 1.0
        y1 = max(s.y1 for s in self.spaces) + 1.0
        self.origin = np.array([x0, y0])
        self.shape = (int(math.ceil((x1 - x0) / GRID_M)), int(math.ceil((y1 - y0) / GRID_M)))
        xs, ys = self.centres
        free = np.zeros(self.shape, bool)
        for space in self.spaces:
            free |= self._inside(space, xs, ys)
        for door in doors:
            if door["floor"] == floor:
                free |= self._door(door, xs, ys)
        for box in building.query_furniture:
            if any(s.name == box.space for s in self.spaces):
                free &= ~((np.abs(xs - box.center[0]) <= box.size[0] / 2 + BODY_MARGIN_M)
                          & (np.abs(ys - box.center[1]) <= box.size[1] / 2 + BODY_MARGIN_M))
        # pockets the body cannot walk into (between furniture and walls) are not free
        labels, _ = ndimage.label(free, structure=np.ones((3, 3)))
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        self.free = labels == int(np.argmax(sizes))

    @functools.cached_property
    def _graph(self) -> tuple[np.ndarray, object, np.ndarray]:
        """The free cells' indices on the grid (−1: not free), their 8-connected graph
        (edges weighted by length) and each free cell's (i, j)."""
        index = -np.ones(self.shape, int)
        index[self.free] = np.arange(int(self.free.sum()))
        rows, cols, weights = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a, b = _shifted_pairs(index, di, dj)
            both = (a >= 0) & (b >= 0)
            rows.append(a[both])
            cols.append(b[both])
            weights.append(np.full(int(both.sum()), math.hypot(di, dj)))
        n = int(self.free.sum())
        return index, coo_matrix((np.concatenate(weights),
                                  (np.concatenate(rows), np.concatenate(cols))),
                                 shape=(n, n)).tocsr(), np.argwhere(self.free)

    @functools.cached_property
    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """The x and y of every cell's centre."""
        i, j = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        return self.origin[0] + (i + 0.5) * GRID_M, self.origin[1] + (j + 0.5) * GRID_M

    @staticmethod
    def _inside(space: Space, xs, ys) -> np.ndarray:
        m = BODY_MARGIN_M
        return ((xs >= space.x0 + m) & (xs <= space.x1 - m)
                & (ys >= space.y0 + m) & (ys <= space.y1 - m))

    @staticmethod
    def _door(door: dict, xs, ys) -> np.ndarray:
        along, across = (xs, ys) if door["axis"] == "x" else (ys, xs)
        return ((along >= door["s0"] + 0.25) & (along <= door["s1"] - 0.25)
                & (across >= door["a"] - BODY_MARGIN_M - 0.1)
                & (across <= door["b"] + BODY_MARGIN_M + 0.1))

    def cell(self, xy) -> tuple[int, int]:
        """The free cell nearest to `xy`."""
        xs, ys = self.centres
        d = np.where(self.free, (xs - xy[0]) ** 2 + (ys - xy[1]) ** 2, np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), self.shape)
        return int(i), int(j)

    def point(self, cell) -> np.ndarray:
        return self.origin + (np.asarray(cell, float) + 0.5) * GRID_M

    def path(self, start, goal) -> np.ndarray:
        """The shortest 8-connected path of free cells from `start` to `goal` (points)."""
        index, graph, cells_of = self._graph
        s, g = index[self.cell(start)], index[self.cell(goal)]
        _, previous = dijkstra(graph, directed=False, indices=s, return_predecessors=True)
        if previous[g] < 0 and g != s:
            raise RuntimeError(f"the walk cannot get from {start} to {goal}")
        chain = [g]
        while chain[-1] != s:
            chain.append(previous[chain[-1]])
        return np.array([self.point(cells_of[k]) for k in chain[::-1]])

    def line_free(self, p, q) -> bool:
        n = max(2, int(np.linalg.norm(q - p) / (GRID_M / 2)))
        for t in np.linspace(0.0, 1.0, n):
            i, j = ((p + t * (q - p) - self.origin) / GRID_M).astype(int)
            if not (0 <= i < self.shape[0] and 0 <= j < self.shape[1]) or not self.free[i, j]:
                return False
        return True

    def shortcut(self, points: np.ndarray) -> np.ndarray:
        """The path with every corner that a straight free line can skip removed."""
        out, i = [points[0]], 0
        while i < len(points) - 1:
            j = len(points) - 1
            while j > i + 1 and not self.line_free(points[i], points[j]):
                j -= 1
            out.append(points[j])
            i = j
        return np.array(out)

    def space_at(self, xy) -> Space | None:
        return next((s for s in self.spaces if s.contains(xy[0], xy[1])), None)


def _door_x(doors: list[dict], room: Space) -> float:
    door = next(d for d in doors if room.name in d["spaces"])
    return (door["s0"] + door["s1"]) / 2


def _inner_point(room: Space, rng: np.random.Generator) -> np.ndarray:
    """A point in the room's middle half, drawn."""
    return np.array([rng.uniform(room.x0, room.x1) * 0.5 + (room.x0 + room.x1) / 4,
                     rng.uniform(room.y0, room.y1) * 0.5 + (room.y0 + room.y1) / 4])


def _legs(building: Building, doors: list[dict], rng: np.random.Generator):
    """Per floor: the goals a leg walks to in turn and whether to look around there."""
    def rooms(floor: int, mapped: bool) -> list[Space]:
        return sorted((s for s in building.spaces if s.floor == floor and s.kind == "room"
                       and s.mapped == mapped), key=lambda s: (_door_x(doors, s), s.name))

    corridor = building.space("F0_corridor")
    first, second = rooms(0, True), rooms(1, True)
    start = np.array([corridor.x1 - rng.uniform(2.0, 3.0), rng.uniform(-0.3, 0.3)])
    legs = [[(start, False)]]
    wing = [s for s in building.spaces if s.kind == "corridor" and not s.mapped]
    if wing:
        legs[0].append((np.array([wing[0].x0 + rng.uniform(3.0, 4.0), 0.0]), True))
    legs[0].append((_inner_point(first[-1], rng), True))
    k = int(rng.integers(len(second)))
    across = min((s for s in second if (s.y0 > 0) != (second[k].y0 > 0)),
                 key=lambda s: abs(_door_x(doors, s) - _door_x(doors, second[k])))
    legs.append([(_inner_point(second[k], rng), False), (_inner_point(across, rng), True)])
    return legs


def _resample(polyline: np.ndarray, step: float) -> np.ndarray:
    lengths = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(lengths)])
    at = np.arange(0.0, s[-1], step) if s[-1] > 0 else np.zeros(1)
    return np.stack([np.interp(at, s, polyline[:, 0]), np.interp(at, s, polyline[:, 1])], 1)


def _wrap(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0


class _Walker:
    """Frames (x, y, yaw) at most WALK_STEP_M and WALK_TURN_DEG apart."""

    def __init__(self) -> None:
        self.frames = []

    def turn_to(self, xy, yaw: float) -> None:
        while abs(delta := _wrap(yaw - self.frames[-1][2])) > WALK_TURN_DEG:
            self.frames.append((*xy, self.frames[-1][2] + math.copysign(WALK_TURN_DEG, delta)))

    def walk(self, points: np.ndarray) -> None:
        ahead = max(1, round(LOOKAHEAD_M / WALK_STEP_M))
        for k, xy in enumerate(points):
            target = points[min(k + ahead, len(points) - 1)]
            yaw = (math.degrees(math.atan2(*(target - xy)[::-1]))
                   if np.linalg.norm(target - xy) > 1e-6 or not self.frames
                   else self.frames[-1][2])
            if not self.frames:
                self.frames.append((*xy, yaw))
                continue
            self.turn_to(self.frames[-1][:2], yaw)
            self.frames.append((*xy, self.frames[-1][2] + _wrap(yaw - self.frames[-1][2])))

    def look_around(self, rng: np.random.Generator) -> None:
        x, y, yaw = self.frames[-1]
        self.turn_to((x, y), yaw + float(rng.choice([-1, 1]) * rng.uniform(60, 120)))


def plan_walk(building: Building, doors: list[dict], rng: np.random.Generator
              ) -> list[WalkFrame]:
    """The walk's frames in time order (see the module's docstring)."""
    out = []
    for leg, goals in enumerate(_legs(building, doors, rng)):
        grid = _FloorGrid(building, doors, leg)
        walker, position = _Walker(), grid.point(grid.cell(goals[0][0]))
        for goal, look in goals[1:]:
            path = grid.shortcut(grid.path(position, goal))
            walker.walk(_resample(path, WALK_STEP_M)[1 if walker.frames else 0:])
            position = path[-1]
            if look:
                walker.look_around(rng)
        out += _frames_of_leg(walker.frames, grid, leg, rng)
    return out


def _frames_of_leg(frames: list, grid: _FloorGrid, leg: int,
                   rng: np.random.Generator) -> list[WalkFrame]:
    """The walked (x, y, yaw) with the eye's height and a head bob (height, pitch, roll)."""
    phase = rng.uniform(0, 2 * math.pi, size=3)
    out = []
    for k, (x, y, yaw) in enumerate(frames):
        space = grid.space_at((x, y)) or min(
            grid.spaces, key=lambda s: max(s.x0 - x, x - s.x1, s.y0 - y, y - s.y1))
        z = space.z0 + EYE_HEIGHT + 0.02 * math.sin(2 * math.pi * k / 6 + phase[0])
        pitch = 3.0 * math.sin(2 * math.pi * k / 45 + phase[1])
        roll = 1.5 * math.sin(2 * math.pi * k / 12 + phase[2])
        out.append(WalkFrame(space.name, space.mapped, leg,
                             (np.array([x, y, z]), yaw % 360.0, pitch, roll)))
    return out
