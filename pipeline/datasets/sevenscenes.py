"""Microsoft 7-Scenes (RGB-D frames with KinectFusion poses) behind the `Dataset` interface.

Layouts: one folder of frames with `database.txt` and `queries.txt` beside them (a frame name
such as `frame-000123` per line), or a scene folder with `seq-XX/` sequences and
`TrainSplit.txt` / `TestSplit.txt` (`sequence1` per line). Frames are
`frame-XXXXXX.color.png|jpg`, `.depth.png` (depth camera, mm, 0 and 65535 invalid) and
`.pose.txt` (4×4 camera-to-world).

The depth is not registered to the RGB image: every depth pixel is back-projected with the
depth camera (585/585/320/240), moved into the RGB camera with the generic Kinect calibration
below, and projected with the RGB camera (525/525/320/240), keeping the nearest point per RGB
pixel. Both intrinsics are given in OpenCV's convention and converted here to COLMAP's (+0.5).
Pose rotations (determinant ≈ 0.9996) are projected onto SO(3).
"""

from __future__ import annotations

import hashlib
import logging
import os
import warnings
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from core.camera import Camera
from core.pose import Pose, PoseError
from core.textfile import numbered_lines

from .base import Dataset, DatasetError, DepthPoints, decode_image_file, depth_to_world, read_image

logger = logging.getLogger("pipeline")

RGB_CAMERA = Camera("PINHOLE", 640, 480, (525.0, 525.0, 320.5, 240.5))
DEPTH_CAMERA = Camera("PINHOLE", 640, 480, (585.0, 585.0, 320.5, 240.5))
DEPTH_TO_RGB = np.array([
    [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03,
     -2.5558943178152542e-02],
    [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03,
     1.0109636268061706e-04],
    [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01,
     2.0318321729487039e-03],
    [0.0, 0.0, 0.0, 1.0]])


def register_depth(depth_mm: np.ndarray) -> np.ndarray:
    """Depth-camera depth (uint16 mm) → z-depth in metres on the RGB pixel grid (NaN holes)."""
    h, w = depth_mm.shape
    raw = depth_mm.astype(np.float64).ravel()
    valid = (raw > 0) & (raw < 65535)
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([cols.ravel(), rows.ravel()], axis=1)[valid]
    z = raw[valid] / 1000.0
    rays = DEPTH_CAMERA.unproject(pix)
    points = np.column_stack([rays * z[:, None], z]) @ DEPTH_TO_RGB[:3, :3].T + DEPTH_TO_RGB[:3, 3]
    uv = RGB_CAMERA.project(points)
    c = np.floor(uv[:, 0]).astype(np.int64)
    r = np.floor(uv[:, 1]).astype(np.int64)
    ok = np.isfinite(uv).all(1) & (c >= 0) & (c < w) & (r >= 0) & (r < h) & (points[:, 2] > 0)
    zbuf = np.full(h * w, np.inf)
    np.minimum.at(zbuf, r[ok] * w + c[ok], points[ok, 2])  # the nearest point wins
    zbuf[~np.isfinite(zbuf)] = np.nan
    return zbuf.reshape(h, w)


