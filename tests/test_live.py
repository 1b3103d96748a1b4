"""`LiveLocalizer`: frames localized one at a time in memory get the candidates the stages
give the same images, and the final pose and γ of `localize --model`, with nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from core.camera import Camera
from localizer.candidate import read_candidates, write_query
from pipeline import localize, train
from pipeline.live import LiveLocalizer

FRAMES = 4


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in folder.rglob("*") if p.is_file()}


def _stored(candidates: list, folder: Path) -> list:
    """Candidates as the pose stage stores them and reads them back (the pose's quaternion
    round trip moves its last bit)."""
    with h5py.File(folder / "stored.h5", "w") as h5:
        write_query(h5.create_group("q"), candidates, {}, inputs="")
        return read_candidates(h5, "q")


def test_frames_get_the_stages_candidates_and_nothing_is_written(tiny_dataset, tiny_run,
                                                                 tmp_path):
    run = Path(shutil.copytree(tiny_run, tmp_path / "run"))
    queries = tiny_dataset.query_names()[:FRAMES]
    with h5py.File(tiny_run / "candidates.h5", "r") as h5:
        staged = {q: read_candidates(h5, q) for q in queries}
    with LiveLocalizer(tiny_dataset, run) as live:
        before = _snapshot(run)
        frames = {q: live.localize(tiny_dataset.query_image(q), tiny_dataset.query_camera(q), q)
                  for q in queries}
    assert _snapshot(run) == before
    assert sum(c.pose is not None for f in frames.values() for c in f.candidates) > FRAMES
    for query, frame in frames.items():
        assert frame.final is None and len(frame.candidates) == len(staged[query]) == 10
        assert [c.stored_fields() for c in _stored(frame.candidates, tmp_path)] == \
            [c.stored_fields() for c in staged[query]]
        assert {"features", "retrieval", "rerank", "matching", "pnp",
                "projection"} <= set(frame.timings)


@pytest.mark.parametrize("features", ["full", "all+projection+plane"])
def test_a_frame_gets_the_final_pose_and_gamma_of_localize_with_the_model(
        tiny_building, tiny_dataset, tiny_run, tmp_path, features):
    """The paper's features, and the candidate set's (rival, agreement, PnP statistics,
    projected and planar support) with a gate model as well as the ranker."""
    run = Path(shutil.copytree(tiny_run, tmp_path / "run"))
    model, gate_model = tmp_path / "model.json", None
    if features == "full":
        train.main(run, model, features)
    else:
        gate_model = tmp_path / "gate.json"
        train.main(run, model, features, gate_out=gate_model)
    localize.main(tiny_building, run, model=model, gate_model=gate_model,
                  target_precision=0.9)
    rows = {r["query"]: r for r in map(json.loads, (run / "queries.jsonl").open())}
    queries = tiny_dataset.query_names()[:FRAMES]
    with LiveLocalizer(tiny_dataset, run, model=model, gate_model=gate_model,
                       target_precision=0.9) as live:
        for query in queries:
            final = live.localize(tiny_dataset.query_image(query),
                                  tiny_dataset.query_camera(query), query).final
            expected = rows[query]
            assert (final.rank, final.accepted) == (expected["chosen_rank"],
                                                    expected["accepted"])
            assert final.gamma == pytest.approx(expected["gamma"], rel=1e-12)
            assert final.rank_gamma == pytest.approx(expected["rank_gamma"], rel=1e-12)
            assert final.gamma0 == pytest.approx(expected["gamma0"], rel=1e-12)
    assert len({rows[q]["chosen_rank"] for q in queries}) > 1 or any(
        rows[q]["accepted"] for q in queries)


def test_a_blank_frame_has_no_pose_and_is_not_accepted(tiny_dataset, tiny_run, tiny_model,
                                                       tmp_path):
    """A frame with nothing to see (a lens cap): candidates without a pose, γ 0, refused."""
    run = Path(shutil.copytree(tiny_run, tmp_path / "run"))
    camera: Camera = tiny_dataset.query_camera(tiny_dataset.query_names()[0])
    with LiveLocalizer(tiny_dataset, run, model=tiny_model) as live:
        frame = live.localize(np.zeros((camera.height, camera.width, 3), np.uint8), camera)
    assert frame.candidates and all(c.pose is None for c in frame.candidates)
    assert frame.final.pose is None and not frame.final.accepted and frame.final.gamma == 0.0
