"""Localize frames one at a time in memory, as a live camera or a robot's loop needs: the
stages of `localize` on one image without their stores (no query's features, pairs, matches
or candidates written to disk and read back), then γ, the rerank and the gate as `localize
--model` gives them. The map is a run folder's database stages, built on first use as
`localize` builds them and bound to the dataset the same way; a frame gets the candidates the
stages give the same image (tested).

    from pipeline.live import LiveLocalizer

    with LiveLocalizer(building, "outputs/run", model="outputs/model.json",
                       target_precision=0.95) as live:
        frame = live.localize(image, camera)    # RGB or grey array, a core.camera.Camera
        if frame.final.accepted:
            act_on(frame.final.pose)             # γ: frame.final.gamma; frame.timings: seconds
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from confidence.stage import FinalPose, final_poses
from confidence.table import build_table
from core import heap
from core.camera import Camera
from core.dataset import MapDataset
from localizer import extract_features, match_features, pairs_from_retrieval, projection, stages
from localizer import localize as localizer_stage
from localizer.candidate import Candidate

from .datasets import load_dataset
from .localize import check_arguments


@dataclass(frozen=True)
class LiveResult:
    """One frame: its final pose (None without a model), every candidate, and the seconds
    each stage took."""

    final: FinalPose | None
    candidates: list[Candidate]
    timings: dict[str, float] = field(default_factory=dict)


class LiveLocalizer:
    """A dataset's map (its run folder's database stages for `conf`) held open, localizing
    one frame at a time; with `model` (and optionally `gate_model`, `gate` or
    `target_precision`, as `localize` takes them) each frame also gets its final pose."""

    def __init__(self, dataset: MapDataset | str | Path, run: str | Path,
                 conf: str = "default", model: str | Path | None = None,
                 gate_model: str | Path | None = None, gate: float | None = None,
                 target_precision: float | None = None,
                 threads: int = localizer_stage.POSE_THREADS) -> None:
        self.ranker, self.gater, self.gamma0 = check_arguments(
            conf, model, False, gate, target_precision, gate_model)
        self.dataset = load_dataset(dataset) if isinstance(dataset, str | Path) else dataset
        self.conf, _ = localizer_stage.resolve_conf(conf, None)
        run = Path(run)
        localizer_stage.main(self.dataset, run, conf=conf, queries=[])  # the map: built once
        heap.hold_freed_memory()  # frames are localized in this thread, image after image
        max_side = extract_features.database_max_side(self.dataset)
        self.retrieval_features = stages.retrieval_features(self.conf)
        self.extractors = {features: extract_features.QueryExtractor(self.dataset, features,
                                                                      max_side)
                           for features in {self.retrieval_features, self.conf["features"]}}
        self.retriever = pairs_from_retrieval.Retriever(run, self.conf)
        self.matcher = match_features.Matcher(run, self.conf)
        self.poses = localizer_stage.PoseEstimator(self.dataset, run, self.conf, threads)

    def localize(self, image: np.ndarray, camera: Camera, name: str = "frame") -> LiveResult:
        """The frame's candidates (named `name`) and, with a model, its final pose."""
        start = time.perf_counter()
        features = {f: extractor.features_of(image) for f, extractor in self.extractors.items()}
        timings = {"features": time.perf_counter() - start}
        keypoints, descriptors = features[self.conf["features"]]
        db_names, scores, retrieval = self.retriever.retrieve(
            features[self.retrieval_features][1])
        timings.update(retrieval)
        _, matches, timings["matching"] = self.matcher.match_all(descriptors, db_names)
        seen = projection.QueryFeatures(keypoints, descriptors, camera)
        candidates = self.poses.estimate(name, seen, db_names, np.asarray(scores, np.float32),
                                         dict(zip(db_names, matches, strict=True)), timings)
        start = time.perf_counter()
        final = None if self.ranker is None else self._final(name, candidates, camera)
        if final is not None:
            timings["confidence"] = time.perf_counter() - start
        return LiveResult(final, candidates, timings)

    def _final(self, name: str, candidates: list[Candidate], camera: Camera) -> FinalPose:
        def size(db_name: str) -> tuple[int, int]:
            db_camera = self.dataset.database_camera(db_name)
            return db_camera.width, db_camera.height

        table = build_table({name: candidates}, lambda _: camera, size, progress=False)
        finals, _ = final_poses(table, {name: candidates}, self.ranker, self.gamma0,
                                self.gater)
        return finals[name]

    def close(self) -> None:
        for part in (self.retriever, self.matcher, self.poses):
            part.close()

    def __enter__(self) -> LiveLocalizer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
