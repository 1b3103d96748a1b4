"""InLoc (Taira et al. 2018) in its own layout, behind the `Dataset` interface.

```
ROOT/database/cutouts/<FLOOR>/<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg   1600×1200, 60°
ROOT/database/cutouts/.../<name>.jpg.mat        XYZcut: H×W×3 points in the scan's frame, NaN holes
ROOT/database/alignments/<FLOOR>/transformations/<bldg>_trans_<scan>.txt   P_after on lines 8–11
ROOT/database/scans/<FLOOR>/<bldg>_scan_<scan>.ptx.mat   the laser scans (dense model for PV)
ROOT/query/iphone7/*.JPG                        focal 4032·28/36 px at full size, centred
ROOT/DUC_refposes_all.mat (or ROOT/Refposes/)   optional ground truth, for those who have it
```

XYZcut is moved into the floor's frame with the scan's P_after (as InLoc and hloc do). A
cutout's pose is not stored; it is recovered exactly by PnP from its own XYZcut at the 60°
field of view the cutouts were made with. Query ground truth is not public: the output is a
submission file (`name qw qx qy qz tx ty tz` with the query's file name). A user who has the
reference poses (`DUC_refposes_all.mat`: struct arrays `DUC1_RefList`, `DUC2_RefList` with
fields `queryname` and `P` = [R | t], cam_from_world in the floor's frame) gets them read as
ground truth, compared with the estimates as the benchmark does. Pose verification
renders each candidate from the scan its cutout was cut from, as InLoc does (`scan_for`).
"""

from __future__ import annotations

import math
from functools import cached_property
from pathlib import Path

import numpy as np

from core.camera import Camera
from core.pose import Pose, PoseError
from core.textfile import all_lines
from localizer.pnp import estimate_pose

from .base import Dataset, DatasetError, image_size, read_image

CUTOUT_HFOV_DEG = 60.0
IPHONE7_FOCAL_35MM = 28.0


def is_inloc(root: Path) -> bool:
    return (root / "database" / "cutouts").is_dir() and (root / "query" / "iphone7").is_dir()


def read_alignment(path: Path) -> np.ndarray:
    """The 4×4 `P_after` of an alignment file: lines 8–11, counting from 1."""
    if not path.is_file():
        raise DatasetError(f"{path}: alignment is missing (expected database/alignments/"
                           "<FLOOR>/transformations/<bldg>_trans_<scan>.txt)")
    lines = all_lines(path, "the alignment", DatasetError)
    rows = []
    for number in range(8, 12):
        if number > len(lines):
            raise DatasetError(f"{path}:{number}: missing; P_after is on lines 8-11")
        line = lines[number - 1]
        try:
            row = [float(v) for v in line.tokens]
        except ValueError:
            row = []
        if len(row) != 4 or not np.all(np.isfinite(row)):
            raise line.fault("expected 4 finite numbers of P_after", DatasetError)
        rows.append(row)
    matrix = np.array(rows)
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise DatasetError(f"{path}:11: the last row of P_after must be 0 0 0 1")
    return matrix


REFPOSES = ("DUC_refposes_all.mat", "Refposes/DUC_refposes_all.mat")


def read_refposes(path: Path) -> dict[str, Pose]:
    """Query name → cam_from_world from InLoc's `DUC_refposes_all.mat`."""
    from scipy.io import loadmat

    try:
        mat = loadmat(path, squeeze_me=True, struct_as_record=False)
    except Exception as err:  # scipy raises many types on a corrupt file
        raise DatasetError(f"{path}: cannot read the reference poses: {err}") from None
    lists = [k for k in mat if k.endswith("_RefList")]
    if not lists:
        raise DatasetError(f"{path}: no *_RefList variable (expected DUC1_RefList, "
                           "DUC2_RefList)")
    poses = {}
    for key in sorted(lists):
        for index, entry in enumerate(np.atleast_1d(mat[key]), start=1):
            where = f"{path}: {key}({index})"
            try:
                name = str(entry.queryname)
                matrix = np.asarray(entry.P, dtype=np.float64)
            except (AttributeError, TypeError, ValueError):
                raise DatasetError(f"{where}: expected the fields queryname and P") from None
            if matrix.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(matrix)):
                raise DatasetError(f"{where}: P must be a finite 3x4 or 4x4 matrix, got "
                                   f"shape {matrix.shape}")
            try:
                poses[name] = Pose.from_matrix(matrix[:3])
            except PoseError as err:
                raise DatasetError(f"{where}: {err}") from None
    return poses


def query_camera_for(width: int, height: int) -> Camera:
    focal = max(width, height) * IPHONE7_FOCAL_35MM / 36.0  # 4032 · 28/36 at full size
    return Camera("SIMPLE_PINHOLE", width, height, (focal, width / 2, height / 2))


