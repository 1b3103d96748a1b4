"""Faults: runs killed at random moments, fuzzed parsers, degenerate inputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.atomic import TEMPORARY_GLOB
from core.camera import Camera, CameraError
from core.pose import ResultsFileError, read_poses, write_poses
from core.store import KILL_AT_ENV, ShardedH5
from localizer import localize, stages
from localizer.candidate import read_candidates
from localizer.pnp import estimate_pose
from pipeline.datasets import DatasetError, load_dataset
from pipeline.datasets.layout import read_cameras, write_cameras
from pipeline.datasets.sevenscenes import read_pose

from .conftest import with_database_of

ROOT = Path(__file__).resolve().parents[1]


def _kill_and_resume(args: list[str], kills: list[tuple[str, int]],
                     before_final=lambda: None) -> list[str]:
    """Run the command once per kill point (STORE, N), each run SIGKILLed by itself right
    after writing shard N of STORE (`TRUSTLOC_KILL_AT`), then let it finish. Returns the log
    of the final, uninterrupted run."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    for store, index in kills:
        killed = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT,
                                env={**env, KILL_AT_ENV: f"{store}:{index}"},
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        assert killed.returncode == -signal.SIGKILL, (store, index, killed.returncode)
    before_final()
    final = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, env=env,
                           capture_output=True, text=True)
    assert final.returncode == 0, final.stderr[-2000:]
    return final.stderr.splitlines()


def _same_candidates(a: Path, b: Path, queries: list[str] | None = None) -> None:
    with h5py.File(a, "r") as ha, h5py.File(b, "r") as hb:
        assert sorted(ha) == sorted(hb)
        for q in queries or list(ha):
            for x, y in zip(read_candidates(ha, q), read_candidates(hb, q), strict=True):
                assert (x.db_name, x.num_inliers) == (y.db_name, y.num_inliers)
                assert (x.pose is None) == (y.pose is None)
                if x.pose is not None:
                    np.testing.assert_array_equal(x.pose.matrix, y.pose.matrix)


@pytest.mark.slow
def test_killed_localize_resumes_and_matches_an_uninterrupted_run(tiny_building, tiny_dataset,
                                                                   tiny_run, tmp_path):
    """Killed in every stage's store in turn: database features (after 3 shards of 16
    images), query features, retrieval pairs, matches (after some queries each), then after
    4 queries' candidates; the rerun resumes and ends with an uninterrupted run's files."""
    reference = tiny_run
    run = tmp_path / "killed"
    conf = localize.confs["default"]
    stores = [stages.database_features(run, "sift"), stages.query_features(run, "sift"),
              stages.pairs_journal(run, conf), stages.matches_store(run, conf),
              stages.candidates_journal(run, "default")]
    finished = {}

    def count_finished():
        with ShardedH5(stores[-1]) as journal, ShardedH5(stores[0]) as features:
            finished["queries"], finished["images"] = len(journal), len(features)

    log = _kill_and_resume(["localize", str(tiny_building), "--out", str(run)],
                           [(s.name, i) for s, i in zip(stores, (2, 5, 6, 7, 3), strict=True)],
                           before_final=count_finished)
    _same_candidates(reference / "candidates.h5", run / "candidates.h5")
    assert finished == {"queries": 4, "images": len(tiny_dataset.database_names())}
    assert any("4 of 16 queries already localized" in line for line in log), log[-5:]
    for folder in stores:  # every shard is whole
        assert not list(folder.glob(TEMPORARY_GLOB)) and not list(folder.glob("damaged-*"))
    for store in stores[1:4]:  # every stage's file as the uninterrupted run's
        with ShardedH5(store) as a, ShardedH5(reference / store.name) as b:
            assert a.names() == b.names()
            for name in a.names():
                for key in a[name]:
                    np.testing.assert_array_equal(a[name][key][()], b[name][key][()])
    pairs = stages.pairs_file(run, conf)
    assert pairs.read_text() == (reference / pairs.name).read_text()


