"""Dense models for RGB-D datasets: TSDF fusion of registered frames with open3d."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from core.atomic import atomic_path
from core.camera import Camera
from core.pose import Pose


def _scene_box(frames: Iterable, camera: Camera, max_depth: float, margin: float = 0.3):
    """The box around the points of some frames (depth within max_depth), with a margin."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for _, depth, pose in frames:
        step = 8  # every 8th pixel is plenty for a bounding box
        z = depth[::step, ::step]
        rows, cols = np.nonzero(np.isfinite(z) & (z > 0) & (z < max_depth))
        pix = np.stack([cols * step + 0.5, rows * step + 0.5], axis=1)
        cam = np.column_stack([camera.unproject(pix) * z[rows, cols][:, None],
                               z[rows, cols]])
        world = pose.inverse().transform(cam)
        if len(world):
            lo, hi = np.minimum(lo, world.min(0)), np.maximum(hi, world.max(0))
    if not np.all(np.isfinite(lo)):
        raise ValueError("no valid depth in the frames to fuse")
    return lo - margin, hi + margin


def fuse(frames: Callable[[], Iterable[tuple[np.ndarray, np.ndarray, Pose]]], camera: Camera,
         out: Path, voxel: float = 0.02, max_depth: float = 4.0) -> Path:
    """Integrate (RGB, z-depth in metres with NaN holes, cam_from_world) frames into a
    coloured triangle mesh written to `out` (PLY, atomically).

    `frames()` is called twice: a sample of the frames bounds the volume, then every frame
    is integrated. (open3d 0.20's ScalableTSDFVolume and VoxelBlockGrid return empty meshes
    on this CPU build, so a UniformTSDFVolume over the scene's box is used.)
    """
    lo, hi = _scene_box(itertools.islice(frames(), None, None, 5), camera, max_depth)
    length = float((hi - lo).max())
    resolution = max(16, int(np.ceil(length / voxel)))
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=resolution * voxel, resolution=resolution, sdf_trunc=4 * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=lo)
    (fx, fy), (cx, cy) = camera.focal_lengths, camera.principal_point
    # open3d's pixel centres are at integers: COLMAP's principal point minus 0.5
    intrinsic = o3d.camera.PinholeCameraIntrinsic(camera.width, camera.height, fx, fy,
                                                  cx - 0.5, cy - 0.5)
    for rgb, depth, pose in tqdm(frames(), desc="TSDF fusion", unit="frame"):
        depth_mm = np.rint(np.nan_to_num(depth, nan=0.0) * 1000.0).astype(np.uint16)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(depth_mm),
            depth_scale=1000.0, depth_trunc=max_depth, convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intrinsic, pose.matrix)
    mesh = volume.extract_triangle_mesh()
    out = Path(out)
    with atomic_path(out) as tmp:  # keeps the .ply extension open3d writes by
        o3d.io.write_triangle_mesh(str(tmp), mesh)
    return out