class InLoc(Dataset):
    poses_from_files = True  # PnP on each XYZcut: a run is bound to the files
    has_scans = True
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.name = "inloc"
        cutouts = self.root / "database" / "cutouts"
        queries = self.root / "query" / "iphone7"
        if not cutouts.is_dir() or not queries.is_dir():
            raise DatasetError(f"{self.root}: not InLoc: expected database/cutouts/ and "
                               "query/iphone7/")
        self._db = sorted(p.relative_to(cutouts).as_posix() for p in cutouts.rglob("*.jpg"))
        self._queries = sorted(p.name for p in queries.iterdir()
                               if p.suffix.lower() in (".jpg", ".jpeg"))
        if not self._db:
            raise DatasetError(f"{cutouts}: the database is empty (no *.jpg cutouts)")
        self._cutouts, self._query_dir = cutouts, queries
        self._cache: dict[tuple[str, str], object] = {}  # plain dict: picklable for workers

    def _cached(self, kind: str, name: str, compute):
        key = (kind, name)
        if key not in self._cache:
            self._cache[key] = compute(name)
        return self._cache[key]

    def _scan_id(self, name: str) -> tuple[str, str, str]:
        """(floor, scan, building) of a cutout `<FLOOR>/<scan>/<bldg>_cutout_...jpg`."""
        parts = name.split("/")
        if len(parts) < 3:
            raise DatasetError(f"{self._cutouts / name}: expected database/cutouts/<FLOOR>/"
                               "<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg")
        floor, scan, image = parts[-3:]
        return floor, scan, image.split("_")[0]

    def _alignment(self, name: str) -> np.ndarray:
        def compute(name):
            floor, scan, building = self._scan_id(name)
            return read_alignment(self.root / "database" / "alignments" / floor /
                                  "transformations" / f"{building}_trans_{scan}.txt")
        return self._cached("alignment", name, compute)

    @property
    def dense_model(self) -> Path | None:
        """The scans folder, when the dataset has one (PV renders each cutout's scan)."""
        scans = self.root / "database" / "scans"
        return scans if scans.is_dir() else None

    def scan_for(self, name: str) -> tuple[Path, np.ndarray]:
        """The scan a cutout was cut from and its alignment into the floor's frame."""
        floor, scan, building = self._scan_id(name)
        path = self.root / "database" / "scans" / floor / f"{building}_scan_{scan}.ptx.mat"
        return path, self._alignment(name)

    def _camera(self, name: str) -> Camera:
        def compute(name):
            width, height = image_size(self._cutouts / name)
            focal = width / 2 / math.tan(math.radians(CUTOUT_HFOV_DEG) / 2)
            return Camera.pinhole(width, height, focal)
        return self._cached("camera", name, compute)

    def _pose(self, name: str) -> Pose:
        return self._cached("pose", name, self._pose_from_xyz)

    def _pose_from_xyz(self, name: str) -> Pose:
        """cam_from_world by PnP from the cutout's own 3D points (noise-free: exact)."""
        camera = self._camera(name)
        xyz = self.database_xyz(name)
        rows, cols = np.nonzero(np.isfinite(xyz).all(axis=2))
        if len(rows) < 6:
            raise DatasetError(f"{self._cutouts / name}.mat: too few 3D points for a pose")
        pick = np.linspace(0, len(rows) - 1, min(len(rows), 2000)).astype(int)
        pixels = np.column_stack([cols[pick] + 0.5, rows[pick] + 0.5])
        result = estimate_pose(pixels, xyz[rows[pick], cols[pick]], camera, max_error=2.0)
        if result.pose is None:
            raise DatasetError(f"{self._cutouts / name}: no pose fits its XYZcut")
        return result.pose

    def database_names(self) -> list[str]:
        return list(self._db)

    def database_camera(self, name: str) -> Camera:
        return self._camera(name)

    def database_pose(self, name: str) -> Pose:
        return self._pose(name)

    def database_image(self, name: str) -> np.ndarray:
        return read_image(self._cutouts / name, self._camera(name))

    def database_xyz(self, name: str) -> np.ndarray:
        from scipy.io import loadmat

        path = self._cutouts / f"{name}.mat"
        if not path.is_file():
            raise DatasetError(f"{path}: the cutout's XYZcut file is missing")
        try:
            xyz = np.asarray(loadmat(path)["XYZcut"], dtype=np.float64)
        except (OSError, ValueError, KeyError) as err:
            raise DatasetError(f"{path}: cannot read XYZcut: {err}") from None
        camera = self._camera(name)
        if xyz.shape != (camera.height, camera.width, 3):
            raise DatasetError(f"{path}: XYZcut is {xyz.shape}, the cutout is "
                               f"{camera.width}x{camera.height}")
        p_after = self._alignment(name)
        flat = xyz.reshape(-1, 3)
        holes = ~np.isfinite(flat).all(axis=1)  # NaN or inf anywhere: a hole
        world = np.where(holes[:, None], 0.0, flat) @ p_after[:3, :3].T + p_after[:3, 3]
        world[holes] = np.nan
        return world.reshape(xyz.shape)

    def database_files(self, name: str) -> list[Path]:
        floor, scan, building = self._scan_id(name)
        return [self._cutouts / name, self._cutouts / f"{name}.mat",
                self.root / "database" / "alignments" / floor / "transformations" /
                f"{building}_trans_{scan}.txt"]

    def query_files(self, name: str) -> list[Path]:
        return [self._query_dir / name]

    def query_names(self) -> list[str]:
        return list(self._queries)

    def query_camera(self, name: str) -> Camera:
        return query_camera_for(*image_size(self._query_dir / name))

    def query_image(self, name: str) -> np.ndarray:
        return read_image(self._query_dir / name, self.query_camera(name))

    @cached_property
    def _refposes(self) -> dict[str, Pose]:
        path = next((self.root / p for p in REFPOSES if (self.root / p).is_file()), None)
        return read_refposes(path) if path is not None else {}

    def query_pose(self, name: str) -> Pose | None:
        return self._refposes.get(name)

    def submission_name(self, name: str) -> str:
        return name  # the query's file name, as the benchmark lists it
