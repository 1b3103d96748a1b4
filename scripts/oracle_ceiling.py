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
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import sys
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.errors import DataError  # noqa: E402
from core.pose import is_correct  # noqa: E402
from localizer import localize  # noqa: E402
from localizer.candidate import read_candidates  # noqa: E402
from localizer.matching import MATCHERS  # noqa: E402
from localizer.pnp import estimate_pose  # noqa: E402
from pipeline.datasets import load_dataset  # noqa: E402

THRESHOLD = (1.0, 10.0)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--conf", default="default", choices=sorted(localize.confs))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("ceiling.json"))
    args = parser.parse_args()
    try:
        dataset = load_dataset(args.dataset)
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
    context = multiprocessing.get_context("spawn")
    with context.Pool(args.jobs, _open_worker, (str(args.dataset), str(args.run), conf)) as pool:
        found = dict(tqdm(pool.imap_unordered(first_right_image, misses), total=len(misses),
                          desc="scanning the database", unit="query"))
        pool.close()  # workers end by themselves: terminating them makes glog print traces
        pool.join()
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
    print(f"{'dataset':28s} {'queries':>7s} {'oracle':>7s} {'misses':>7s} {'reachable':>9s} "
          f"{'ceiling':>8s} {'ceiling (mapped)':>16s}")
    print(f"{str(args.dataset):28s} {len(truth):7d} {100 * result['oracle']:6.1f}% "
          f"{len(misses):7d} {len(reachable):9d} {100 * result['ceiling']:7.1f}% "
          f"{100 * result['ceiling_mapped']:15.1f}%")
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
