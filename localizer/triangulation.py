"""The SfM-map variant: 3D for database keypoints by triangulation at known database poses.

For datasets without per-pixel depth (Cambridge Landmarks), trustloc builds its own sparse
model from its own features, as hloc's `triangulation` does with a reference model: every
database image is matched with its nearest database images by pose (hloc's
`pairs_from_poses`), matches are kept when they satisfy the epipolar geometry of the known
poses, matches are joined into tracks (connected components of the match graph, COLMAP's
correspondence graph), and each track is triangulated robustly with pycolmap's LO-RANSAC
(`estimate_triangulation`, reprojection error, minimum triangulation angle). A keypoint gets
its track's 3D point only where its own observation is an inlier of that point.

Cached like the other stages, named by the features preset: `sfm_matches-{features}/` (atomic
shards keyed by database image name, so a killed run keeps the pairs already matched) and
`triangulation-{features}.h5` (each image's N×3 points, NaN where untriangulated), written
whole and renamed.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import h5py
import numpy as np
import pycolmap
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from tqdm import tqdm

from core.atomic import atomic_path
from core.camera import Camera
from core.dataset import MapDataset
from core.pose import Pose
from core.store import (
    ShardedH5,
    batches,
    clean_temporaries,
    decode_names,
    encode_names,
    is_current,
    write_shard,
)

from .matching import mutual_nn_ratio

logger = logging.getLogger("localizer")

confs = {
    "default": {"num_neighbours": 10, "max_angle_deg": 60.0, "ratio": 0.8,
                "max_epipolar_error": 4.0, "max_reprojection_error": 4.0,
                "min_triangulation_angle_deg": 1.5, "seed": 0},
}

MATCHES, TRIANGULATION = "sfm_matches", "triangulation.h5"


def matches_folder(out: Path, features: str) -> Path:
    """The map matches of a features preset's keypoints (`sfm_matches-sift/`)."""
    return Path(out) / f"{MATCHES}-{features}"


def triangulation_file(out: Path, features: str) -> Path:
    """The triangulated 3D of a features preset's keypoints (`triangulation-sift.h5`)."""
    return Path(out) / f"{Path(TRIANGULATION).stem}-{features}.h5"


def pairs_from_poses(poses: list[Pose], num_neighbours: int,
                     max_angle_deg: float) -> list[list[int]]:
    """For each image, the indices of up to `num_neighbours` other images nearest by camera
    centre among those whose viewing directions differ by at most `max_angle_deg`."""
    centers = np.array([p.center for p in poses])
    axes = np.array([p.R[2] for p in poses])  # the viewing direction in world coordinates
    cos_max = np.cos(np.radians(max_angle_deg))
    neighbours = []
    for i in range(len(poses)):
        dist = np.linalg.norm(centers - centers[i], axis=1)
        dist[axes @ axes[i] < cos_max] = np.inf
        dist[i] = np.inf
        order = np.argsort(dist, kind="stable")[:num_neighbours]
        neighbours.append([int(j) for j in order if np.isfinite(dist[j])])
    return neighbours


