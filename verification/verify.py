"""The pose-verification stage: the DensePV score of every candidate with a pose, cached in
RUN/pv.h5 keyed by query name (a rerun skips finished queries)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from .densepv import DensePV, confs
from .model import DenseModelError, load_mesh
from .render import Renderer

logger = logging.getLogger("verification")

PV_FILE = "pv.h5"


def check_dense_model(dataset) -> Path:
    """The dataset's dense model, or a clear error before any work starts."""
    path = dataset.dense_model
    if path is None:
        raise DenseModelError(
            f"{dataset.root}: this dataset has no dense model, so --pv cannot run; "
            "synthetic buildings ship model/mesh.glb")
    return Path(path)


def main(dataset, candidates: dict, out: str | Path, conf: str = "default",
         platform: str | None = None) -> Path:
    """Score `candidates` ({query: [Candidate]}) into out/pv.h5; returns its path."""
    if conf not in confs:
        raise ValueError(f"unknown PV conf {conf!r}; choose one of {', '.join(confs)}")
    path = Path(out) / PV_FILE
    meshes = load_mesh(check_dense_model(dataset))
    with h5py.File(path, "a") as h5:
        todo = [q for q in sorted(candidates)
                if not (q in h5 and h5[q].attrs.get("complete", False))]
        if not todo:
            return path
        with Renderer(meshes, platform=platform) as renderer:
            pv = DensePV(renderer, **confs[conf])
            for query in tqdm(todo, desc="pose verification", unit="query"):
                start = time.perf_counter()
                image, camera = dataset.query_image(query), dataset.query_camera(query)
                results = [pv.score(image, camera, c.pose) for c in candidates[query]]
                if query in h5:
                    del h5[query]
                group = h5.create_group(query)
                group.create_dataset("score", data=np.array([r.score for r in results]))
                group.create_dataset("valid_fraction",
                                     data=np.array([r.valid_fraction for r in results]))
                group.create_dataset("rank", data=np.array([c.rank for c in candidates[query]]))
                group.attrs["time_pv"] = time.perf_counter() - start
                group.attrs["complete"] = True
                h5.flush()
    return path


def read_scores(path: str | Path, query: str) -> dict[int, float]:
    """rank → PV score of one query's candidates."""
    with h5py.File(path, "r") as h5:
        group = h5[query]
        return dict(zip(group["rank"][()].tolist(), group["score"][()].tolist(), strict=True))
