"""InLoc's dense model: the laser scans' coloured points, projected with a z-buffer.

InLoc renders a candidate pose by projecting every point of the scan the retrieved cutout
came from into the (downsampled) query camera, one pixel per point, the nearest point
winning (`ht_Points2Persp`); pixels no point reaches stay empty. `PointCloudRenderer` does
the same, vectorised, with the renderer's interface (colour + z-depth, 0 = nothing), so the
DensePV score runs unchanged on it.

A scan is `database/scans/<FLOOR>/<bldg>_scan_<scan>.ptx.mat`: a MATLAB cell `A` whose cells
1–3 are the X, Y, Z columns and 5–7 the R, G, B columns (cell 4 is the intensity), in the
scan's frame; the alignment's `P_after` moves it into the floor's frame. Points at the origin
are a PTX file's "no return" and are dropped. MATLAB v7.3 files (HDF5) are read with h5py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.camera import Camera
from core.pose import Pose

from .model import DenseModelError

PTX_CELLS = 7


def _cells_scipy(path: Path) -> list[np.ndarray]:
    from scipy.io import loadmat

    cells = np.asarray(loadmat(path, variable_names=["A"])["A"], dtype=object).ravel()
    return [np.asarray(c, dtype=np.float64).ravel() for c in cells]


def _cells_hdf5(path: Path) -> list[np.ndarray]:
    import h5py

    with h5py.File(path, "r") as h5:
        refs = np.asarray(h5["A"][()]).ravel()
        return [np.asarray(h5[ref][()], dtype=np.float64).ravel() for ref in refs]


def read_ptx_mat(path: str | Path, p_after: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(N×3 float32 points in the aligned frame, N×3 uint8 colours) of a `.ptx.mat` scan."""
    path = Path(path)
    hint = "InLoc ships the scans as database/scans/<FLOOR>/<bldg>_scan_<scan>.ptx.mat"
    if not path.is_file():
        raise DenseModelError(f"{path}: scan is missing; {hint}")
    import h5py

    reader = _cells_hdf5 if h5py.is_hdf5(path) else _cells_scipy  # v7.3 files are HDF5
    try:
        cells = reader(path)
    except Exception as err:  # scipy and h5py raise many types on a foreign file
        raise DenseModelError(f"{path}: cannot read the scan ({err}); {hint}") from None
    if len(cells) < PTX_CELLS:
        raise DenseModelError(f"{path}: the cell A has {len(cells)} cells, expected "
                              f"{PTX_CELLS} (X, Y, Z, intensity, R, G, B)")
    sizes = {len(c) for c in cells[:PTX_CELLS]}
    if len(sizes) != 1:
        raise DenseModelError(f"{path}: the cells of A differ in length: {sorted(sizes)}")
    xyz = np.column_stack(cells[:3])
    rgb = np.column_stack(cells[4:7])
    keep = np.isfinite(xyz).all(axis=1) & np.isfinite(rgb).all(axis=1) & (
        np.abs(xyz).sum(axis=1) > 0)
    xyz, rgb = xyz[keep], rgb[keep]
    if p_after is not None:
        xyz = xyz @ p_after[:3, :3].T + p_after[:3, 3]
    return xyz.astype(np.float32), np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


class PointCloudRenderer:
    """Colour and z-depth of a coloured point cloud at a pose: one pixel per point, the
    nearest point wins (InLoc's z-buffer projection). Lens distortion is ignored, as the mesh
    renderer does."""

    def __init__(self, points: np.ndarray, colors: np.ndarray) -> None:
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        if len(points) != len(colors):
            raise ValueError(f"{len(points)} points but {len(colors)} colours")
        self.points, self.colors = points, colors

    def render(self, camera: Camera, pose: Pose, flat: bool = True, **_) -> tuple:
        h, w = camera.height, camera.width
        cam = self.points @ pose.R.T.astype(np.float32) + pose.t.astype(np.float32)
        z = cam[:, 2]
        front = z > 1e-6
        cam, z, colors = cam[front], z[front], self.colors[front]
        (fx, fy), (cx, cy) = camera.focal_lengths, camera.principal_point
        u = np.floor(cam[:, 0] / z * fx + cx).astype(np.int64)
        v = np.floor(cam[:, 1] / z * fy + cy).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        pixel, z, colors = v[inside] * w + u[inside], z[inside], colors[inside]
        zbuf = np.full(h * w, np.inf, np.float32)
        np.minimum.at(zbuf, pixel, z)
        nearest = z == zbuf[pixel]  # ties: the same depth, any of them is the nearest
        color = np.zeros((h * w, 3), np.uint8)
        color[pixel[nearest]] = colors[nearest]
        zbuf[~np.isfinite(zbuf)] = 0.0
        return color.reshape(h, w, 3), zbuf.reshape(h, w)

    def close(self) -> None:
        pass