@pytest.mark.slow
def test_killed_sfm_localize_resumes_and_matches_an_uninterrupted_run(aachen_scene, aachen_run,
                                                                      tmp_path):
    """The SfM-map variant (Aachen's layout): map matching shards and the triangulation
    survive kills; the rerun ends with the candidates of an uninterrupted run."""
    scene, reference = aachen_scene[0], aachen_run
    run = tmp_path / "killed"
    _kill_and_resume(["localize", str(scene), "--out", str(run)],
                     [("sfm_matches-sift", 1), ("candidates-default.journal", 1)])
    _same_candidates(reference / "candidates.h5", run / "candidates.h5",
                     load_dataset(scene).query_names())
    with h5py.File(reference / "triangulation-sift.h5", "r") as a, \
            h5py.File(run / "triangulation-sift.h5", "r") as b:
        for name in a["names"][()]:
            key = f"points3d/{name.decode()}"
            np.testing.assert_array_equal(a[key][()], b[key][()])
    assert not list((run / "sfm_matches-sift").glob(TEMPORARY_GLOB))


@pytest.mark.slow
def test_killed_benchmark_resumes_with_the_same_results(tiny_building, tiny_run,
                                                        tiny_benchmark, tmp_path):
    """Killed among the queries, the rerun's report has the figures of the session's
    uninterrupted benchmark (on the session's run; its generalization section aside)."""
    reference = tiny_benchmark
    # killed among the queries (kills in every store of the localizer are tested by the
    # localize tests above), so its database stages are the session run's
    run = tmp_path / "killed"
    with_database_of(tiny_run, run / "run")
    _kill_and_resume(["-q", "benchmark", str(tiny_building), "--out", str(run)],
                     [("candidates-default.journal", 9)])
    a = json.loads((reference / "metrics.json").read_text())
    b = json.loads((run / "metrics.json").read_text())
    for key in ("auc", "average_precision", "ablation", "accuracy_test", "calibration"):
        assert a[key] == b[key], key


text_lines = st.lists(st.text(alphabet=st.characters(blacklist_categories=("Cs",)),
                              max_size=60), max_size=6)


PARSERS = {"results.txt": (read_poses, write_poses, ResultsFileError),
           "cameras.txt": (read_cameras, write_cameras, DatasetError)}


@pytest.mark.parametrize("filename", sorted(PARSERS))
@settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=text_lines)
def test_text_parsers_parse_or_fail_cleanly(tmp_path, filename, lines):
    """Fuzzed lines: an error naming the file, or a parse of the names the lines hold that
    survives writing and reading back."""
    parse, write, error = PARSERS[filename]
    path = tmp_path / filename
    path.write_text("\n".join(lines), encoding="utf-8")
    try:
        parsed = parse(path)
    except error as err:
        assert filename in str(err)
        return
    listed = {line.split()[0] for line in "\n".join(lines).splitlines()
              if line.strip() and not line.strip().startswith("#")}
    assert set(parsed) == listed
    again = tmp_path / f"again-{filename}"
    write(again, parsed)
    back = parse(again)
    assert set(back) == set(parsed)
    for name, value in parsed.items():
        if isinstance(value, Camera):
            assert back[name] == value
        else:
            np.testing.assert_allclose(back[name].matrix, value.matrix, atol=1e-12)


@settings(max_examples=100)
@given(st.lists(st.one_of(st.text(max_size=8), st.floats(allow_nan=True).map(str),
                          st.integers(-5, 5000).map(str)), max_size=8))
def test_camera_tokens_parse_or_fail_cleanly(tokens):
    """A CameraError, or a camera whose own line parses back to it."""
    try:
        camera = Camera.from_tokens(tokens)
    except CameraError:
        return
    assert camera.width > 0 and camera.height > 0 and camera.model == tokens[0]
    assert Camera.from_tokens(camera.to_line("x").split()[1:]) == camera


@settings(max_examples=100, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(1.0)),
                min_size=0, max_size=20))
