"""The oracle a perfect retrieval would give: for every mapped query that none of a conf's
candidates localizes (at 1 m, 10°), match it against **every** database image and run one
PnP per image, with the conf's features, matcher and PnP; the query is reachable when some
image gives a right pose. Ceiling = (oracle hits + reachable misses) / queries. What the
ceiling leaves out no retrieval can bring with these features and matcher (blank walls,
close-ups, views no single image shares enough of). Prints a table and writes JSON.

    python scripts/oracle_ceiling.py DATASET --run RUN [--conf default] [--jobs 2]
        [--out ceiling.json]

RUN is a run folder of DATASET (made if missing; cached stages are reused). Database images
are tried nearest first (by camera centre to the query's true one) and the scan stops at the
first right pose, so only queries that no image localizes cost a full scan.

`--coverage` (a dataset with a dense model) says why each unreachable miss is: the share of
its visible surface (true depth, every 8th pixel) that the database image seeing most of it
from within 30° of its viewing direction sees (z-buffered), how many of that image's 3D
keypoints land within 3 px of a query keypoint at the true pose (what a perfect descriptor
could match), and its best pose from that image with and without the ratio test.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.errors import DataError  # noqa: E402
from core.pose import is_correct, pose_error  # noqa: E402
from core.processes import unordered_in_processes  # noqa: E402
from localizer import localize  # noqa: E402
from localizer.candidate import read_candidates  # noqa: E402
from localizer.matching import MATCHERS  # noqa: E402
from localizer.pnp import estimate_pose  # noqa: E402
from pipeline.datasets import depth_to_world, load_dataset  # noqa: E402

THRESHOLD = (1.0, 10.0)
COVERAGE_STEP_PX = 8  # the query's surface: every 8th pixel of its true depth
MAX_VIEW_ANGLE_DEG = 30.0  # a database image "sees" the surface from within this angle
LANDING_PX = 3.0
_WORKER: dict = {}  # one process's dataset and stores


def _open_worker(dataset_dir: str, run: str, conf: dict) -> None:
    logging.disable(logging.INFO)
    dataset = load_dataset(dataset_dir)
    _WORKER.update(dataset=dataset, conf=conf,
                   stores=localize.PoseEstimator(dataset, Path(run), conf))


def first_right_image(query: str) -> tuple[str, dict | None]:
    """The nearest database image whose single PnP localizes `query`, with its rank in the
    scan and its inliers; None when no image does."""
    dataset, conf, stores = _WORKER["dataset"], _WORKER["conf"], _WORKER["stores"]
    truth, camera = dataset.query_pose(query), dataset.query_camera(query)
    features = stores.queries[query]
    kp, desc = features["keypoints"][()], features["descriptors"][()]
    names = stores.around.names  # the database cameras, as the pose stage holds them
    order = np.argsort(np.linalg.norm(stores.around.centers - truth.center, axis=1),
                       kind="stable")
    for scanned, index in enumerate(order, 1):
        db = stores.database[names[index]]
        xyz = stores.points3d(names[index])
        matches = MATCHERS[conf["matcher"]](desc, db["descriptors"][()], conf)
        corr = matches[np.isfinite(xyz[matches[:, 1]]).all(axis=1)]
        result = estimate_pose(kp[corr[:, 0]], xyz[corr[:, 1]], camera, conf["max_error"],
                               seed=conf["seed"])
        if result.pose is not None and is_correct(result.pose, truth, *THRESHOLD):
            return query, {"image": names[index], "scanned": scanned,
                           "inliers": int(result.inlier_mask.sum())}
    return query, None


def visible_surface(renderer, camera, pose, step: int = COVERAGE_STEP_PX) -> np.ndarray:
    """N×3 world points of the surface `camera` sees at `pose`: every `step`-th pixel."""
    depth = renderer.render(camera, pose, depth_only=True)[1]
    points = depth_to_world(depth, camera, pose)[step // 2::step, step // 2::step].reshape(-1, 3)
    return points[np.isfinite(points[:, 0])]


def seen_share(points: np.ndarray, camera, pose, depth: np.ndarray) -> float:
    """The share of `points` (world) that a view with z-depth `depth` at `pose` sees: inside
    the image, in front, and not hidden (its depth within 3% + 3 cm of the rendered one)."""
    if not len(points):
        return 0.0
    local = pose.transform(points)
    uv = camera.project(local)
    h, w = depth.shape
    inside = (np.isfinite(uv).all(axis=1) & (local[:, 2] > 0.05) & (uv[:, 0] >= 0)
              & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h))
    z = depth[uv[inside, 1].astype(int), uv[inside, 0].astype(int)]
    return float(np.sum(np.abs(z - local[inside, 2]) < 0.03 * local[inside, 2] + 0.03)
                 / len(points))


def best_seeing_image(dataset, renderer, around, camera, truth,
                      depths: dict) -> tuple[float, str | None]:
    """(share, name) of the database image seeing most of the surface `camera` sees at
    `truth`, among those whose optical axis is within MAX_VIEW_ANGLE_DEG of its (`around`:
    the database cameras' `DatabasePoses`); `depths` caches the database renders."""
    surface = visible_surface(renderer, camera, truth)
    aligned = around.axes @ truth.R[2] >= np.cos(np.radians(MAX_VIEW_ANGLE_DEG))
    best, best_name = 0.0, None
    for name in (around.names[i] for i in np.flatnonzero(aligned)):
        pose = dataset.database_pose(name)
        if name not in depths:
            depths[name] = renderer.render(dataset.database_camera(name), pose,
                                           depth_only=True)[1]
        share = seen_share(surface, dataset.database_camera(name), pose, depths[name])
        if share > best:
            best, best_name = share, name
    return best, best_name


def _single_image_evidence(query: str, image: str, dataset, stores, conf: dict) -> dict:
    """The image's 3D keypoints landing on the query's at the true pose, and its pose from
    the image with and without the ratio test (inliers, [m, °] error)."""
    from scipy.spatial import cKDTree

    camera, truth = dataset.query_camera(query), dataset.query_pose(query)
    features, db = stores.queries[query], stores.database[image]
    kp, desc = features["keypoints"][()], features["descriptors"][()]
    xyz = stores.points3d(image)
    landing = camera.project(truth.transform(xyz[np.isfinite(xyz).all(axis=1)]))
    landing = landing[np.isfinite(landing).all(axis=1)]
    near = (cKDTree(kp[:, :2]).query(landing, distance_upper_bound=LANDING_PX)[0]
            if len(landing) and len(kp) else np.zeros(0))
    out = {"landing_keypoints": int(np.sum(near < LANDING_PX))}
    for matcher in ("mnn-ratio", "mnn"):
        matches = MATCHERS[matcher](desc, db["descriptors"][()], conf)
        corr = matches[np.isfinite(xyz[matches[:, 1]]).all(axis=1)]
        estimate = estimate_pose(kp[corr[:, 0]], xyz[corr[:, 1]], camera, conf["max_error"],
                                 seed=conf["seed"])
        placed = estimate.pose is not None
        out[matcher] = {"inliers": int(estimate.inlier_mask.sum()) if placed else 0,
                        "error": list(pose_error(estimate.pose, truth)) if placed else None}
    return out


def coverage(query: str, dataset, renderer, stores, conf: dict, depths: dict) -> dict:
    """Why `query` is unreachable (`--coverage`); `depths` caches database renders."""
    share, image = best_seeing_image(dataset, renderer, stores.around,
                                     dataset.query_camera(query), dataset.query_pose(query),
                                     depths)
    result = {"seen_share": share, "image": image}
    if image is not None:
        result.update(_single_image_evidence(query, image, dataset, stores, conf))
    return result


def _coverage_of(unreachable: list[str], dataset, run: Path, conf: dict) -> dict:
    from verification.model import load_mesh
    from verification.render import Renderer

    renderer, depths = Renderer(load_mesh(dataset.dense_model)), {}
    stores = localize.PoseEstimator(dataset, run, conf)
    try:
        return {q: coverage(q, dataset, renderer, stores, conf, depths)
                for q in tqdm(unreachable, desc="coverage", unit="query")}
    finally:
        stores.close()
        renderer.close()


def _print_coverage(found: dict) -> None:
    print(f"{'unreachable':20s} {'seen share':>10s} {'landing kp':>10s} "
          f"{'ratio: inliers, m, deg':>24s} {'no ratio: inliers, m, deg':>26s}")
    for query, c in found.items():
        cells = [f"{c[m]['inliers']:4d}, " + ("—" if c[m]["error"] is None else
                                             "{:.2f}, {:.0f}".format(*c[m]["error"]))
                 if m in c else "no image" for m in ("mnn-ratio", "mnn")]
        print(f"{query:20s} {c['seen_share']:10.2f} {c.get('landing_keypoints', 0):10d} "
              f"{cells[0]:>24s} {cells[1]:>26s}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--conf", default="default", choices=sorted(localize.confs))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("ceiling.json"))
    parser.add_argument("--coverage", action="store_true",
                        help="say why each unreachable miss is (needs the dense model)")
    args = parser.parse_args()
    try:
        dataset = load_dataset(args.dataset)
        if args.coverage and dataset.dense_model is None:
            raise DataError(f"{args.dataset}: --coverage needs the dataset's dense model")
        path = localize.main(dataset, args.run, conf=args.conf, jobs=args.jobs)
    except (DataError, OSError) as error:
        print(f"oracle_ceiling: error: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    conf = localize.confs[args.conf]
    names = dataset.query_names()
    with h5py.File(path, "r") as h5:
        candidates = {q: read_candidates(h5, q) for q in names}
    truth = {q: p for q in names if (p := dataset.query_pose(q)) is not None}
    hits = {q for q, p in truth.items()
            if any(c.pose is not None and is_correct(c.pose, p, *THRESHOLD)
                   for c in candidates[q])}
    unmapped = set(dataset.unmapped_queries) & set(truth)
    misses = sorted(set(truth) - hits - unmapped)
    found = dict(tqdm(unordered_in_processes(
        first_right_image, misses, args.jobs, _open_worker,
        (str(args.dataset), str(args.run), conf), "scanning the database"),
        total=len(misses), desc="scanning the database", unit="query"))
    reachable = {q: f for q, f in found.items() if f is not None}
    result = {
        "dataset": str(args.dataset), "conf": args.conf, "threshold": list(THRESHOLD),
        "queries": len(truth), "mapped": len(truth) - len(unmapped),
        "oracle": len(hits) / len(truth), "mapped_misses": len(misses),
        "reachable_misses": len(reachable),
        "ceiling": (len(hits) + len(reachable)) / len(truth),
        "ceiling_mapped": (len(hits - unmapped) + len(reachable)) / (len(truth) - len(unmapped)),
        "scanned_median": float(np.median([f["scanned"] for f in reachable.values()]))
        if reachable else None,
        "reachable": reachable, "unreachable": sorted(set(misses) - set(reachable)),
    }
    if args.coverage:
        result["coverage"] = _coverage_of(result["unreachable"], dataset, args.run, conf)
    print(f"{'dataset':28s} {'queries':>7s} {'oracle':>7s} {'misses':>7s} {'reachable':>9s} "
          f"{'ceiling':>8s} {'ceiling (mapped)':>16s}")
    print(f"{str(args.dataset):28s} {len(truth):7d} {100 * result['oracle']:6.1f}% "
          f"{len(misses):7d} {len(reachable):9d} {100 * result['ceiling']:7.1f}% "
          f"{100 * result['ceiling_mapped']:15.1f}%")
    if args.coverage:
        _print_coverage(result["coverage"])
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
