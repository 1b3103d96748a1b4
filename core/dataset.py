"""What the stages need from a dataset, as a typed protocol: the localizer, the input binding
and the PV stage are typed with it, and `pipeline.datasets.Dataset` implements it. The
capabilities are declared, never probed:

- `has_depth`: database images have per-pixel 3D (`database_xyz`); if not, the localizer
  triangulates its own features at the database poses (the SfM-map variant).
- `poses_from_files`: the database poses are computed from the files `database_files` lists
  (InLoc: PnP on each XYZcut), so a run is bound to those files rather than to the poses.
- `has_scans`: pose verification renders each candidate's laser scan (`scan_for`) instead of
  one `dense_model`.
- `dense_model`: the mesh (or scans folder) pose verification needs; None without one.
- `query_pose`: ground truth, None where the dataset has none; `submission_name`: how a
  benchmark without public ground truth names a query, None where there is no such benchmark.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from .camera import Camera
from .pose import Pose


class MapDataset(Protocol):
    has_depth: bool
    poses_from_files: bool
    has_scans: bool

    def database_names(self) -> list[str]: ...

    def database_camera(self, name: str) -> Camera: ...

    def database_pose(self, name: str) -> Pose: ...

    def database_image(self, name: str) -> np.ndarray: ...

    def database_xyz(self, name: str) -> np.ndarray: ...

    def database_points(self, name: str): ...  # database_xyz, indexable at a few pixels

    def database_files(self, name: str) -> list[Path]: ...

    def query_names(self) -> list[str]: ...

    def query_camera(self, name: str) -> Camera: ...

    def query_image(self, name: str) -> np.ndarray: ...

    def query_files(self, name: str) -> list[Path]: ...

    def query_pose(self, name: str) -> Pose | None: ...

    def submission_name(self, name: str) -> str | None: ...

    def scan_for(self, name: str) -> tuple[Path, np.ndarray]: ...

    @property
    def dense_model(self) -> Path | None: ...
