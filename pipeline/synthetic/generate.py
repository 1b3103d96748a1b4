"""`trustloc dataset synthetic OUT --size S --seed N`: render the synthetic building to disk.

The layout written here is trustloc's own dataset layout (see `pipeline.datasets.layout`).
Everything is drawn from `seed`: the same seed, size and generator version give the same
bytes. Version 1 (floor 1 a copy of floor 0) stays reproducible for the numbers measured on
it; version 2, the default, gives each floor its own plan (see `plan.make_plan_v2`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import pickle
import shutil
import signal
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from core.atomic import atomic_write_text
from core.camera import Camera
from core.pose import Pose, write_poses
from verification.render import Lighting, Renderer, contexts_made

from .. import interrupts
from ..datasets import layout
from .building import Building, Space, furniture_meshes, structure_builder
from .plan import PlanSettings, PlanSettingsV2, make_plan, make_plan_v2
from .presets import GENERATOR_VERSION, GENERATOR_VERSIONS, SIZES, SizePreset
from .walk import WALK_STEP_M, WALK_TURN_DEG, WalkFrame, plan_walk

logger = logging.getLogger("pipeline")

DB_HFOV_DEG = 60.0  # InLoc's cutouts: 60° horizontal field of view
QUERY_HFOV_DEG = 68.0
SCAN_HEIGHT = 1.5
UNMAPPED_SHARE = 0.1
WALK_STREAM = 7919  # the walk's random stream, beside the building's
KINECT_RANGE_M = (0.5, 4.5)


class DatasetExistsError(FileExistsError):
    pass


def camera_for_fov(width: int, height: int, hfov_deg: float) -> Camera:
    f = width / 2 / math.tan(math.radians(hfov_deg) / 2)
    return Camera.pinhole(width, height, f)


def pose_from_angles(center, yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> Pose:
    """cam_from_world of a camera at `center` looking along yaw (from +x, ccw), pitch (up +)."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # world_from_cam
    world_from_cam = (
        Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
        @ Rotation.from_euler("y", -pitch_deg, degrees=True).as_matrix()
        @ base
        @ Rotation.from_euler("z", roll_deg, degrees=True).as_matrix()
    )
    return Pose.from_center(world_from_cam.T, np.asarray(center, dtype=np.float64))


def _free(space: Space, boxes, x: float, y: float, margin: float) -> bool:
    return space.contains(x, y, margin) and not any(
        b.space == space.name and b.footprint_overlaps(x, y, margin) for b in boxes)


def scan_positions(building: Building, spacing: float) -> list[tuple[Space, np.ndarray]]:
    """Scanner positions on a grid through the free space of every mapped space."""
    scans = []
    for space in building.spaces:
        if not space.mapped:
            continue
        nx = max(1, round((space.x1 - space.x0) / spacing))
        ny = max(1, round((space.y1 - space.y0) / spacing))
        for i in range(nx):
            for j in range(ny):
                x = space.x0 + (i + 0.5) * (space.x1 - space.x0) / nx
                y = space.y0 + (j + 0.5) * (space.y1 - space.y0) / ny
                for dx, dy in ((0, 0), (0.5, 0), (-0.5, 0), (0, 0.5), (0, -0.5)):
                    if _free(space, building.map_furniture, x + dx, y + dy, 0.4):
                        scans.append((space, np.array([x + dx, y + dy, space.z0 + SCAN_HEIGHT])))
                        break
    return scans


def sample_query_positions(building: Building, rng: np.random.Generator, count: int):
    """(space, centre) for each query; about a tenth in spaces that no database image sees."""
    mapped = [s for s in building.spaces if s.mapped]
    unmapped = [s for s in building.spaces if not s.mapped]
    num_unmapped = round(count * UNMAPPED_SHARE) if unmapped else 0
    out = []
    for k in range(count):
        pool = unmapped if k < num_unmapped else mapped
        weights = np.array([s.area for s in pool])
        for _ in range(1000):
            space = pool[int(rng.choice(len(pool), p=weights / weights.sum()))]
            x = rng.uniform(space.x0, space.x1)
            y = rng.uniform(space.y0, space.y1)
            if _free(space, building.query_furniture, x, y, 0.45):
                out.append((space, np.array([x, y, space.z0 + rng.uniform(1.2, 1.8)])))
                break
        else:
            raise RuntimeError("could not place a query in the building's free space")
    order = rng.permutation(count)
    return [out[i] for i in order]


