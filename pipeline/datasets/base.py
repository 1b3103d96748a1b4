"""The `Dataset` interface: what the localizer and the pipeline need from any dataset."""

from __future__ import annotations

from abc import ABC, abstractmethod
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from localizer.camera import Camera
from localizer.pose import Pose


class DatasetError(ValueError):
    """Bad or missing dataset files; the message names the file and what is wrong."""


def read_image(path: Path, camera: Camera | None = None) -> np.ndarray:
    """An RGB uint8 image; checks it is readable and, given a camera, that the sizes agree."""
    if not path.is_file():
        raise DatasetError(f"{path}: image file is missing")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: cannot decode the image (corrupt or not an image)")
    if camera is not None and (img.shape[1], img.shape[0]) != (camera.width, camera.height):
        raise DatasetError(
            f"{path}: image is {img.shape[1]}x{img.shape[0]} but its camera is "
            f"{camera.width}x{camera.height}"
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file's header, without decoding the pixels."""
    from PIL import Image

    if not path.is_file():
        raise DatasetError(f"{path}: image file is missing")
    try:
        with Image.open(path) as img:
            return img.size
    except OSError as err:
        raise DatasetError(f"{path}: cannot read the image: {err}") from None


def depth_to_world(depth: np.ndarray, camera: Camera, pose: Pose) -> np.ndarray:
    """Back-project a z-depth map (metres, 0/NaN invalid) to an H×W×3 map of world points."""
    h, w = depth.shape
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = camera.unproject(np.stack([cols.ravel(), rows.ravel()], axis=1))
    z = depth.astype(np.float64).ravel()
    cam = np.concatenate([rays * z[:, None], z[:, None]], axis=1)
    world = (cam - pose.t) @ pose.R
    world[~(np.isfinite(z) & (z > 0))] = np.nan
    return world.reshape(h, w, 3)


class Dataset(ABC):
    """Database images with camera, pose and 3D per pixel; queries with camera and optional
    ground truth; an optional dense model for pose verification."""

    name: str = "dataset"
    root: Path
    has_depth: bool = True  # per-pixel 3D for database images; False: an SfM map is built

    @abstractmethod
    def database_names(self) -> list[str]: ...

    @abstractmethod
    def database_camera(self, name: str) -> Camera: ...

    @abstractmethod
    def database_pose(self, name: str) -> Pose: ...

    @abstractmethod
    def database_image(self, name: str) -> np.ndarray: ...

    @abstractmethod
    def database_xyz(self, name: str) -> np.ndarray:
        """H×W×3 world coordinates of every pixel (like InLoc's XYZcut), NaN where unknown."""

    @abstractmethod
    def query_names(self) -> list[str]: ...

    @abstractmethod
    def query_camera(self, name: str) -> Camera: ...

    @abstractmethod
    def query_image(self, name: str) -> np.ndarray: ...

    def query_pose(self, name: str) -> Pose | None:
        """Ground truth, or None where the dataset has none."""
        return None

    @property
    def dense_model(self) -> Path | None:
        return None

    def submission_name(self, name: str) -> str | None:
        """How a benchmark without public ground truth names this query in its submission
        file; None for datasets that have no such benchmark."""
        return None

    @cached_property
    def unmapped_queries(self) -> frozenset[str]:
        """Queries known to be taken where the map has no images (may be empty)."""
        return frozenset()


class MapWithQueries(Dataset):
    """Another dataset's map (database and dense model) with queries supplied by a subclass."""

    def __init__(self, map_dataset: Dataset) -> None:
        self.map = map_dataset
        self.root = map_dataset.root
        self.has_depth = map_dataset.has_depth

    def database_names(self) -> list[str]:
        return self.map.database_names()

    def database_camera(self, name: str) -> Camera:
        return self.map.database_camera(name)

    def database_pose(self, name: str) -> Pose:
        return self.map.database_pose(name)

    def database_image(self, name: str) -> np.ndarray:
        return self.map.database_image(name)

    def database_xyz(self, name: str) -> np.ndarray:
        return self.map.database_xyz(name)

    @property
    def dense_model(self) -> Path | None:
        return self.map.dense_model
