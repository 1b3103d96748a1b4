"""The `trustloc` command line: exit codes and messages."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from core.pose import read_poses
from pipeline.cli import main


def test_dataset_synthetic_writes_a_dataset(tiny_building_v2):
    """The session's version-2 building is made by `trustloc dataset synthetic`."""
    info = json.loads((tiny_building_v2 / "dataset.json").read_text())
    assert (info["size"], info["seed"], info["generator_version"]) == ("tiny", 7, "2")


def test_busy_output_folder_is_a_data_error(tmp_path, capsys):
    (tmp_path / "x.txt").write_text("keep")
    code = main(["dataset", "synthetic", str(tmp_path), "--size", "tiny"])
    assert code == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "x.txt").read_text() == "keep"


def test_unknown_size_lists_the_valid_ones():
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "dataset", "synthetic",
                             "/tmp/never", "--size", "huge"], capture_output=True, text=True)
    assert result.returncode == 2
    assert "tiny" in result.stderr and "large" in result.stderr


def test_unknown_gl_platform_is_named():
    from verification.render import RenderError, import_pyrender

    with pytest.raises(RenderError, match="osmesa, egl"):
        import_pyrender("vulkan")


def test_missing_osmesa_names_the_debian_package():
    """Simulate a machine without libOSMesa: the error says what to install."""
    code = """
import ctypes
original = ctypes.CDLL.__init__
def refuse(self, name, *args, **kwargs):
    if name and "OSMesa" in str(name):
        raise OSError(f"{name}: cannot open shared object file")
    original(self, name, *args, **kwargs)
ctypes.CDLL.__init__ = refuse
from verification.render import import_pyrender
import_pyrender("osmesa")
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode != 0
    assert "RenderError" in result.stderr and "apt-get install libosmesa6" in result.stderr


def test_localize_writes_results_and_metrics(tiny_run):
    from core.pose import read_poses

    run = tiny_run
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["num_queries"] == 16
    assert set(metrics["accuracy"]) == {"oracle", "inliers"}
    oracle, inliers = metrics["accuracy"]["oracle"], metrics["accuracy"]["inliers"]
    assert all(oracle[k] >= inliers[k] for k in oracle)  # the oracle bounds any choice
    assert oracle["1.0m_10deg"] > 0.3  # tiny is tiny, but most mapped queries have a view
    assert set(metrics["timing_s_per_query"]) == {"features", "retrieval", "rerank",
                                                      "matching", "pnp", "projection"}
    results = read_poses(run / "results_inliers.txt")
    assert 0 < len(results) <= 16


def test_localize_bad_arguments(tiny_building, tmp_path, capsys):
    assert main(["localize", str(tiny_building), "--out", str(tmp_path), "--top-k", "0"]) == 2
    assert main(["localize", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 1
    assert "dataset folder does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_runs_end_to_end_on_tiny(tiny_building, tiny_run, tmp_path, capsys):
    import shutil

    from pipeline import demo

    # the session's tiny building (seed 7) and its run: the demo reuses both, adding PV
    shutil.copytree(tiny_building, tmp_path / "synthetic_tiny_seed7")
    shutil.copytree(tiny_run, tmp_path / "run")
    metrics = demo.main(tmp_path, size="tiny", seed=7)
    text = capsys.readouterr().out
    assert "oracle" in text and "PR-AUC" in text and "accuracy with PV" in text
    assert (tmp_path / "report.md").is_file() and (tmp_path / "run" / "metrics.json").is_file()
    assert metrics["localization"]["num_queries"] == 16
    # what `localize --model` gives: the gated final poses of every query, and the site of
    # the held-out ones (4 of 16)
    records = [json.loads(line) for line in
               (tmp_path / "run" / "queries.jsonl").read_text().splitlines()]
    accepted = {r["query"] for r in records if r["accepted"]}
    assert len(records) == 16
    assert set(read_poses(tmp_path / "run" / "results.txt")) == accepted
    assert len(read_poses(tmp_path / "run" / "results_all.txt")) == sum(
        r["chosen_rank"] is not None for r in records)
    assert str(tmp_path / "site" / "index.html") in text
    assert len(list((tmp_path / "site" / "q").glob("*.html"))) == 4
    gate = metrics["gate"]  # the gate's precision is printed with its counts and interval
    low, high = gate["precision_interval"]  # (2 of the 4 held-out queries accepted)
    assert (f"({gate['correct']} of {gate['accepted']}; 95% interval "
            f"{100 * low:.0f}–{100 * high:.0f}%)") in text


def test_every_option_and_positional_has_a_help_line():
    """Each subcommand says what it writes; every argument says what it is; --format lists
    the formats; --kind's, --gate-method's and --pv-conf's choices (written out so that the
    parser imports no scikit-learn or pyrender) are the confidence and verification modules'."""
    import argparse

    from confidence.compare import GATE_METHODS, MODEL_KINDS
    from pipeline.cli import build_parser
    from verification.verify import confs as pv_confs

    def subparsers(parser):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield name, sub
                    yield from subparsers(sub)

    seen = set()
    for name, sub in subparsers(build_parser()):
        seen.add(name)
        if name != "dataset":
            assert "Writes" in (sub.description or ""), name
        for action in sub._actions:
            if isinstance(action, argparse._SubParsersAction):
                continue
            assert action.help, (name, action.dest)
            if action.dest == "format":
                assert "colmap" in sub.format_help() and action.choices
            if action.dest == "kind" and name == "train":
                assert tuple(action.choices) == MODEL_KINDS, name
            if action.dest == "gate_method":
                assert tuple(action.choices) == GATE_METHODS, name
            if action.dest == "pv_conf":
                assert list(action.choices) == list(pv_confs), name
    assert {"dataset", "synthetic", "localize", "train", "evaluate", "benchmark",
            "demo"} <= seen
