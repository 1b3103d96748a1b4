"""The end-to-end pipeline: rerank and gate with a model, parallel and distributed runs."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from core.pose import read_poses
from core.scripts import load_script
from localizer.candidate import read_candidates
from pipeline import localize
from pipeline.cli import main as cli
from pipeline.datasets import DatasetError

from .conftest import every_nth_database_image, with_database_of


@pytest.fixture(scope="module")
def trained_run(tiny_run, tiny_model):
    """The session's tiny run (shared, read only) and the model trained on it."""
    return tiny_run, tiny_model


def _candidates(run):
    with h5py.File(run / "candidates.h5", "r") as h5:
        return {q: read_candidates(h5, q) for q in h5}


def test_model_reranks_and_gates(tiny_building, trained_run, tmp_path):
    run, model = trained_run
    out = tmp_path / "gated"
    shutil.copytree(run, out)  # the rerun reuses the candidates and only adds the γ stage
    assert cli(["-q", "localize", str(tiny_building), "--out", str(out), "--model", str(model),
                "--gate", "0.3"]) == 0
    lines = [json.loads(line) for line in (out / "queries.jsonl").read_text().splitlines()]
    assert len(lines) == 16
    accepted = read_poses(out / "results.txt")
    every = read_poses(out / "results_all.txt")
    assert set(accepted) <= set(every)
    for entry in lines:
        gammas = [c["gamma"] for c in entry["candidates"]]
        assert all(0.0 <= g <= 1.0 and np.isfinite(g) for g in gammas)
        assert entry["accepted"] == (entry["gamma"] >= 0.3 and entry["chosen_rank"] is not None)
        assert (entry["query"] in accepted) == entry["accepted"]
        if entry["chosen_rank"] is not None:  # the chosen candidate has the highest γ
            assert entry["gamma"] == pytest.approx(max(gammas))
    metrics = json.loads((out / "metrics.json").read_text())
    assert "confidence" in metrics["accuracy"] and "confidence" in metrics["timing_s_per_query"]


def test_gate_arguments_are_checked(tiny_building, trained_run, tmp_path, capsys):
    run, model = trained_run
    assert cli(["localize", str(tiny_building), "--out", str(tmp_path), "--gate", "0.5"]) == 2
    assert "need --model" in capsys.readouterr().err
    assert cli(["localize", str(tiny_building), "--out", str(tmp_path), "--jobs", "0"]) == 2


def _same(a, b):
    assert sorted(a) == sorted(b)
    for q in a:
        for x, y in zip(a[q], b[q], strict=True):
            assert (x.db_name, x.num_matches, x.num_inliers, x.pose_std, x.projection) == (
                y.db_name, y.num_matches, y.num_inliers, y.pose_std, y.projection)
            assert (x.pose is None) == (y.pose is None)
            if x.pose is not None:
                np.testing.assert_array_equal(x.pose.matrix, y.pose.matrix)


@pytest.mark.slow
def test_jobs_2_gives_results_identical_to_serial(tiny_building, tiny_dataset, trained_run,
                                                  tmp_path):
    """Two processes: the queries' candidates (from the session run's database stages) are
    those of the serial run (whose pose stage estimates a query's candidates in two threads,
    each process's in one); the queries' features (in `jobs` threads, the serial run's one
    at a time) and the database's (of 24 images, in `jobs` threads) too."""
    from core.store import ShardedH5
    from localizer import extract_features

    run, _ = trained_run
    localize.main(tiny_building, with_database_of(run, tmp_path / "par"), jobs=2)
    _same(_candidates(run), _candidates(tmp_path / "par"))
    with ShardedH5(tmp_path / "par" / "features-sift-queries") as par, \
            ShardedH5(run / "features-sift-queries") as serial:
        assert sorted(par.names()) == sorted(serial.names())
        for name in serial.names():
            for key in ("keypoints", "descriptors"):
                np.testing.assert_array_equal(par[name][key][()], serial[name][key][()])
    some = every_nth_database_image(tiny_dataset, 5)
    extract_features.extract_database(some, tmp_path / "db", "sift", jobs=2)
    with ShardedH5(tmp_path / "db" / "features-sift-database") as par, \
            ShardedH5(run / "features-sift-database") as serial:
        assert sorted(par.names()) == sorted(some.database_names())
        for name in some.database_names():
            for key in ("keypoints", "descriptors", "points3d"):
                np.testing.assert_array_equal(par[name][key][()], serial[name][key][()])


