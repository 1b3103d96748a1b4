"""Camera intrinsics in COLMAP's conventions.

Pixel coordinates follow COLMAP: the centre of the top-left pixel is (0.5, 0.5), so the pixel
at row r, column c has its centre at (c + 0.5, r + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pycolmap

from .errors import DataError

# model name -> parameter names, in COLMAP's order
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
}


class CameraError(DataError):
    """A camera definition that cannot be used."""


@dataclass(frozen=True)
class Camera:
    """A COLMAP camera: model name, image size and parameters."""

    model: str
    width: int
    height: int
    params: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise CameraError(
                f"unknown camera model {self.model!r}; supported: {', '.join(CAMERA_MODELS)}"
            )
        expected = len(CAMERA_MODELS[self.model])
        params = tuple(float(p) for p in self.params)
        if len(params) != expected:
            raise CameraError(
                f"camera model {self.model} takes {expected} parameters "
                f"({', '.join(CAMERA_MODELS[self.model])}), got {len(params)}"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CameraError(f"camera size must be positive, got {self.width}x{self.height}")
        if not np.all(np.isfinite(params)) or self.focal_lengths[0] <= 0 or (
            self.focal_lengths[1] <= 0
        ):
            raise CameraError(f"camera parameters must be finite with positive focal: {params}")
        object.__setattr__(self, "params", params)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def pinhole(cls, width: int, height: int, fx: float, fy: float | None = None,
                cx: float | None = None, cy: float | None = None) -> Camera:
        """A PINHOLE camera; the principal point defaults to the image centre."""
        return cls("PINHOLE", width, height, (
            fx, fx if fy is None else fy,
            width / 2 if cx is None else cx, height / 2 if cy is None else cy,
        ))

    @property
    def focal_lengths(self) -> tuple[float, float]:
        if self.model == "PINHOLE":
            return self.params[0], self.params[1]
        return self.params[0], self.params[0]

    @property
    def principal_point(self) -> tuple[float, float]:
        i = 2 if self.model == "PINHOLE" else 1
        return self.params[i], self.params[i + 1]

    @property
    def radial(self) -> float:
        return self.params[3] if self.model == "SIMPLE_RADIAL" else 0.0

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name
        (fx, fy), (cx, cy) = self.focal_lengths, self.principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> Camera:
        """The camera of the image resized by `factor` (COLMAP's rule: the borders scale)."""
        width = max(1, round(self.width * factor))
        height = max(1, round(self.height * factor))
        sx, sy = width / self.width, height / self.height
        p = list(self.params)
        if self.model == "PINHOLE":
            p[0], p[1], p[2], p[3] = p[0] * sx, p[1] * sy, p[2] * sx, p[3] * sy
        else:
            p[0], p[1], p[2] = p[0] * (sx + sy) / 2, p[1] * sx, p[2] * sy
        return Camera(self.model, width, height, tuple(p))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project Nx3 points in camera coordinates to Nx2 pixels (NaN behind the camera)."""
        points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = points_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = points_cam[:, :2] / z[:, None]
        uv[z <= 0] = np.nan
        k = self.radial
        if k:
            r2 = np.sum(uv**2, axis=1, keepdims=True)
            uv = uv * (1.0 + k * r2)
        (fx, fy), (cx, cy) = self.focal_lengths, self.principal_point
        return uv * np.array([fx, fy]) + np.array([cx, cy])

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Nx2 pixels -> Nx2 normalised image coordinates (x/z, y/z)."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        (fx, fy), (cx, cy) = self.focal_lengths, self.principal_point
        uv = (pixels - np.array([cx, cy])) / np.array([fx, fy])
        k = self.radial
        if k:  # invert the one-parameter radial distortion by fixed-point iteration
            undist = uv.copy()
            for _ in range(20):
                r2 = np.sum(undist**2, axis=1, keepdims=True)
                undist = uv / (1.0 + k * r2)
            uv = undist
        return uv

    def to_pycolmap(self) -> pycolmap.Camera:
        return pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=list(self.params)
        )

    @classmethod
    def from_pycolmap(cls, camera: pycolmap.Camera) -> Camera:
        return cls(camera.model.name, camera.width, camera.height, tuple(camera.params))

    def to_line(self, name: str) -> str:
        """`name MODEL w h params` as in COLMAP's cameras.txt and hloc's query lists."""
        params = " ".join(repr(float(p)) for p in self.params)
        return f"{name} {self.model} {self.width} {self.height} {params}"

    @classmethod
    def from_tokens(cls, tokens: list[str]) -> Camera:
        """Parse `MODEL w h params...` (the tokens after the name)."""
        if len(tokens) < 3:
            raise CameraError("expected MODEL WIDTH HEIGHT PARAMS...")
        try:
            width, height = int(tokens[1]), int(tokens[2])
            params = tuple(float(p) for p in tokens[3:])
        except ValueError as err:
            raise CameraError(f"not a number in {' '.join(tokens)!r}: {err}") from None
        return cls(tokens[0], width, height, params)
