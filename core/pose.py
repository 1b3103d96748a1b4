"""Rigid poses as `cam_from_world` (x_cam = R x_world + t), pose errors and results files."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import pycolmap

from .atomic import atomic_write_text
from .errors import DataError
from .textfile import UniqueNames, numbered_lines

ORTHONORMAL_TOLERANCE = 1e-2
"""Largest |RᵀR − I| entry accepted as a rotation; smaller deviations are projected onto SO(3)."""

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class PoseError(DataError):
    """A pose that is not a finite rigid transform."""


def project_to_so3(matrix: np.ndarray, tolerance: float = ORTHONORMAL_TOLERANCE) -> np.ndarray:
    """The rotation closest to `matrix`; rejects matrices far from orthonormal."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        raise PoseError(f"rotation must be a finite 3x3 matrix, got {matrix!r}")
    deviation = np.abs(matrix.T @ matrix - np.eye(3)).max()
    if deviation > tolerance:
        raise PoseError(
            f"rotation is not orthonormal: max |RᵀR − I| = {deviation:.3g} > {tolerance}"
        )
    u, _, vt = np.linalg.svd(matrix)
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        raise PoseError("rotation has determinant −1 (a reflection)")
    return rotation


def quaternion_to_matrix(qvec_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(qvec_wxyz, dtype=np.float64)
    norm = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(norm) or norm < 1e-12:
        raise PoseError(f"quaternion must be 4 finite numbers, not all zero: {qvec_wxyz!r}")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """wxyz with w ≥ 0 (the sign COLMAP writes)."""
    xyzw = pycolmap.Rotation3d(np.asarray(rotation, dtype=np.float64)).quat
    wxyz = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return -wxyz if wxyz[0] < 0 else wxyz


@dataclass(frozen=True)
class Pose:
    """`cam_from_world`: a world point X maps to R @ X + t in the camera frame."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise PoseError(f"translation must be 3 finite numbers, got {self.t!r}")
        object.__setattr__(self, "R", project_to_so3(self.R))
        object.__setattr__(self, "t", t)

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_qt(cls, qvec_wxyz: Iterable[float], tvec: Iterable[float]) -> Pose:
        return cls(quaternion_to_matrix(np.asarray(list(qvec_wxyz))), np.asarray(list(tvec)))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Pose:
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape not in ((4, 4), (3, 4)):
            raise PoseError(f"pose matrix must be 3x4 or 4x4, got shape {matrix.shape}")
        return cls(matrix[:3, :3], matrix[:3, 3])

    @classmethod
    def from_center(cls, R: np.ndarray, center: np.ndarray) -> Pose:  # noqa: N803
        R = np.asarray(R, dtype=np.float64)  # noqa: N806
        return cls(R, -R @ np.asarray(center, dtype=np.float64))

    @classmethod
    def from_rigid3d(cls, rigid: pycolmap.Rigid3d) -> Pose:
        return cls(rigid.rotation.matrix(), np.asarray(rigid.translation))

    def to_rigid3d(self) -> pycolmap.Rigid3d:
        return pycolmap.Rigid3d(pycolmap.Rotation3d(self.R), self.t)

    @property
    def qvec(self) -> np.ndarray:
        return matrix_to_quaternion(self.R)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.R, self.t
        return m

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def __mul__(self, other: Pose) -> Pose:
        """Composition: (a * b) applies b first."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def gl_pose(self) -> np.ndarray:
        """The camera-to-world matrix pyrender expects (camera looks down −Z, +Y up)."""
        return np.linalg.inv(self.matrix) @ _GL_FROM_CV

    @classmethod
    def from_gl_pose(cls, gl_pose: np.ndarray) -> Pose:
        return cls.from_matrix(np.linalg.inv(np.asarray(gl_pose) @ _GL_FROM_CV))


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle of a rotation matrix, in degrees, computed stably near 0 and 180."""
    rotation = np.asarray(rotation, dtype=np.float64)
    cos = (np.trace(rotation) - 1.0) / 2.0
    skew = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0],
                     rotation[1, 0] - rotation[0, 1]])
    sin = np.linalg.norm(skew) / 2.0
    return math.degrees(math.atan2(sin, cos))


def pose_error(estimate: Pose | None, truth: Pose) -> tuple[float, float]:
    """(translation error in metres between camera centres, rotation error in degrees).

    A missing estimate is infinitely wrong.
    """
    if estimate is None:
        return math.inf, math.inf
    t_err = float(np.linalg.norm(estimate.center - truth.center))
    return t_err, rotation_angle_deg(estimate.R @ truth.R.T)


def is_correct(estimate: Pose | None, truth: Pose, max_t_m: float, max_r_deg: float) -> bool:
    t_err, r_err = pose_error(estimate, truth)
    return t_err <= max_t_m and r_err <= max_r_deg


def threshold_key(max_t_m: float, max_r_deg: float) -> str:
    """The metrics' key for a threshold pair: `"1.0m_10deg"`, `"0.25m_10deg"`."""
    deg = int(max_r_deg) if float(max_r_deg).is_integer() else max_r_deg
    return f"{float(max_t_m)}m_{deg}deg"


class ResultsFileError(DataError):
    """A malformed line in a results file; the message names the file and line."""


def read_poses(path: str | os.PathLike) -> dict[str, Pose]:
    """Read `name qw qx qy qz tx ty tz` lines (visuallocalization.net format)."""
    poses: dict[str, Pose] = {}
    names = UniqueNames(ResultsFileError)
    for line in numbered_lines(path, "poses", ResultsFileError):
        tokens = line.tokens
        if len(tokens) != 8:
            raise line.fault(f"expected 'name qw qx qy qz tx ty tz', got {len(tokens)} fields",
                             ResultsFileError)
        names.add(tokens[0], line)
        try:
            values = [float(v) for v in tokens[1:]]
            poses[tokens[0]] = Pose.from_qt(values[:4], values[4:])
        except (ValueError, PoseError) as err:
            raise line.fault(str(err), ResultsFileError) from None
    return poses


def format_pose_line(name: str, pose: Pose) -> str:
    if any(c.isspace() for c in name) or not name:
        raise ResultsFileError(f"image name {name!r} is empty or contains white space")
    values = [*pose.qvec, *pose.t]
    return name + " " + " ".join(repr(float(v)) for v in values)


def write_poses(path: str | os.PathLike, poses: Mapping[str, Pose]) -> None:
    """Write poses sorted by name, one `name qw qx qy qz tx ty tz` line each."""
    lines = [format_pose_line(name, poses[name]) for name in sorted(poses)]
    atomic_write_text(path, "".join(line + "\n" for line in lines))