def epipolar_inliers(kp1: np.ndarray, kp2: np.ndarray, camera1: Camera, camera2: Camera,
                     pose1: Pose, pose2: Pose, max_error_px: float) -> np.ndarray:
    """Mask of correspondences whose Sampson distance to the epipolar geometry of the known
    poses is below `max_error_px` (measured in normalised coordinates times the focal)."""
    x1 = np.column_stack([camera1.unproject(kp1), np.ones(len(kp1))])
    x2 = np.column_stack([camera2.unproject(kp2), np.ones(len(kp2))])
    relative = pose2 * pose1.inverse()
    t = relative.t
    essential = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ relative.R
    ex1 = x1 @ essential.T
    etx2 = x2 @ essential
    numerator = np.sum(x2 * ex1, axis=1) ** 2
    denominator = ex1[:, 0] ** 2 + ex1[:, 1] ** 2 + etx2[:, 0] ** 2 + etx2[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        sampson = np.sqrt(numerator / denominator)
    focal = (np.mean(camera1.focal_lengths) + np.mean(camera2.focal_lengths)) / 2
    return np.isfinite(sampson) & (sampson * focal < max_error_px)


def _write_matches(group: h5py.Group, neighbours: list[str], matches: list[np.ndarray]) -> None:
    group.create_dataset("neighbours", data=encode_names(neighbours))
    group.create_dataset("counts", data=np.array([len(m) for m in matches], np.int64))
    group.create_dataset("matches", data=np.concatenate(matches).astype(np.int32)
                         if matches else np.zeros((0, 2), np.int32))


def _match_image(dataset: MapDataset, features: ShardedH5, names: list[str], i: int,
                 others: list[int], conf: dict) -> tuple[list[str], list[np.ndarray]]:
    name = names[i]
    kp, desc = features[name]["keypoints"][()], features[name]["descriptors"][()]
    camera, pose = dataset.database_camera(name), dataset.database_pose(name)
    desc = desc.astype(np.float32)
    out_names, out_matches = [], []
    for j in others:
        other = names[j]
        kp2 = features[other]["keypoints"][()]
        matches = mutual_nn_ratio(desc, features[other]["descriptors"][()].astype(np.float32),
                                  conf["ratio"])
        keep = epipolar_inliers(kp[matches[:, 0]], kp2[matches[:, 1]], camera,
                                dataset.database_camera(other), pose,
                                dataset.database_pose(other), conf["max_epipolar_error"])
        out_names.append(other)
        out_matches.append(matches[keep])
    return out_names, out_matches


def match_database(dataset: MapDataset, folder: Path, conf: dict, features_dir: Path,
                   shard_size: int = 16) -> None:
    """Match every database image with its pose neighbours (each pair once), in shards."""
    names = dataset.database_names()
    neighbours = pairs_from_poses([dataset.database_pose(n) for n in names],
                                  conf["num_neighbours"], conf["max_angle_deg"])
    pairs: dict[int, set[int]] = {i: set() for i in range(len(names))}
    for i, near in enumerate(neighbours):  # each unordered pair once, under its smaller index
        for j in near:
            pairs[min(i, j)].add(max(i, j))
    clean_temporaries(folder)
    with ShardedH5(folder) as done:
        todo = [i for i in range(len(names)) if names[i] not in done]
    with ShardedH5(features_dir) as features, tqdm(total=len(todo), desc="map matching",
                                                   unit="img") as bar:
        for batch in batches(todo, shard_size):
            items = {}
            for i in batch:
                found = _match_image(dataset, features, names, i, sorted(pairs[i]), conf)
                items[names[i]] = functools.partial(_write_matches, neighbours=found[0],
                                                    matches=found[1])
            write_shard(folder, items)
            bar.update(len(batch))


def build_tracks(num_keypoints: list[int], edges: np.ndarray) -> np.ndarray:
    """A track label per keypoint (global index = image offset + keypoint index): the
    connected components of the match graph; −1 for keypoints matched to nothing."""
    total = int(np.sum(num_keypoints))
    if len(edges) == 0:
        return np.full(total, -1, np.int64)
    graph = coo_matrix((np.ones(len(edges), np.int8), (edges[:, 0], edges[:, 1])),
                       shape=(total, total))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    labels = labels.astype(np.int64)
    labels[sizes[labels] < 2] = -1
    return labels


def _triangulation_options(conf: dict) -> pycolmap.EstimateTriangulationOptions:
    options = pycolmap.EstimateTriangulationOptions()
    options.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    options.ransac.max_error = float(conf["max_reprojection_error"])
    options.ransac.random_seed = int(conf["seed"])
    options.min_tri_angle = float(np.radians(conf["min_triangulation_angle_deg"]))
    return options


def triangulate_tracks(labels: np.ndarray, keypoints: np.ndarray, image_of: np.ndarray,
                       cameras: list[Camera], poses: list[Pose], conf: dict) -> np.ndarray:
    """N×3 points for every keypoint (NaN where its track failed or it is an outlier)."""
    points = np.full((len(labels), 3), np.nan)
    nodes = np.flatnonzero(labels >= 0)
    if len(nodes) == 0:
        return points
    nodes = nodes[np.argsort(labels[nodes], kind="stable")]
    starts = np.flatnonzero(np.diff(labels[nodes], prepend=-2))
    ends = np.append(starts[1:], len(nodes))
    rigids = [p.to_rigid3d() for p in poses]
    colmap_cameras = [c.to_pycolmap() for c in cameras]
    options = _triangulation_options(conf)
    for start, end in tqdm(list(zip(starts, ends, strict=True)), desc="triangulation",
                           unit="track", mininterval=1.0):
        track = nodes[start:end]
        images = image_of[track]
        if len(np.unique(images)) < 2:
            continue
        result = pycolmap.estimate_triangulation(
            keypoints[track].astype(np.float64), [rigids[k] for k in images],
            [colmap_cameras[k] for k in images], options)
        if result is not None:
            points[track[np.asarray(result["inliers"], bool)]] = result["xyz"]
    return points


def _read_edges(matches: ShardedH5, names: list[str], offsets: np.ndarray) -> np.ndarray:
    index = {n: i for i, n in enumerate(names)}
    edges = []
    for i, name in enumerate(names):
        group = matches[name]
        others = [index[n] for n in decode_names(group["neighbours"][()])]
        pairs = group["matches"][()].astype(np.int64)
        owner = np.repeat(others, group["counts"][()]).astype(np.int64)
        edges.append(np.column_stack([offsets[i] + pairs[:, 0], offsets[owner] + pairs[:, 1]]))
    return np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)


def main(dataset: MapDataset, out: str | Path, features: str = "sift",
         conf: dict | str = "default") -> Path:
    """Triangulate the database's keypoints of features preset `features` (already
    extracted into RUN); returns the triangulation file. Skips the work when it is already
    on disk for these images."""
    from .stages import database_features

    conf = dict(confs[conf] if isinstance(conf, str) else conf)
    out, features_dir = Path(out), database_features(out, features)
    names = dataset.database_names()
    path = triangulation_file(out, features)
    if is_current(path, names):
        return path
    match_database(dataset, matches_folder(out, features), conf, features_dir)
    with ShardedH5(features_dir) as store:
        all_kp = [store[n]["keypoints"][()] for n in names]
    counts = [len(k) for k in all_kp]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    with ShardedH5(matches_folder(out, features)) as matches:
        edges = _read_edges(matches, names, offsets)
    labels = build_tracks(counts, edges)
    image_of = np.repeat(np.arange(len(names)), counts)
    keypoints = np.concatenate(all_kp) if all_kp else np.zeros((0, 2))
    points = triangulate_tracks(labels, keypoints, image_of,
                                [dataset.database_camera(n) for n in names],
                                [dataset.database_pose(n) for n in names], conf)
    logger.info("triangulated %d of %d database keypoints", np.isfinite(points[:, 0]).sum(),
                len(points))
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as h5:
        for i, name in enumerate(names):
            h5.create_dataset(f"points3d/{name}",
                              data=points[offsets[i]:offsets[i + 1]].astype(np.float32))
        h5.create_dataset("names", data=encode_names(names))
        h5.attrs["conf"] = repr(sorted(conf.items()))
    return path
