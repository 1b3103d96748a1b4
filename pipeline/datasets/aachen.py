"""Aachen Day-Night (Sattler et al. 2018) in its own layout, behind the `Dataset` interface.

```
ROOT/images/images_upright/db/*.jpg, query/...       the images
ROOT/queries/*_queries_with_intrinsics.txt          `name MODEL w h params` (day, night)
ROOT/3D-models/*.nvm                                 the database model (aachen_cvpr2018_db.nvm)
ROOT/3D-models/database_intrinsics.txt               optional `name MODEL w h params`
or ROOT/3D-models/<model>/                           a COLMAP model (Aachen v1.1)
```

Database poses come from the NVM (or the COLMAP model); cameras from database_intrinsics.txt
when present, else from the NVM's focal and distortion at the image's size. Query ground truth
is withheld by the benchmark: trustloc writes its submission file (`basename.jpg qw qx qy qz
tx ty tz`, see `submission_name`). As for Cambridge, the database 3D is triangulated.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

import numpy as np

from core.camera import Camera
from core.pose import Pose

from .base import Dataset, DatasetError, image_size, read_image
from .colmap import is_model_dir, read_model
from .layout import read_cameras
from .nvm import NvmCamera, nvm_camera, read_nvm

IMAGES = Path("images/images_upright")
MODELS = Path("3D-models")
DB_INTRINSICS = "database_intrinsics.txt"


def is_aachen(root: Path) -> bool:
    return (root / IMAGES).is_dir() and (root / MODELS).is_dir() and any(
        (root / "queries").glob("*_queries_with_intrinsics.txt"))


class Aachen(Dataset):
    has_depth = False

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.name = "aachen"
        lists = sorted((self.root / "queries").glob("*_queries_with_intrinsics.txt"))
        if not lists:
            raise DatasetError(f"{self.root / 'queries'}: no *_queries_with_intrinsics.txt")
        self._queries: dict[str, Camera] = {}
        for path in lists:
            self._queries.update(read_cameras(path))
        self._nvm: dict[str, NvmCamera] = {}
        self._cameras, self._poses = self._read_database()
        self._db = sorted(self._poses)
        if not self._db:
            raise DatasetError(f"{self.root / MODELS}: the database model has no images")

    def _read_database(self) -> tuple[dict[str, Camera], dict[str, Pose]]:
        models = self.root / MODELS
        nvms = sorted(models.glob("*.nvm"))
        if nvms:
            self._nvm = read_nvm(nvms[0])
            intrinsics = models / DB_INTRINSICS
            cameras = read_cameras(intrinsics) if intrinsics.is_file() else {}
            return cameras, {name: c.pose for name, c in self._nvm.items()}
        folder = next((d for d in sorted(models.iterdir()) if d.is_dir() and is_model_dir(d)),
                      None)
        if folder is None:
            raise DatasetError(f"{models}: expected an NVM file or a COLMAP model folder")
        model = read_model(folder)
        return ({n: c for n, (c, _) in model.items()}, {n: p for n, (_, p) in model.items()})

    def database_names(self) -> list[str]:
        return list(self._db)

    def database_camera(self, name: str) -> Camera:
        if name in self._cameras:
            return self._cameras[name]
        return nvm_camera(self._nvm[name], *image_size(self.root / IMAGES / name),
                          f"{self.root / MODELS}: camera of {name}")

    def database_pose(self, name: str) -> Pose:
        return self._poses[name]

    def database_image(self, name: str) -> np.ndarray:
        return read_image(self.root / IMAGES / name, self.database_camera(name))

    def database_files(self, name: str) -> list[Path]:
        return [self.root / IMAGES / name]

    def query_files(self, name: str) -> list[Path]:
        return [self.root / IMAGES / name]

    def query_names(self) -> list[str]:
        return sorted(self._queries)

    def query_camera(self, name: str) -> Camera:
        return self._queries[name]

    def query_image(self, name: str) -> np.ndarray:
        return read_image(self.root / IMAGES / name, self._queries[name])

    def submission_name(self, name: str) -> str:
        """The benchmark names a query by its file name alone."""
        return PurePosixPath(name).name
