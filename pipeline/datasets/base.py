"""The `Dataset` interface: what the localizer and the pipeline need from any dataset."""

from __future__ import annotations

from abc import ABC, abstractmethod
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from core.camera import Camera
from core.errors import DataError
from core.pose import Pose


class DatasetError(DataError):
    """Bad or missing dataset files; the message names the file and what is wrong."""


def _jpeg_is_complete(data: bytes) -> bool:
    """Whether a JPEG's main image reaches its end marker. The header segments are walked by
    their lengths (an EXIF thumbnail, which has an end marker of its own, is skipped); after
    the first scan header, entropy-coded data cannot hold FF D9 except as the real end (a
    trailer after it, as some phones write, is allowed)."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return False
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0xDA:  # start of scan
            return data.find(b"\xff\xd9", pos) != -1
        pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return False


def decode_image_file(path: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """The decoded pixels of an image file (OpenCV's channel order), refusing a file that is
    missing, not an image, or truncated (libjpeg decodes a truncated JPEG with only a warning
    on stderr: it is caught here by its missing end marker)."""
    if not path.is_file():
        raise DatasetError(f"{path}: image file is missing")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"{path}: cannot read the image: {err.strerror or err}") from None
    truncated = ((data[:2] == b"\xff\xd8" and not _jpeg_is_complete(data))
                 or (data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-64:]))
    if truncated:
        raise DatasetError(f"{path}: the image file is truncated ({len(data)} bytes)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None:
        raise DatasetError(f"{path}: cannot decode the image (corrupt or not an image)")
    return img


def read_image(path: Path, camera: Camera | None = None) -> np.ndarray:
    """An RGB uint8 image; checks it is whole and, given a camera, that the sizes agree."""
    img = decode_image_file(path)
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


class DepthPoints:
    """The world points of a z-depth map indexed like `depth_to_world`'s H×W×3 array
    (`points[rows, cols]` → …×3, `points.shape`), each computed only where it is asked for, by
    the same operations row by row: the localizer lifts ~2,000 keypoints an image, where the
    whole map costs ~45 ms of 640×480 pixels."""

    def __init__(self, depth: np.ndarray, camera: Camera, pose: Pose) -> None:
        self.depth, self.camera, self.pose = depth, camera, pose
        self.shape = (*depth.shape, 3)

    def __getitem__(self, index: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        rows, cols = (np.asarray(i) for i in index)
        r, c = rows.ravel(), cols.ravel()
        return _back_project(self.depth[r, c], np.stack([c + 0.5, r + 0.5], axis=1),
                             self.camera, self.pose).reshape(*rows.shape, 3)


def _back_project(z: np.ndarray, pixels: np.ndarray, camera: Camera, pose: Pose) -> np.ndarray:
    """N×3 world points of N pixels at z-depths `z` (0/NaN: no point, NaN)."""
    rays = camera.unproject(pixels)
    z = z.astype(np.float64)
    cam = np.concatenate([rays * z[:, None], z[:, None]], axis=1) - pose.t
    # one row goes through BLAS as a vector product, whose last bits differ from the matrix
    # product's that every other number of rows gets: so it is never one row
    world = (cam @ pose.R) if len(cam) != 1 else (np.repeat(cam, 2, axis=0) @ pose.R)[:1]
    world[~(np.isfinite(z) & (z > 0))] = np.nan
    return world


def depth_to_world(depth: np.ndarray, camera: Camera, pose: Pose) -> np.ndarray:
    """Back-project a z-depth map (metres, 0/NaN invalid) to an H×W×3 map of world points."""
    h, w = depth.shape
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pixels = np.stack([cols.ravel(), rows.ravel()], axis=1)
    return _back_project(depth.ravel(), pixels, camera, pose).reshape(h, w, 3)


class Dataset(ABC):
    """Database images with camera, pose and 3D per pixel; queries with camera and optional
    ground truth; an optional dense model for pose verification."""

    name: str = "dataset"
    root: Path
    # The capabilities of `core.dataset.MapDataset`, declared by each loader:
    has_depth: bool = True  # per-pixel 3D for database images; False: an SfM map is built
    poses_from_files: bool = False  # True: database poses come from the files themselves
    has_scans: bool = False  # True: PV renders each cutout's scan (`scan_for`)
    has_query_depth: bool = False  # True: query frames have depth (`query_depth`; RGB-D)

    @abstractmethod
    def database_names(self) -> list[str]: ...

    @abstractmethod
    def database_camera(self, name: str) -> Camera: ...

    @abstractmethod
    def database_pose(self, name: str) -> Pose: ...

    @abstractmethod
    def database_image(self, name: str) -> np.ndarray: ...

    def database_xyz(self, name: str) -> np.ndarray:
        """H×W×3 world coordinates of every pixel (like InLoc's XYZcut), NaN where unknown;
        only for a dataset that `has_depth` (the localizer triangulates for the others)."""
        raise DatasetError(f"{self.root}: {type(self).__name__} has no per-pixel 3D; the "
                           "localizer triangulates its own features at the database poses")

    def database_points(self, name: str) -> np.ndarray | DepthPoints:
        """`database_xyz` to be indexed at a few pixels (`points[rows, cols]`): a dataset
        whose 3D comes from depth maps computes only those (`DepthPoints`)."""
        return self.database_xyz(name)

    def scan_for(self, name: str) -> tuple[Path, np.ndarray]:
        """The laser scan a database image was cut from and its 4×4 alignment; only for a
        dataset that `has_scans`."""
        raise DatasetError(f"{self.root}: {type(self).__name__} has no scans")

    def query_depth(self, name: str) -> np.ndarray:
        """A query frame's z-depth in metres, registered to its image (NaN where unknown);
        only for a dataset that `has_query_depth` (what `trustloc track`'s odometry needs)."""
        raise DatasetError(f"{self.root}: {type(self).__name__} has no depth for its queries")

    @abstractmethod
    def database_files(self, name: str) -> list[Path]:
        """The files a database image's pixels and 3D are read from (what a run is bound to,
        with its camera and pose)."""

    @abstractmethod
    def query_names(self) -> list[str]: ...

    @abstractmethod
    def query_camera(self, name: str) -> Camera: ...

    @abstractmethod
    def query_image(self, name: str) -> np.ndarray: ...

    @abstractmethod
    def query_files(self, name: str) -> list[Path]:
        """The files a query image is read from."""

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
        self.poses_from_files = map_dataset.poses_from_files
        self.has_scans = map_dataset.has_scans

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

    def database_points(self, name: str) -> np.ndarray | DepthPoints:
        return self.map.database_points(name)

    def database_files(self, name: str) -> list[Path]:
        return self.map.database_files(name)

    def scan_for(self, name: str) -> tuple[Path, np.ndarray]:
        return self.map.scan_for(name)

    @property
    def dense_model(self) -> Path | None:
        return self.map.dense_model


class MapWithItsQueries(MapWithQueries):
    """Another dataset's map and queries as they are: what the views that leave some of
    either out override."""

    def __init__(self, dataset: Dataset) -> None:
        super().__init__(dataset)
        self.name = dataset.name

    def query_names(self) -> list[str]:
        return self.map.query_names()

    def query_camera(self, name: str) -> Camera:
        return self.map.query_camera(name)

    def query_image(self, name: str) -> np.ndarray:
        return self.map.query_image(name)

    def query_files(self, name: str) -> list[Path]:
        return self.map.query_files(name)

    def query_pose(self, name: str) -> Pose | None:
        return self.map.query_pose(name)

    def submission_name(self, name: str) -> str | None:
        return self.map.submission_name(name)

    @property
    def unmapped_queries(self) -> frozenset[str]:
        return self.map.unmapped_queries

    @property
    def has_query_depth(self) -> bool:
        return self.map.has_query_depth

    def query_depth(self, name: str) -> np.ndarray:
        return self.map.query_depth(name)


class WithoutDatabaseImages(MapWithItsQueries):
    """A dataset with some database images left out (`--exclude-database`: a damaged image
    the user chose to do without); its queries are the dataset's own."""

    def __init__(self, dataset: Dataset, excluded: list[str]) -> None:
        super().__init__(dataset)
        known = set(dataset.database_names())
        unknown = [n for n in excluded if n not in known]
        if unknown:
            raise DatasetError(f"{dataset.root}: --exclude-database {unknown[0]}: no such "
                               "database image")
        self.excluded = frozenset(excluded)

    def database_names(self) -> list[str]:
        return [n for n in self.map.database_names() if n not in self.excluded]


class SomeQueries(MapWithItsQueries):
    """A dataset with only some of its queries, in the order given (`trustloc track
    --sequence`: the frames of a sequence, not every query of the dataset)."""

    def __init__(self, dataset: Dataset, names: list[str]) -> None:
        super().__init__(dataset)
        known = set(dataset.query_names())
        unknown = [n for n in names if n not in known]
        if unknown:
            raise DatasetError(f"{dataset.root}: {unknown[0]!r} is not one of its queries")
        self.names = list(dict.fromkeys(names))

    def query_names(self) -> list[str]:
        return list(self.names)

    @property
    def unmapped_queries(self) -> frozenset[str]:
        return self.map.unmapped_queries & frozenset(self.names)
