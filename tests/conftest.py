"""Shared fixtures: one `tiny` synthetic building per test session, made once for all the
pytest workers of a run (`make test` runs two) and read only by the tests."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import settings

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

# Property tests draw from a fixed seed (the same examples on every run and in CI) and have no
# per-example deadline (a loaded 2-core machine must not turn slowness into failures).
settings.register_profile("trustloc", deadline=None, derandomize=True, print_blob=True)
settings.load_profile("trustloc")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SEVEN_SCENES = SHARED / "data" / "7scenes_redkitchen_0-499"


# The order of the modules for `make test`, which hands whole modules to two workers as they
# come free (`--dist loadfile --no-loadscope-reorder`): first those that need no synthetic
# building, then the generator's own (they build the version-2 building and regenerate both)
# while the other worker builds the session's building and localizes it for the next ones,
# then the longest first, so that no long module is left for the end while the other worker
# idles. A module not listed runs last.
MODULE_ORDER = (
    "test_sevenscenes.py", "test_geometry.py", "test_core.py", "test_inloc.py",  # no building
    "test_synthetic.py", "test_reliability.py", "test_faults.py", "test_cli.py",
    "test_inspection.py", "test_colmap_aachen.py", "test_inloc_pv.py", "test_cambridge.py",
    "test_pipeline.py", "test_track.py", "test_confidence.py", "test_validation.py",
    "test_verification.py",
    "test_localizer.py", "test_stages.py", "test_projection.py", "test_cascade.py",
    "test_taxonomy.py",
    "test_candidate_set.py")


def pytest_collection_modifyitems(items: list) -> None:
    rank = {name: k for k, name in enumerate(MODULE_ORDER)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a module


def _shared(tmp_path_factory, name: str, make: Callable[[Path], None]) -> Path:
    """A folder made once per test run by `make(folder)`, whichever worker asks first; the
    others wait for it under a file lock (xdist gives each worker its own temporary folder,
    inside one folder per run)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    folder, done = base / f"shared-{name}", base / f"shared-{name}.done"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # a worker that failed half-way
            folder.mkdir()
            make(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def tiny_building(tmp_path_factory) -> Path:
    """The tiny building of generator version 1 (seed 7): the one the end-to-end tests'
    figures were set on, with exact twins on its two floors (which the candidate-set tests
    use). Version 2, the default, has its own tests (`tiny_building_v2`)."""
    from pipeline.synthetic import generate

    return _shared(tmp_path_factory, "tiny", lambda folder: generate.main(
        folder / "building", size="tiny", seed=7, version="1")) / "building"


def _cli(*args: str) -> None:
    from pipeline.cli import main

    assert main(["-q", *args]) == 0


@pytest.fixture(scope="session")
def tiny_building_v2(tmp_path_factory) -> Path:
    """The tiny building of the default generator (version 2), seed 7, through the CLI."""
    return _shared(tmp_path_factory, "tiny-v2", lambda folder: _cli(
        "dataset", "synthetic", str(folder / "building"), "--size", "tiny", "--seed",
        "7")) / "building"


@pytest.fixture(scope="session")
def tiny_walk(tmp_path_factory) -> Path:
    """`tiny_building` (version 1, seed 7) with a walk as its queries (`--trajectory`), every
    sixth frame of it (0.6 m, at most 24° apart): its database is `tiny_building`'s."""
    from pipeline.synthetic import generate

    return _shared(tmp_path_factory, "tiny-walk", lambda folder: generate.main(
        folder / "building", size="tiny", seed=7, version="1", trajectory=True,
        trajectory_stride=WALK_STRIDE)) / "building"


WALK_STRIDE = 6


@pytest.fixture(scope="session")
def tiny_dataset(tiny_building):
    from pipeline.datasets import load_dataset

    return load_dataset(tiny_building)


@pytest.fixture(scope="session")
def mesh_renderer(tiny_dataset):
    """A renderer of the tiny building's dense model (what pose verification will render)."""
    from verification.model import load_mesh
    from verification.render import Renderer

    renderer = Renderer(load_mesh(tiny_dataset.dense_model))
    yield renderer
    renderer.close()


def every_nth_database_image(dataset, n: int):
    """`dataset` with only every `n`-th of its database images (its queries all there)."""
    from pipeline.datasets.base import WithoutDatabaseImages

    names = dataset.database_names()
    return WithoutDatabaseImages(dataset, [name for i, name in enumerate(names) if i % n])


def _written_scene(tmp_path_factory, name: str, write: Callable[[Path], dict]):
    """(root, {its name: source name}) of a scene `write(root)` makes in another format."""
    def make(folder: Path) -> None:
        renamed = write(folder / "scene")
        (folder / "renamed.json").write_text(json.dumps(renamed), encoding="utf-8")

    folder = _shared(tmp_path_factory, name, make)
    return folder / "scene", json.loads((folder / "renamed.json").read_text())


def _localized(tmp_path_factory, name: str, root: Path) -> Path:
    """`root` localized once through the CLI, uninterrupted; read only."""
    return _shared(tmp_path_factory, name, lambda folder: _cli(
        "localize", str(root), "--out", str(folder / "run"))) / "run"


@pytest.fixture(scope="session")
def cambridge(tiny_dataset, tmp_path_factory):
    """The tiny building written in Cambridge Landmarks' format: (root, {name: source})."""
    from .writers import write_cambridge

    return _written_scene(tmp_path_factory, "cambridge",
                          lambda root: write_cambridge(tiny_dataset, root))


@pytest.fixture(scope="session")
def cambridge_run(cambridge, tmp_path_factory) -> Path:
    """`cambridge` localized once (the SfM-map variant)."""
    return _localized(tmp_path_factory, "cambridge-run", cambridge[0])


@pytest.fixture(scope="session")
def aachen_scene(tiny_dataset, tmp_path_factory):
    """The tiny building in Aachen Day-Night's layout with a third of its database images
    (the SfM-map variant at a third of the cost: its tests check the format, the submission
    and resuming, not accuracy): (root, {Aachen name: source name})."""
    from .writers import write_aachen

    return _written_scene(tmp_path_factory, "aachen", lambda root: write_aachen(
        every_nth_database_image(tiny_dataset, 3), root))


@pytest.fixture(scope="session")
def aachen_run(aachen_scene, tmp_path_factory) -> Path:
    """`aachen_scene` localized once."""
    return _localized(tmp_path_factory, "aachen-run", aachen_scene[0])


@pytest.fixture(scope="session")
def tiny_run(tiny_building, tmp_path_factory) -> Path:
    """The tiny building localized once (default conf); tests copy it, never change it."""
    from pipeline import localize

    return _shared(tmp_path_factory, "tiny-run",
                   lambda folder: localize.main(tiny_building, folder / "run")) / "run"


@pytest.fixture()
def spies(monkeypatch) -> dict[str, list[str]]:
    """Which queries each per-query stage of the localizer computes, by stage (its class
    name), while the test runs."""
    from localizer import extract_features, localize, match_features, pairs_from_retrieval

    calls: dict[str, list[str]] = {}
    for stage in (extract_features.QueryExtractor, pairs_from_retrieval.Retriever,
                  match_features.Matcher, localize.PoseEstimator):
        original = stage.__call__

        def spy(self, query, original=original, name=stage.__name__):
            calls.setdefault(name, []).append(query)
            return original(self, query)

        monkeypatch.setattr(stage, "__call__", spy)
    return calls


def with_database_of(run: Path, out: Path) -> Path:
    """A new run folder `out` holding `run`'s database stages (features, VLAD index and the
    inputs record they are bound to) and no query yet: for the tests of the query stages,
    which need not extract and index the database again. The conf is not copied, so a test
    may localize with another conf of the same features and retrieval."""
    out.mkdir(parents=True)
    for folder in run.glob("features-*-database"):
        shutil.copytree(folder, out / folder.name)
    for path in [*run.glob("retrieval-*.h5"), run / "inputs.json"]:
        shutil.copy2(path, out / path.name)
    return out


@pytest.fixture(scope="session")
def tiny_benchmark(tiny_building, tiny_run, tmp_path_factory) -> Path:
    """`benchmark` of the tiny building on the session's run, generalizing to the same
    building localized with the `fast` conf; read only (its folder: report, metrics.json)."""
    from pipeline import benchmark

    def make(folder: Path) -> None:
        shutil.copytree(tiny_run, folder / "bench" / "run")
        benchmark.main(tiny_building, folder / "bench",
                       generalize=[("fast", tiny_building, "fast")])

    return _shared(tmp_path_factory, "tiny-benchmark", make) / "bench"


@pytest.fixture(scope="session")
def tiny_model(tiny_run, tmp_path_factory) -> Path:
    """A confidence model trained on `tiny_run`."""
    from pipeline import train

    return _shared(tmp_path_factory, "tiny-model", lambda folder: train.main(
        tiny_run, folder / "model.json")) / "model.json"


def within(seconds: float, work):
    """`work()`'s result or exception, run in a thread so that a hang fails the test."""
    import threading

    outcome = []

    def run():
        try:
            outcome.append(("ok", work()))
        except BaseException as err:  # noqa: BLE001 (handed back to the test)
            outcome.append(("error", err))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still waiting after {seconds} s"
    return outcome[0]

