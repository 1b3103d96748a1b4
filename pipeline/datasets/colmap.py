"""A COLMAP model with its images as the database, and queries with intrinsics (hloc's form).

```
ROOT/images/<name>                       every image the model and the query list name
ROOT/sparse/0/, ROOT/sparse/ or ROOT/model/   cameras, images, points3D (.bin or .txt)
ROOT/queries_with_intrinsics.txt         `name MODEL w h params` per query (names in images/)
```

The database is every registered image of the model that is not a query; a query that is
registered in the model has its model pose as ground truth. The model's own 3D points are not
used: like Cambridge, the localizer triangulates its own features at the model's poses.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np
import pycolmap

from core.camera import Camera, CameraError
from core.pose import Pose, PoseError
from core.textfile import numbered_lines

from .base import Dataset, DatasetError, read_image
from .layout import read_cameras

QUERIES = "queries_with_intrinsics.txt"
MODEL_DIRS = ("sparse/0", "sparse", "model")


def is_model_dir(path: Path) -> bool:
    return any((path / f"cameras.{ext}").is_file() and (path / f"images.{ext}").is_file()
               for ext in ("bin", "txt"))


def find_model(root: Path) -> Path | None:
    return next((root / d for d in MODEL_DIRS if is_model_dir(root / d)), None)


def is_colmap(root: Path) -> bool:
    return (root / "images").is_dir() and (root / QUERIES).is_file() and (
        find_model(root) is not None)


def read_text_cameras(path: Path) -> dict[int, Camera]:
    cameras = {}
    for line in numbered_lines(path, "the COLMAP cameras", DatasetError):
        tokens = line.tokens
        try:
            cameras[int(tokens[0])] = Camera.from_tokens(tokens[1:])
        except (ValueError, CameraError) as err:
            raise line.fault(str(err), DatasetError) from None
    return cameras


def _pose_line(tokens: list[str]) -> tuple[int, Pose, int, str] | None:
    """IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, or None when the line is not one."""
    if len(tokens) != 10:
        return None
    try:
        values = [float(v) for v in tokens[1:8]]
        return int(tokens[0]), Pose.from_qt(values[:4], values[4:]), int(tokens[8]), tokens[9]
    except ValueError:
        return None


def read_text_images(path: Path, cameras: dict[int, Camera]) -> dict[str, tuple[Camera, Pose]]:
    """images.txt as COLMAP writes it (a pose line, then a POINTS2D line, possibly empty) or
    with the POINTS2D lines dropped (known-pose models found in the wild): a line of ten
    fields is a pose (a POINTS2D line has a multiple of three); trustloc needs poses only."""
    images = {}
    # blank lines kept: an empty POINTS2D line is COLMAP's way to write an image without
    # observations
    for line in numbered_lines(path, "the COLMAP images", DatasetError, blank=True):
        tokens = line.tokens
        try:
            parsed = _pose_line(tokens)
        except PoseError as err:
            raise line.fault(str(err), DatasetError) from None
        if parsed is None:
            if len(tokens) % 3 == 0:
                continue  # a POINTS2D line (X Y POINT3D_ID triples), or an empty one
            raise line.fault("expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME' or a "
                             "POINTS2D line", DatasetError)
        _, pose, camera_id, name = parsed
        if camera_id not in cameras:
            raise line.fault(f"camera {camera_id} of {name} is not in "
                             f"{path.with_name('cameras.txt')}", DatasetError)
        if name in images:
            raise line.fault(f"image {name} is listed twice", DatasetError)
        images[name] = (cameras[camera_id], pose)
    return images


def read_model(path: Path) -> dict[str, tuple[Camera, Pose]]:
    """Every registered image of a COLMAP model: name → (camera, cam_from_world). A text
    model is parsed here (pycolmap's reader needs the POINTS2D lines and points3D.txt to
    agree with them); a binary one by pycolmap."""
    if (path / "images.txt").is_file() and (path / "cameras.txt").is_file():
        return read_text_images(path / "images.txt", read_text_cameras(path / "cameras.txt"))
    try:
        reconstruction = pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap's readers raise ValueError, IndexError, RuntimeError…
        raise DatasetError(f"{path}: cannot read the COLMAP model: {err}") from None
    images = {}
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        try:
            camera = Camera.from_pycolmap(image.camera)
            pose = Pose.from_rigid3d(image.cam_from_world())
        except (CameraError, PoseError) as err:
            raise DatasetError(f"{path}: image {image.name}: {err}") from None
        images[image.name] = (camera, pose)
    return images


class ColmapModel(Dataset):
    has_depth = False

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.name = f"colmap-{self.root.name}"
        model = find_model(self.root)
        if model is None:
            raise DatasetError(f"{self.root}: no COLMAP model (cameras and images .bin or "
                               f".txt) in {', '.join(MODEL_DIRS)}")
        self.model_dir = model
        self._queries = read_cameras(self.root / QUERIES)
        self._registered = read_model(model)
        self._db = sorted(n for n in self._registered if n not in self._queries)
        if not self._db:
            raise DatasetError(f"{model}: the database is empty (no registered image that is "
                               "not a query)")

    @cached_property
    def images_dir(self) -> Path:
        return self.root / "images"

    def database_names(self) -> list[str]:
        return list(self._db)

    def database_camera(self, name: str) -> Camera:
        return self._registered[name][0]

    def database_pose(self, name: str) -> Pose:
        return self._registered[name][1]

    def database_image(self, name: str) -> np.ndarray:
        return read_image(self.images_dir / name, self.database_camera(name))

    def database_files(self, name: str) -> list[Path]:
        return [self.images_dir / name]

    def query_files(self, name: str) -> list[Path]:
        return [self.images_dir / name]

    def query_names(self) -> list[str]:
        return sorted(self._queries)

    def query_camera(self, name: str) -> Camera:
        return self._queries[name]

    def query_image(self, name: str) -> np.ndarray:
        return read_image(self.images_dir / name, self._queries[name])

    def query_pose(self, name: str) -> Pose | None:
        registered = self._registered.get(name)
        return registered[1] if registered else None