@pytest.mark.slow
def test_dask_local_cluster_gives_results_identical_to_serial(tiny_building, trained_run,
                                                              tmp_path):
    from dask.distributed import LocalCluster

    run, _ = trained_run
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        localize.main(tiny_building, with_database_of(run, tmp_path / "dask"),
                      dask_scheduler=cluster.scheduler_address)
    _same(_candidates(run), _candidates(tmp_path / "dask"))


def test_a_folder_of_query_images_without_ground_truth(tiny_building, tiny_dataset, trained_run,
                                                       tmp_path, caplog):
    import shutil

    from PIL import Image

    run, model = trained_run
    folder = tmp_path / "photos"
    folder.mkdir()
    names = tiny_dataset.query_names()[:2]
    for name in names:
        shutil.copy(tiny_building / "queries" / "images" / name, folder / name)
    camera = tiny_dataset.query_camera(names[0])
    (folder / "queries_with_intrinsics.txt").write_text(camera.to_line(names[0]) + "\n")
    # the second image has only an EXIF focal length (35 mm equivalent)
    image = Image.open(folder / names[1])
    exif = image.getexif()
    exif.get_ifd(0x8769)[41989] = 30
    image.save(folder / names[1], exif=exif)
    out = with_database_of(run, tmp_path / "out")
    assert cli(["localize", str(tiny_building), "--out", str(out), "--queries", str(folder),
                "--model", str(model)]) == 0
    assert "EXIF focal length" in caplog.text
    assert not (out / "metrics.json").exists()  # no ground truth, no metrics
    lines = [json.loads(line) for line in (out / "queries.jsonl").read_text().splitlines()]
    assert [entry["query"] for entry in lines] == sorted(names)
    Image.new("RGB", (32, 24)).save(folder / "extra.png")  # no intrinsics, no EXIF
    with pytest.raises(DatasetError, match="extra.png: no intrinsics"):
        localize.main(tiny_building, tmp_path / "o2", queries=folder)


def test_reproduce_paper_starts_a_conf_from_the_runs_an_earlier_conf_made(tmp_path):
    """The second conf's main run, and a generalization row both confs have (`fast` on the
    main building), start from the first conf's generalization runs of the same dataset and
    conf; nothing else is copied, nor a run that exists or an earlier one that does not."""
    reused_runs = load_script("reproduce_paper").reused_runs
    main, other, first, second = (tmp_path / "b0", tmp_path / "b1", tmp_path / "out",
                                  tmp_path / "out" / "conf_inloc")
    made = {(str(main), "inloc"): first / "generalization" / "inloc-localizer" / "run",
            (str(main), "fast"): first / "generalization" / "fast-localizer" / "run",
            (str(other), "default"): first / "generalization" / "seed1" / "run"}
    for run in made.values():
        run.mkdir(parents=True)
    generalize = [("seed1", other, "inloc"), ("fast-localizer", main, "fast"),
                  ("default-localizer", main, "default")]
    assert reused_runs(made, second, main, "inloc", generalize) == [
        (made[(str(main), "inloc")], second / "run"),
        (made[(str(main), "fast")], second / "generalization" / "fast-localizer" / "run")]
    (second / "run").mkdir(parents=True)
    shutil.rmtree(made[(str(main), "fast")])
    assert reused_runs(made, second, main, "inloc", generalize) == []
