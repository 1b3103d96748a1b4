"""The failure taxonomy: a hand-made run whose wrong poses are known twins, and its script."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from core.pose import Pose
from localizer.candidate import read_candidates, replace_candidates
from pipeline import taxonomy

ROOT = Path(__file__).resolve().parents[1]


def _make_wrong(run: Path, queries: dict[str, Pose]) -> None:
    """Give each query's first candidate the pose `queries[q]` and the most inliers."""
    with h5py.File(run / "candidates.h5", "r+") as h5:
        for query, pose in queries.items():
            first, *rest = read_candidates(h5, query)
            replace_candidates(h5, query, [dataclasses.replace(
                first, pose=pose, num_inliers=900, num_correspondences=910), *rest])


def test_a_hand_made_run_sorts_each_twin_into_its_class(tiny_run, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    unmapped = sorted(tiny_dataset.unmapped_queries)[0]
    mapped = [q for q in tiny_dataset.query_names() if q not in tiny_dataset.unmapped_queries]
    upstairs_q, turned_q, shifted_q = mapped[:3]
    truth = {q: tiny_dataset.query_pose(q) for q in (upstairs_q, turned_q, shifted_q)}
    up = truth[upstairs_q]
    upstairs = Pose.from_center(up.R, up.center + [0.0, 0.0, 3.6])  # the same view, a floor up
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # world_from_cam turned
    tq = truth[turned_q]
    turned = Pose.from_center((turn @ tq.R.T).T, tq.center + [1.5, -2.0, 0.0])
    sq = truth[shifted_q]
    shifted = Pose.from_center(sq.R, sq.center + [4.8, 0.0, 0.0])  # along a corridor
    _make_wrong(run, {upstairs_q: upstairs, turned_q: turned,
                                    shifted_q: shifted, unmapped: upstairs})

    out = tmp_path / "taxonomy"
    result = taxonomy.main(run, out)
    kinds = {f["query"]: f["kind"] for f in result["failures"]}
    assert kinds[upstairs_q] == "other_floor_twin"
    assert kinds[turned_q] == "rotational_twin"
    assert kinds[shifted_q] == "other"
    assert kinds[unmapped] == "unmapped"  # first: whatever its pose, no map sees it
    by_query = {f["query"]: f for f in result["failures"]}
    assert by_query[upstairs_q]["inliers"] == 900
    with h5py.File(run / "candidates.h5", "r") as h5:  # the best right candidate is named
        right = [c for c in read_candidates(h5, turned_q)[1:] if c.pose is not None
                 and np.linalg.norm(c.pose.center - tq.center) <= 1.0]
    if right:
        assert by_query[turned_q]["right_inliers"] == max(c.num_inliers for c in right)
    counts = result["counts"]
    assert sum(counts.values()) == result["num_wrong"] == len(result["failures"])
    assert result["num_wrong_mapped"] == result["num_wrong"] - counts["unmapped"]
    twins = counts["other_floor_twin"] + counts["rotational_twin"]
    assert result["twin_share_of_mapped_wrong"] == twins / result["num_wrong_mapped"]
    assert json.loads((out / "taxonomy.json").read_text())["counts"] == counts
    assert (out / "taxonomy_other_floor_twin.png").is_file()


def test_classify_against_the_definitions():
    truth = Pose.from_center(np.eye(3), np.array([2.0, 1.0, 1.5]))

    def at(offset, yaw=0.0):
        turn = Rotation.from_euler("z", yaw, degrees=True).as_matrix()
        return Pose.from_center((turn @ truth.R.T).T, truth.center + offset)

    assert taxonomy.classify(at([0, 0, 3.6]), truth, 50, False) == "other_floor_twin"
    assert taxonomy.classify(at([0.3, 0, -7.3]), truth, 50, False) == "other_floor_twin"
    assert taxonomy.classify(at([0, 0, 3.6], yaw=3.0), truth, 50, False) == "other"
    assert taxonomy.classify(at([0, 0, 2.0]), truth, 50, False) == "other"  # not a floor
    assert taxonomy.classify(at([3, 1, 0], yaw=-94.0), truth, 50, False) == "rotational_twin"
    assert taxonomy.classify(at([3, 1, 0], yaw=176.0), truth, 15, False) == "rotational_twin"
    assert taxonomy.classify(at([3, 1, 0], yaw=176.0), truth, 14, False) == "few_inliers"
    assert taxonomy.classify(at([3, 1, 0], yaw=45.0), truth, 14, False) == "few_inliers"
    assert taxonomy.classify(at([3, 1, 0], yaw=45.0), truth, 15, False) == "other"
    assert taxonomy.classify(at([0, 0, 3.6]), truth, 500, True) == "unmapped"


def test_the_script_prints_the_table_and_refuses_a_folder_that_is_no_run(tiny_run, tmp_path):
    script = ROOT / "scripts" / "failure_taxonomy.py"
    done = subprocess.run([sys.executable, str(script), str(tiny_run), "--out",
                           str(tmp_path / "t")], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / "t" / "taxonomy.json").read_text())
    assert f"| unmapped | {result['counts']['unmapped']} |" in done.stdout
    bad = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True,
                         text=True, check=False)
    assert bad.returncode == 1
    assert bad.stderr.startswith("failure_taxonomy: error: ") and "missing" in bad.stderr