def query_conditions(rng: np.random.Generator) -> dict:
    """Lighting and sensor conditions of one query, different from the database's."""
    warm = rng.uniform(-0.15, 0.15)
    ambient = rng.uniform(0.2, 0.7)
    return {
        "lighting": Lighting(
            ambient=(ambient * (1 + warm), ambient, ambient * (1 - warm)),
            sun_direction=tuple(rng.normal(size=3) * [1, 1, 0.5] + [0, 0, -1]),
            sun_color=(1.0, 1.0 - abs(warm) / 2, 1.0 - abs(warm)),
            sun_intensity=float(rng.uniform(0.8, 3.0)),
            headlight_intensity=float(rng.uniform(0.5, 2.0)),
        ),
        "noise_sigma": float(rng.uniform(1.0, 6.0)),
        "blur_px": float(rng.choice([0.0, 0.0, rng.uniform(2.0, 9.0)])),
        "blur_angle_deg": float(rng.uniform(0, 180)),
        "gain": float(rng.uniform(0.8, 1.2)),
    }


def apply_sensor(image: np.ndarray, cond: dict, rng: np.random.Generator) -> np.ndarray:
    """Motion blur, exposure gain and sensor noise on a rendered RGB image."""
    img = image.astype(np.float32)
    length = cond["blur_px"]
    if length >= 1.0:
        size = int(math.ceil(length)) | 1
        kernel = np.zeros((size, size), np.float32)
        kernel[size // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D((size / 2 - 0.5, size / 2 - 0.5), cond["blur_angle_deg"], 1)
        kernel = cv2.warpAffine(kernel, rot, (size, size))
        img = cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-6))
    img = img * cond["gain"] + rng.normal(0.0, cond["noise_sigma"], size=img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _write_jpeg(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise OSError(f"cannot write {path}")


def _write_depth(path: Path, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # millimetres in 16 bits; 65535 is left unused, as some readers take it for "no data"
    mm = np.clip(np.rint(depth * 1000.0), 0, 65534).astype(np.uint16)
    # a compression level named makes OpenCV use zlib's default strategy instead of its
    # run-length one: a rendered depth map (planes) in ~7 KB instead of ~150, read in half
    # the time, the same values
    if not cv2.imwrite(str(path), mm, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"cannot write {path}")


def _prepare_output(out: Path, overwrite: bool) -> Path:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise DatasetExistsError(
                f"{out} already exists and is not empty; pass --overwrite to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))


def main(out: str | Path, size: str = "default", seed: int = 0, overwrite: bool = False,
         platform: str | None = None, version: str = GENERATOR_VERSION,
         trajectory: bool = False, trajectory_stride: int = 1, jobs: int | None = None,
         ) -> Path:
    """Render the synthetic building `size` from `seed` into `out` with generator `version`;
    returns `out`. With `trajectory` the queries are a continuous RGB-D walk (`walk.py`;
    every `trajectory_stride`-th frame of it) instead of the scattered queries: the database
    and the model are the same bytes as without it. `jobs`: processes drawing the frames (1
    or 2; default 2 where this process may use two cores or more; see `_render_all`); the
    same bytes either way."""
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r}; valid sizes: {', '.join(SIZES)}")
    version = str(version)
    if version not in GENERATOR_VERSIONS:
        raise ValueError(f"unknown generator version {version!r}; valid versions: "
                         f"{', '.join(GENERATOR_VERSIONS)}")
    if jobs is None:
        jobs = min(2, len(os.sched_getaffinity(0)))
    if jobs not in (1, 2):
        raise ValueError(f"the building is drawn by 1 or 2 processes, not {jobs}")
    if trajectory_stride < 1:
        raise ValueError(f"the trajectory's stride must be at least 1, got {trajectory_stride}")
    preset = SIZES[size]
    out = Path(out)
    tmp = _prepare_output(out, overwrite)
    try:
        _generate(tmp, size, preset, seed, platform, version,
                  trajectory_stride if trajectory else None, jobs)
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("wrote the synthetic building %s (seed %d) to %s", size, seed, out)
    return out


def _conditions_record(cond: dict) -> dict:
    """A query's conditions as dataset.json lists them (the lighting as a plain dict)."""
    return {**{k: v for k, v in cond.items() if k != "lighting"},
            "lighting": asdict(cond["lighting"])}


def structured_light_depth(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A Kinect-v1-like depth map (the sensor of 7-Scenes) from an exact one: axial noise
    σ = 1.425e-3 · z² m (Khoshelham & Elberink, Sensors 2012) and no depth outside the
    sensor's range (KINECT_RANGE_M); 0 stays 0 (no surface)."""
    noisy = depth + rng.normal(size=depth.shape).astype(np.float32) * 1.425e-3 * depth ** 2
    near, far = KINECT_RANGE_M
    return np.where((depth >= near) & (depth <= far), noisy, 0.0).astype(np.float32)


def _render_walk(root: Path, renderer: Renderer, camera: Camera, frames: list[WalkFrame],
                 seed: int, tick: Callable[[], None]) -> tuple[dict[str, Pose], dict[str, dict]]:
    """The walk's frames as queries, with a structured-light sensor's depth: one lighting per
    leg (a recording's light does not change frame to frame), sensor noise and an occasional
    motion blur per frame."""
    rng = np.random.default_rng([seed, WALK_STREAM, 1])
    conditions = {leg: query_conditions(rng) for leg in sorted({f.leg for f in frames})}
    poses, meta = {}, {}
    for k, frame in enumerate(frames):
        name = f"walk/frame_{k:04d}.jpg"
        pose = pose_from_angles(*frame.view)
        cond = {**conditions[frame.leg],
                "blur_px": float(rng.uniform(1.5, 4.0)) if rng.random() < 0.2 else 0.0}
        color, depth = renderer.render(camera, pose, cond["lighting"])
        _write_jpeg(root / layout.QUERY_IMAGES / name, apply_sensor(color, cond, rng))
        _write_depth(root / layout.QUERY_DEPTH / layout.depth_name(name),
                     structured_light_depth(depth, rng))
        poses[name] = pose
        meta[name] = {"space": frame.space, "mapped": frame.mapped, "leg": frame.leg,
                      **_conditions_record(cond)}
        tick()
    return poses, meta


def _render_queries(root: Path, renderer: Renderer, camera: Camera, queries: list,
                    rng: np.random.Generator, tick: Callable[[], None],
                    ) -> tuple[dict[str, Pose], dict[str, dict]]:
    """The scattered queries: a pose, lighting and sensor drawn from `rng` for each."""
    poses, meta = {}, {}
    for k, (space, center) in enumerate(queries):
        name = f"query_{k:04d}.jpg"
        pose = pose_from_angles(center, rng.uniform(0, 360), rng.uniform(-20, 20),
                                rng.uniform(-5, 5))
        cond = query_conditions(rng)
        color, _ = renderer.render(camera, pose, cond["lighting"])
        _write_jpeg(root / layout.QUERY_IMAGES / name, apply_sensor(color, cond, rng))
        poses[name] = pose
        meta[name] = {"space": space.name, "mapped": space.mapped, **_conditions_record(cond)}
        tick()
    return poses, meta


class _Scene(NamedTuple):
    """What a renderer of the building needs: its structure and both sets of furniture."""
    structure: list
    map_furniture: list
    query_furniture: list
    platform: str | None


QueryPhase = Callable[[Renderer, Callable[[], None]], tuple[dict[str, Pose], dict[str, dict]]]


def _render_share(root: Path, scene: _Scene, camera: Camera, views: list[tuple[str, Pose]],
                  queries: QueryPhase | None, tick: Callable[[], None],
                  ) -> tuple[dict[str, Pose], dict[str, dict]]:
    """One renderer's share of the building: database `views` (name, pose) with the map's
    furniture, then, with `queries`, the query phase with the query-time furniture."""
    with Renderer(scene.structure, platform=scene.platform) as renderer:
        renderer.add_meshes(scene.map_furniture)
        for name, pose in views:
            color, depth = renderer.render(camera, pose)
            _write_jpeg(root / layout.DB_IMAGES / name, color)
            _write_depth(root / layout.DB_DEPTH / layout.depth_name(name), depth)
            tick()
        if queries is None:
            return {}, {}
        renderer.clear_extra()
        renderer.add_meshes(scene.query_furniture)
        return queries(renderer, tick)


def _render_all(root: Path, scene: _Scene, camera: Camera, views: list[tuple[str, Pose]],
                queries: QueryPhase, num_queries: int, jobs: int,
                ) -> tuple[dict[str, Pose], dict[str, dict]]:
    """Every database view and the query phase. With `jobs` = 2 (and `can_fork()`) a
    forked process draws the last database views and the queries, as many frames as this
    one draws of the first views: one renderer's frame keeps only about 1.5 cores busy
    (llvmpipe's threads; pyrender's Python holds the GIL, so a second renderer in a thread
    gained nothing). A frame's pixels depend neither on the renderer nor on the frames drawn
    before it, so the bytes are those of one renderer."""
    total = len(views) + num_queries
    if jobs < 2 or not can_fork():  # (asked before a progress bar starts its thread)
        with tqdm(total=total, desc="renders", unit="img") as bar:
            return _render_share(root, scene, camera, views, queries, lambda: bar.update(1))
    first = min(len(views), (total + 1) // 2)
    logger.debug("rendering in two processes: %d frames here, %d in a forked one", first,
                 total - first)
    child = _ForkedShare(root, lambda tick: _render_share(root, scene, camera, views[first:],
                                                          queries, tick))
    try:
        with tqdm(total=total, desc="renders", unit="img") as bar:
            drawn = [0]

            def show() -> None:
                bar.update(drawn[0] + child.progress() - bar.n)

            def tick() -> None:
                drawn[0] += 1
                show()

            _render_share(root, scene, camera, views[:first], None, tick)
            return child.result(show)
    finally:
        child.stop()


def can_fork() -> bool:
    """Whether this process may fork a renderer: no Python thread but the main one and the
    CLI's signal thread (which only waits on its queue; a lock another thread held would stay
    locked in the child) and no GL context made yet (Mesa's state is not meant to be shared
    across a fork)."""
    others = [t for t in threading.enumerate()
              if t is not threading.main_thread() and t.name != interrupts.RESEND_THREAD]
    return hasattr(os, "fork") and not others and not contexts_made()


class _ForkedShare:
    """`work(tick)` in a forked child: its result (or its error's traceback) comes back
    through a file, `tick()` counts its frames in shared memory, and it ends when this
    process does."""

    def __init__(self, folder: Path, work: Callable[[Callable[[], None]], object]) -> None:
        import multiprocessing

        self._count = multiprocessing.get_context("fork").Value("i", 0, lock=False)
        handle, name = tempfile.mkstemp(prefix=".second-renderer-", dir=folder)
        os.close(handle)
        self._file = Path(name)
        parent = os.getpid()
        self.pid = os.fork()
        if self.pid == 0:  # the child: never returns
            code = 1
            try:
                def tick() -> None:
                    if os.getppid() != parent:  # its parent is gone: so is the work
                        os._exit(1)
                    self._count.value += 1

                outcome = ("ok", work(tick))
                code = 0
            except BaseException:
                outcome = ("error", traceback.format_exc())
            try:
                self._file.write_bytes(pickle.dumps(outcome))
            finally:
                os._exit(code)

    def progress(self) -> int:
        return self._count.value

    def result(self, show: Callable[[], None]):
        """Wait for the child (calling `show()` as it goes); its result, or a RuntimeError
        with its traceback."""
        while True:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            show()
            if pid:
                break
            time.sleep(0.1)
        self.pid = 0
        try:
            kind, value = pickle.loads(self._file.read_bytes())
        except (OSError, EOFError, pickle.UnpicklingError):
            kind, value = "error", f"it ended with status {status} and no result"
        if kind != "ok":
            raise RuntimeError(f"the second renderer failed:\n{value}")
        return value

    def stop(self) -> None:
        """Kill the child if it still runs (this process failed or was interrupted)."""
        if self.pid:
            os.kill(self.pid, signal.SIGKILL)
            os.waitpid(self.pid, 0)
            self.pid = 0
        self._file.unlink(missing_ok=True)


def _generate(root: Path, size: str, preset: SizePreset, seed: int, platform: str | None,
              version: str, walk_stride: int | None, jobs: int) -> None:
    rng = np.random.default_rng(seed)
    if version == "1":
        settings = PlanSettings(rooms_per_side=preset.rooms_per_side)
        building, doors = make_plan(int(rng.integers(2**31)), settings)
    else:
        settings = PlanSettingsV2(rooms_per_side=preset.rooms_per_side)
        building, doors = make_plan_v2(int(rng.integers(2**31)), settings)
    structure = structure_builder(building, doors).meshes(building.textures,
                                                          building.jpeg_textures)
    map_furniture = furniture_meshes(building, building.map_furniture)
    query_furniture = furniture_meshes(building, building.query_furniture)

    db_camera = camera_for_fov(preset.width, preset.height, DB_HFOV_DEG)
    query_camera = camera_for_fov(preset.width, preset.height, QUERY_HFOV_DEG)
    scans = scan_positions(building, preset.scan_spacing)
    queries = sample_query_positions(building, rng, preset.num_queries)

    db_poses = {f"F{space.floor}/{k:03d}/cutout_{k:03d}_{yaw:g}_{pitch:g}.jpg":
                pose_from_angles(center, yaw, pitch)
                for k, (space, center) in enumerate(scans)
                for yaw in np.arange(preset.yaws) * 360.0 / preset.yaws
                for pitch in preset.pitches}
    if walk_stride is not None:  # drawn from a stream of its own: the rest is unchanged
        frames = plan_walk(building, doors, np.random.default_rng([seed, WALK_STREAM]))
        frames = frames[::walk_stride]
        num_queries = len(frames)

        def query_phase(renderer, tick):
            return _render_walk(root, renderer, query_camera, frames, seed, tick)
    else:
        num_queries = len(queries)

        def query_phase(renderer, tick):
            return _render_queries(root, renderer, query_camera, queries, rng, tick)
    scene = _Scene(structure, map_furniture, query_furniture, platform)
    query_poses, query_meta = _render_all(root, scene, db_camera, list(db_poses.items()),
                                          query_phase, num_queries, jobs)

    layout.write_cameras(root / layout.DB_CAMERAS, {n: db_camera for n in db_poses})
    write_poses(root / layout.DB_POSES, db_poses)
    layout.write_cameras(root / layout.QUERY_CAMERAS, {n: query_camera for n in query_poses})
    write_poses(root / layout.QUERY_POSES, query_poses)
    model = root / layout.DENSE_MODEL
    model.parent.mkdir(parents=True, exist_ok=True)
    model.write_bytes(trimesh.Scene(structure + map_furniture).export(file_type="glb"))
    (root / layout.BUILDING).write_text(
        json.dumps(building.summary(), indent=1, sort_keys=True), encoding="utf-8")
    if walk_stride is not None:
        atomic_write_text(root / layout.QUERY_SEQUENCE, "".join(f"{n}\n" for n in query_poses))
    info = {
        "format": layout.FORMAT, "layout_version": layout.LAYOUT_VERSION,
        "generator": "trustloc.synthetic", "generator_version": version,
        "seed": seed, "size": size, "preset": asdict(preset), "plan": asdict(settings),
        "num_database": len(db_poses), "num_queries": len(query_poses),
        "unmapped_queries": sorted(n for n, m in query_meta.items() if not m["mapped"]),
        "queries": query_meta, "depth_scale": layout.DEPTH_SCALE,
        "dense_model": str(layout.DENSE_MODEL),
        **({"trajectory": {"stride": walk_stride, "step_m": WALK_STEP_M * walk_stride,
                           "max_turn_deg": WALK_TURN_DEG * walk_stride}}
           if walk_stride is not None else {}),
    }
    (root / layout.INFO).write_text(json.dumps(info, indent=1, sort_keys=True), encoding="utf-8")