def read_pose(path: Path) -> Pose:
    """`frame-XXXXXX.pose.txt` (camera-to-world) → cam_from_world."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file: reported below, not warned
            matrix = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: cannot read a 4x4 pose: {err}") from None
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise DatasetError(f"{path}: expected a finite 4x4 matrix, got shape {matrix.shape}")
    try:
        world_from_cam = Pose.from_matrix(matrix)
    except PoseError as err:
        raise DatasetError(f"{path}: {err}") from None
    return world_from_cam.inverse()


def _read_list(path: Path) -> list[str]:
    return [line.text for line in numbered_lines(path, "the frame list", DatasetError)]


def is_sevenscenes(root: Path) -> bool:
    return ((root / "database.txt").is_file() and (root / "queries.txt").is_file()) or (
        (root / "TrainSplit.txt").is_file() and (root / "TestSplit.txt").is_file())


class SevenScenes(Dataset):
    """Database and query frames of one 7-Scenes scene, in either layout."""

    has_query_depth = True  # every frame is RGB-D

    def __init__(self, root: str | Path, cache_dir: str | Path | None = None,
                 tsdf_voxel: float = 0.02) -> None:
        self.root = Path(root)
        self.name = f"7scenes-{self.root.name}"
        self.tsdf_voxel = tsdf_voxel
        self.cache_dir = Path(cache_dir or os.environ.get("TRUSTLOC_CACHE",
                                                          Path.home() / ".cache" / "trustloc"))
        if (self.root / "database.txt").is_file():
            self._db = [self._frame(n) for n in _read_list(self.root / "database.txt")]
            self._queries = [self._frame(n) for n in _read_list(self.root / "queries.txt")]
        elif (self.root / "TrainSplit.txt").is_file():
            self._db = self._split("TrainSplit.txt")
            self._queries = self._split("TestSplit.txt")
        else:
            raise DatasetError(f"{self.root}: not a 7-Scenes scene: expected database.txt and "
                               "queries.txt, or TrainSplit.txt and TestSplit.txt")
        if not self._db:
            raise DatasetError(f"{self.root}: the database is empty")
        self._poses: dict[str, Pose] = {}

    def _frame(self, name: str, folder: Path | None = None) -> str:
        folder = folder or self.root
        stem = name.removesuffix(".color.png").removesuffix(".color.jpg")
        for ext in (".color.png", ".color.jpg"):
            if (folder / f"{stem}{ext}").is_file():
                return str((folder / f"{stem}{ext}").relative_to(self.root))
        raise DatasetError(f"{folder / stem}.color.png: frame is missing (nor .color.jpg)")

    def _split(self, listing: str) -> list[str]:
        frames = []
        for line in _read_list(self.root / listing):
            number = int("".join(ch for ch in line if ch.isdigit()))
            folder = self.root / f"seq-{number:02d}"
            if not folder.is_dir():
                raise DatasetError(f"{self.root / listing}: {folder} is missing")
            frames += [self._frame(p.name, folder) for p in sorted(folder.glob("*.color.*"))]
        return frames

    def _stem(self, name: str) -> Path:
        return self.root / name.removesuffix(".color.png").removesuffix(".color.jpg")

    def _pose(self, name: str) -> Pose:
        if name not in self._poses:
            self._poses[name] = read_pose(Path(f"{self._stem(name)}.pose.txt"))
        return self._poses[name]

    def database_names(self) -> list[str]:
        return list(self._db)

    def database_camera(self, name: str) -> Camera:
        return RGB_CAMERA

    def database_pose(self, name: str) -> Pose:
        return self._pose(name)

    def database_image(self, name: str) -> np.ndarray:
        return read_image(self.root / name, RGB_CAMERA)

    def registered_depth(self, name: str) -> np.ndarray:
        path = Path(f"{self._stem(name)}.depth.png")
        if not path.is_file():
            raise DatasetError(f"{path}: depth map is missing")
        raw = decode_image_file(path, cv2.IMREAD_UNCHANGED)
        if raw.dtype != np.uint16 or raw.shape != (480, 640):
            raise DatasetError(f"{path}: expected a 640x480 16-bit depth PNG")
        return register_depth(raw)

    def database_xyz(self, name: str) -> np.ndarray:
        return depth_to_world(self.registered_depth(name), RGB_CAMERA, self._pose(name))

    def database_points(self, name: str) -> DepthPoints:
        return DepthPoints(self.registered_depth(name), RGB_CAMERA, self._pose(name))

    def database_files(self, name: str) -> list[Path]:
        return [self.root / name, Path(f"{self._stem(name)}.depth.png")]

    def query_files(self, name: str) -> list[Path]:
        return [self.root / name]

    def query_names(self) -> list[str]:
        return list(self._queries)

    def query_camera(self, name: str) -> Camera:
        return RGB_CAMERA

    def query_image(self, name: str) -> np.ndarray:
        return read_image(self.root / name, RGB_CAMERA)

    def query_pose(self, name: str) -> Pose:
        return self._pose(name)

    def query_depth(self, name: str) -> np.ndarray:
        return self.registered_depth(name)

    @cached_property
    def dense_model(self) -> Path:
        """A mesh fused from the database frames (TSDF), built once and cached as PLY."""
        from verification.tsdf import fuse

        key = hashlib.sha256("\n".join([str(self.root.resolve()), str(self.tsdf_voxel),
                                        *self._db]).encode()).hexdigest()[:16]
        path = self.cache_dir / "tsdf" / f"{self.root.name}-{key}.ply"
        if not path.is_file():
            logger.info("fusing %d frames into %s", len(self._db), path)
            fuse(lambda: ((self.database_image(n), self.registered_depth(n), self._pose(n))
                          for n in self._db), RGB_CAMERA, path, voxel=self.tsdf_voxel)
        return path
