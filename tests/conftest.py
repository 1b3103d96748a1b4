"""Shared fixtures: one `tiny` synthetic building per test session."""

from __future__ import annotations

import os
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


@pytest.fixture(scope="session")
def tiny_building(tmp_path_factory) -> Path:
    """The tiny building of generator version 1 (seed 7): the one the end-to-end tests'
    figures were set on, with exact twins on its two floors (which the candidate-set tests
    use). Version 2, the default, has its own tests (`tiny_building_v2`)."""
    from pipeline.synthetic import generate

    out = tmp_path_factory.mktemp("tiny") / "building"
    generate.main(out, size="tiny", seed=7, version="1")
    return out


@pytest.fixture(scope="session")
def tiny_building_v2(tmp_path_factory) -> Path:
    """The tiny building of the default generator (version 2), seed 7, through the CLI."""
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("tiny-v2") / "building"
    assert main(["-q", "dataset", "synthetic", str(out), "--size", "tiny", "--seed", "7"]) == 0
    return out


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


@pytest.fixture(scope="session")
def other_building(tmp_path_factory) -> Path:
    """A second tiny building (seed 2, version 1 like `tiny_building`), through the CLI."""
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("other") / "building"
    assert main(["-q", "dataset", "synthetic", str(out), "--size", "tiny", "--seed", "2",
                 "--generator-version", "1"]) == 0
    return out


@pytest.fixture(scope="session")
def cambridge(tiny_dataset, tmp_path_factory):
    """The tiny building written in Cambridge Landmarks' format: (root, {name: source})."""
    from .writers import write_cambridge

    root = tmp_path_factory.mktemp("cambridge") / "KingsCollege"
    return root, write_cambridge(tiny_dataset, root)


@pytest.fixture(scope="session")
def cambridge_run(cambridge, tmp_path_factory) -> Path:
    """`cambridge` localized once (the SfM-map variant); read only."""
    from pipeline.cli import main

    run = tmp_path_factory.mktemp("cambridge-run") / "run"
    assert main(["-q", "localize", str(cambridge[0]), "--out", str(run)]) == 0
    return run


@pytest.fixture(scope="session")
def tiny_run(tiny_building, tmp_path_factory) -> Path:
    """The tiny building localized once (default conf); tests copy it, never change it."""
    from pipeline import localize

    run = tmp_path_factory.mktemp("tiny-run") / "run"
    localize.main(tiny_building, run)
    return run


@pytest.fixture(scope="session")
def tiny_model(tiny_run) -> Path:
    """A confidence model trained on `tiny_run`."""
    from pipeline import train

    path = tiny_run.parent / "model.json"
    train.main(tiny_run, path)
    return path
