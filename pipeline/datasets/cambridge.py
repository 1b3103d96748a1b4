"""Cambridge Landmarks (Kendall et al. 2015) in its own layout, behind the `Dataset` interface.

```
ROOT/dataset_train.txt   three header lines, then `seqN/frameXXXXX.png X Y Z W P Q R`
ROOT/dataset_test.txt    the same for the queries
ROOT/reconstruction.nvm  NVM_V3: `name focal qw qx qy qz cx cy cz k 0` per camera
ROOT/seqN/frameXXXXX.png
```

A line of the split files holds the camera centre X Y Z and the world-to-camera rotation as a
quaternion W P Q R, so cam_from_world = (R, −R·C). The NVM names `.jpg` files where the
dataset ships `.png`; it gives each image's focal length and radial distortion. Cameras are
SIMPLE_RADIAL with the principal point at the image centre and k = −k_NVM, as COLMAP's NVM
import does; the size is read from the image file (the NVM stores none, so its focal is taken
to be at the files' resolution). There is no per-pixel depth: the localizer builds its own
SfM map by triangulating its features at the training poses (`has_depth = False`).
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path, PurePosixPath

import numpy as np

from core.camera import Camera
from core.pose import Pose
from core.textfile import numbered_lines, parse_floats

from .base import Dataset, DatasetError, image_size, read_image
from .nvm import NvmCamera, nvm_camera, pose_from_center_quaternion, read_nvm

TRAIN, TEST, NVM = "dataset_train.txt", "dataset_test.txt", "reconstruction.nvm"
HEADER_LINES = 3


def is_cambridge(root: Path) -> bool:
    return (root / TRAIN).is_file() and (root / TEST).is_file()


def read_split(path: Path) -> dict[str, Pose]:
    """A `dataset_train.txt` / `dataset_test.txt`: image name → cam_from_world."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a Cambridge scene has dataset_train.txt and "
                           "dataset_test.txt (three header lines, then "
                           "`seqN/frameXXXXX.png X Y Z W P Q R`)")
    poses: dict[str, Pose] = {}
    for line in numbered_lines(path, "the split", DatasetError, skip=HEADER_LINES,
                               comments=False, errors="replace"):
        tokens = line.tokens
        if len(tokens) != 8:
            raise line.fault(f"expected `name X Y Z W P Q R`, got {len(tokens)} fields",
                             DatasetError)
        values = parse_floats(tokens[1:], line.where, "the centre and quaternion", DatasetError)
        name = PurePosixPath(tokens[0]).as_posix()
        if name in poses:
            raise line.fault(f"{name} is listed twice", DatasetError)
        poses[name] = pose_from_center_quaternion(values[:3], values[3:], line.where)
    return poses


def _nvm_name(name: str) -> str:
    """The image file an NVM entry means: the dataset ships .png where the NVM says .jpg."""
    path = PurePosixPath(name.replace("\\", "/"))
    return path.with_suffix(".png").as_posix() if path.suffix.lower() == ".jpg" else path.as_posix()


def read_nvm_cameras(path: Path) -> dict[str, NvmCamera]:
    """The NVM's cameras by the image files they mean (.png where it says .jpg)."""
    return {_nvm_name(name): camera for name, camera in read_nvm(path).items()}


class Cambridge(Dataset):
    """One Cambridge Landmarks scene: training images as database, test images as queries."""

    has_depth = False

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.name = f"cambridge-{self.root.name}"
        self._db_poses = read_split(self.root / TRAIN)
        self._query_poses = read_split(self.root / TEST)
        if not self._db_poses:
            raise DatasetError(f"{self.root / TRAIN}: the database is empty")
        self._db = sorted(self._db_poses)
        self._queries = sorted(self._query_poses)

    @cached_property
    def _nvm(self) -> dict[str, NvmCamera]:
        return read_nvm_cameras(self.root / NVM)

    def _camera(self, name: str) -> Camera:
        if name not in self._nvm:
            raise DatasetError(f"{self.root / NVM}: has no camera for {name}")
        return nvm_camera(self._nvm[name], *image_size(self.root / name),
                          f"{self.root / NVM}: camera of {name}")

    def database_names(self) -> list[str]:
        return list(self._db)

    def database_camera(self, name: str) -> Camera:
        return self._camera(name)

    def database_pose(self, name: str) -> Pose:
        return self._db_poses[name]

    def database_image(self, name: str) -> np.ndarray:
        return read_image(self.root / name, self._camera(name))

    def database_files(self, name: str) -> list[Path]:
        return [self.root / name]

    def query_files(self, name: str) -> list[Path]:
        return [self.root / name]

    def query_names(self) -> list[str]:
        return list(self._queries)

    def query_camera(self, name: str) -> Camera:
        return self._camera(name)

    def query_image(self, name: str) -> np.ndarray:
        return read_image(self.root / name, self._camera(name))

    def query_pose(self, name: str) -> Pose | None:
        return self._query_poses.get(name)