def test_sevenscenes_pose_parser_parses_or_fails_cleanly(tmp_path, values):
    path = tmp_path / "frame-000000.pose.txt"
    path.write_text(" ".join(map(str, values)))
    try:
        pose = read_pose(path)
    except DatasetError as err:
        assert "pose.txt" in str(err)
    else:  # the file's camera-to-world matrix, inverted (rotation within the SO(3) tolerance)
        np.testing.assert_allclose(pose.inverse().matrix,
                                   np.array(values, float).reshape(4, 4), atol=2e-2)


@pytest.mark.parametrize("layout", ["collinear", "one point", "two"])
def test_degenerate_correspondences_give_no_pose_or_a_finite_one(layout):
    camera = Camera.pinhole(640, 480, 500.0)
    if layout == "collinear":
        points3d = np.column_stack([np.linspace(-1, 1, 20), np.zeros(20), np.full(20, 5.0)])
    elif layout == "one point":
        points3d = np.tile([0.1, 0.2, 4.0], (20, 1))
    else:
        points3d = np.array([[0.0, 0.0, 4.0], [1.0, 0.0, 4.0]])
    points2d = camera.project(points3d)
    result = estimate_pose(points2d, points3d, camera)
    assert result.inlier_mask.shape == (len(points3d),)
    if result.pose is None:
        assert not result.inlier_mask.any()
    else:  # a pose is only returned with inliers it reprojects within the error bound
        inliers = result.inlier_mask
        assert inliers.sum() >= 3
        cam = result.pose.transform(points3d[inliers])
        error = np.linalg.norm(camera.project(cam) - points2d[inliers], axis=1)
        assert np.all(cam[:, 2] > 0) and error.max() <= 8.0


@settings(max_examples=100, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(text_lines.map(" ".join),
                          st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3,
                                   max_size=5).map(lambda v: " ".join(map(str, v)))),
                max_size=14))
def test_inloc_alignment_parser_parses_or_fails_cleanly(tmp_path, lines):
    from pipeline.datasets.inloc import read_alignment

    path = tmp_path / "DUC_trans_000.txt"
    path.write_text("\n".join(lines), encoding="utf-8")
    try:
        matrix = read_alignment(path)
    except DatasetError as err:
        assert "DUC_trans_000.txt" in str(err)
    else:
        assert matrix.shape == (4, 4) and np.all(np.isfinite(matrix))


def test_inf_and_nan_in_inloc_xyzcut_become_holes(tmp_path):
    from scipy.io import savemat

    from pipeline.datasets.inloc import InLoc

    cutout = tmp_path / "database" / "cutouts" / "DUC1" / "000" / "DUC_cutout_000_0_0.jpg"
    cutout.parent.mkdir(parents=True)
    from PIL import Image

    Image.new("RGB", (8, 6)).save(cutout)
    xyz = np.ones((6, 8, 3))
    xyz[0, 0] = np.inf
    xyz[1, 1, 2] = -np.inf
    xyz[2, 2] = np.nan
    savemat(f"{cutout}.mat", {"XYZcut": xyz})
    align = tmp_path / "database" / "alignments" / "DUC1" / "transformations" / (
        "DUC_trans_000.txt")
    align.parent.mkdir(parents=True)
    align.write_text("\n" * 7 + "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (tmp_path / "query" / "iphone7").mkdir(parents=True)
    world = InLoc(tmp_path).database_xyz("DUC1/000/DUC_cutout_000_0_0.jpg")
    holes = ~np.isfinite(world).all(axis=2)
    assert holes.sum() == 3 and np.isnan(world[holes]).all()


def test_atomic_path_leaves_the_whole_file_or_nothing(tmp_path):
    """The one temporary-file-and-rename writer: a block that raises leaves no file and no
    temporary; the temporary keeps the target's extension; strays are cleaned up."""
    from core.atomic import atomic_path, atomic_write_text, clean_temporaries

    atomic_write_text(tmp_path / "a.txt", "héllo")
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "héllo"
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "b.h5") as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".h5"
        tmp.write_text("half")
        raise RuntimeError
    assert not (tmp_path / "b.h5").exists() and not list(tmp_path.glob(TEMPORARY_GLOB))
    (tmp_path / ".c.ply.x1.tmp.ply").write_text("stray")
    clean_temporaries(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
