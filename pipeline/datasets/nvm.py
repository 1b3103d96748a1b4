"""VisualSFM's NVM_V3 models (Cambridge Landmarks, Aachen Day-Night) and the centre +
quaternion pose convention they share.

A camera line is `name focal qw qx qy qz cx cy cz k 0`: the focal length in pixels, the
world-to-camera rotation as a quaternion, the camera centre, and VisualSFM's radial
distortion k. COLMAP's NVM import makes it a SIMPLE_RADIAL camera with the principal point at
the image centre and distortion −k (the NVM stores no image size: it comes from the file).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.camera import Camera, CameraError
from core.pose import Pose, PoseError
from core.textfile import all_lines, parse_floats

from .base import DatasetError

QUATERNION_NORM_TOLERANCE = 1e-3


@dataclass(frozen=True)
class NvmCamera:
    focal: float
    k: float  # VisualSFM's sign
    pose: Pose

    def camera(self, width: int, height: int) -> Camera:
        return Camera("SIMPLE_RADIAL", width, height,
                      (self.focal, width / 2, height / 2, -self.k))


def pose_from_center_quaternion(center: np.ndarray, qvec_wxyz: np.ndarray, where: str) -> Pose:
    """cam_from_world from a camera centre and a world-to-camera quaternion."""
    norm = float(np.linalg.norm(qvec_wxyz))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise DatasetError(f"{where}: the quaternion has norm {norm:.6g}, expected 1 (within "
                           f"{QUATERNION_NORM_TOLERANCE})")
    try:
        return Pose.from_center(Pose.from_qt(qvec_wxyz, np.zeros(3)).R, center)
    except PoseError as err:
        raise DatasetError(f"{where}: {err}") from None


def _camera_count(path: Path, lines: list[str]) -> tuple[int, int]:
    """(index of the count line, number of cameras)."""
    if not lines or not lines[0].startswith("NVM_V3"):
        raise DatasetError(f"{path}:1: expected the NVM_V3 header")
    number = 1
    while number < len(lines) and not lines[number].strip():
        number += 1
    try:
        count = int(lines[number].split()[0])
    except (ValueError, IndexError):
        raise DatasetError(f"{path}:{number + 1}: expected the number of cameras") from None
    available = len(lines) - number - 1
    if not 0 <= count <= available:
        raise DatasetError(f"{path}:{number + 1}: {count} cameras announced but the file has "
                           f"{available} more lines")
    return number, count


def read_nvm(path: Path) -> dict[str, NvmCamera]:
    """The cameras of an NVM_V3 file, by image name as written (backslashes made '/')."""
    if not path.is_file():
        raise DatasetError(f"{path}: NVM model is missing (NVM_V3, `name focal qw qx qy qz "
                           "cx cy cz k 0` per camera)")
    lines = [line.text for line in all_lines(path, "the NVM model", DatasetError,
                                             errors="replace")]
    number, count = _camera_count(path, lines)
    cameras = {}
    for line_number in range(number + 2, number + count + 2):
        where = f"{path}:{line_number}"
        tokens = lines[line_number - 1].split()
        if len(tokens) < 10:
            raise DatasetError(f"{where}: expected `name focal qw qx qy qz cx cy cz k 0`")
        values = parse_floats(tokens[1:10], where, "focal, quaternion, centre and distortion",
                              DatasetError)
        if values[0] <= 0:
            raise DatasetError(f"{where}: the focal length must be positive, got {values[0]}")
        pose = pose_from_center_quaternion(values[5:8], values[1:5], where)
        cameras[tokens[0].replace("\\", "/")] = NvmCamera(float(values[0]), float(values[8]),
                                                          pose)
    return cameras


def nvm_camera(nvm: NvmCamera, width: int, height: int, where: str) -> Camera:
    try:
        return nvm.camera(width, height)
    except CameraError as err:
        raise DatasetError(f"{where}: {err}") from None
