"""trustloc's on-disk dataset layout, which the synthetic building writes and real-dataset
loaders map into.

```
ROOT/
  dataset.json                       format, version, seed, size, unmapped queries, ...
  database/images/<name>             RGB images (any format OpenCV reads)
  database/depth/<name>.png          16-bit z-depth, millimetres (DEPTH_SCALE), 0 = no surface
  database/cameras.txt               `name MODEL w h params` per database image
  database/poses.txt                 `name qw qx qy qz tx ty tz` (cam_from_world)
  queries/images/<name>
  queries/queries_with_intrinsics.txt  `name MODEL w h params`
  queries/poses_gt.txt               optional ground truth, same format as database/poses.txt
  queries/depth/<name>.png           optional: the queries' depth, as database/depth (RGB-D
                                     frames, what `trustloc track`'s odometry needs)
  queries/sequence.txt               optional: the frames of a recording in time order
  model/mesh.glb                     optional dense model (textured mesh) for pose verification
```
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import cached_property
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from core.atomic import atomic_write_text
from core.camera import Camera, CameraError
from core.jsonfile import field, read_json_object
from core.pose import ResultsFileError, read_poses
from core.textfile import UniqueNames, numbered_lines

from .base import Dataset, DatasetError, DepthPoints, decode_image_file, depth_to_world, read_image

FORMAT = "trustloc"
LAYOUT_VERSION = 1
INFO = Path("dataset.json")
DB_IMAGES = Path("database/images")
DB_DEPTH = Path("database/depth")
DB_CAMERAS = Path("database/cameras.txt")
DB_POSES = Path("database/poses.txt")
QUERY_IMAGES = Path("queries/images")
QUERY_CAMERAS = Path("queries/queries_with_intrinsics.txt")
QUERY_POSES = Path("queries/poses_gt.txt")
QUERY_DEPTH = Path("queries/depth")
QUERY_SEQUENCE = Path("queries/sequence.txt")
DENSE_MODEL = Path("model/mesh.glb")
BUILDING = Path("model/building.json")
DEPTH_SCALE = 0.001  # metres per depth unit


def depth_name(image_name: str) -> str:
    return str(PurePosixPath(image_name).with_suffix(".png"))


def read_cameras(path: Path) -> dict[str, Camera]:
    """Parse `name MODEL w h params` lines; errors name the file and line."""
    cameras, names = {}, UniqueNames(DatasetError)
    for line in numbered_lines(path, "the camera list ('name MODEL w h params')", DatasetError):
        name, *params = line.tokens
        names.add(name, line)
        try:
            cameras[name] = Camera.from_tokens(params)
        except CameraError as err:
            raise line.fault(str(err), DatasetError) from None
    return cameras


def write_cameras(path: Path, cameras: Mapping[str, Camera]) -> None:
    atomic_write_text(path, "".join(cameras[n].to_line(n) + "\n" for n in sorted(cameras)))


def _read_poses(path: Path):
    if not path.is_file():
        raise DatasetError(f"{path}: pose file is missing")
    try:
        return read_poses(path)
    except ResultsFileError as err:
        raise DatasetError(str(err)) from None


def _read_info(path: Path) -> dict:
    """dataset.json, every field the loader reads checked for its type."""
    info = read_json_object(path, "a trustloc dataset's description", DatasetError)
    fmt = field(info, "format", str, path, DatasetError, None)
    version = field(info, "layout_version", int, path, DatasetError, None)
    if fmt != FORMAT or version != LAYOUT_VERSION:
        raise DatasetError(f"{path}: format {fmt!r} version {version!r}; expected "
                           f"{FORMAT!r} {LAYOUT_VERSION}")
    field(info, "name", str, path, DatasetError, None)
    field(info, "dense_model", str, path, DatasetError, None)
    field(info, "depth_scale", (int, float), path, DatasetError, None)
    unmapped = field(info, "unmapped_queries", list, path, DatasetError, [])
    if not all(isinstance(q, str) for q in unmapped):
        raise DatasetError(f"{path}: unmapped_queries must be a list of query names")
    return info


class LayoutDataset(Dataset):
    """A dataset in trustloc's layout."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / INFO
        if not info_path.is_file():
            raise DatasetError(f"{info_path}: missing; {self.root} is not a trustloc dataset")
        self.info = _read_info(info_path)
        self.name = self.info.get("name", self.root.name)
        self._db_cameras = read_cameras(self.root / DB_CAMERAS)
        self._db_poses = _read_poses(self.root / DB_POSES)
        missing = sorted(set(self._db_cameras) - set(self._db_poses))
        if missing:
            raise DatasetError(f"{self.root / DB_POSES}: no pose for {missing[0]} "
                               f"(and {len(missing) - 1} more)")
        if not self._db_cameras:
            raise DatasetError(f"{self.root / DB_CAMERAS}: the database is empty")
        self._query_cameras = read_cameras(self.root / QUERY_CAMERAS)
        gt = self.root / QUERY_POSES
        self._query_poses = _read_poses(gt) if gt.exists() else {}
        self.depth_scale = float(self.info.get("depth_scale", DEPTH_SCALE))
        if not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise DatasetError(f"{info_path}: depth_scale must be a positive number of metres "
                               f"per depth unit, got {self.depth_scale!r}")

    def database_names(self) -> list[str]:
        return sorted(self._db_cameras)

    def database_camera(self, name: str) -> Camera:
        return self._db_cameras[name]

    def database_pose(self, name: str):
        return self._db_poses[name]

    def database_image(self, name: str) -> np.ndarray:
        return read_image(self.root / DB_IMAGES / name, self._db_cameras[name])

    def database_depth(self, name: str) -> np.ndarray:
        return self._read_depth(self.root / DB_DEPTH / depth_name(name),
                                self._db_cameras[name], f"database image {name}")

    @property
    def has_query_depth(self) -> bool:
        return (self.root / QUERY_DEPTH).is_dir()

    def query_depth(self, name: str) -> np.ndarray:
        return self._read_depth(self.root / QUERY_DEPTH / depth_name(name),
                                self._query_cameras[name], f"query {name}")

    def _read_depth(self, path: Path, camera: Camera, what: str) -> np.ndarray:
        if not path.is_file():
            raise DatasetError(f"{path}: depth map of {what} is missing")
        raw = decode_image_file(path, cv2.IMREAD_UNCHANGED)
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise DatasetError(f"{path}: expected a single-channel 16-bit depth PNG "
                               f"(millimetres), got {raw.ndim} channel(s) of {raw.dtype}")
        if raw.shape != (camera.height, camera.width):
            raise DatasetError(f"{path}: depth is {raw.shape[1]}x{raw.shape[0]} but the camera "
                               f"is {camera.width}x{camera.height}")
        depth = raw.astype(np.float32) * self.depth_scale
        depth[raw == 0] = np.nan
        return depth

    def database_xyz(self, name: str) -> np.ndarray:
        return depth_to_world(self.database_depth(name), self._db_cameras[name],
                              self._db_poses[name])

    def database_points(self, name: str) -> DepthPoints:
        return DepthPoints(self.database_depth(name), self._db_cameras[name],
                           self._db_poses[name])

    def database_files(self, name: str) -> list[Path]:
        return [self.root / DB_IMAGES / name, self.root / DB_DEPTH / depth_name(name)]

    def query_files(self, name: str) -> list[Path]:
        depth = self.root / QUERY_DEPTH / depth_name(name)
        return [self.root / QUERY_IMAGES / name, *([depth] if depth.is_file() else [])]

    def query_names(self) -> list[str]:
        return sorted(self._query_cameras)

    def query_camera(self, name: str) -> Camera:
        return self._query_cameras[name]

    def query_image(self, name: str) -> np.ndarray:
        return read_image(self.root / QUERY_IMAGES / name, self._query_cameras[name])

    def query_pose(self, name: str):
        return self._query_poses.get(name)

    @property
    def dense_model(self) -> Path | None:
        path = self.root / self.info.get("dense_model", str(DENSE_MODEL))
        return path if path.is_file() else None

    @cached_property
    def unmapped_queries(self) -> frozenset[str]:
        return frozenset(self.info.get("unmapped_queries", []))
