"""Sequence mode: RGB-D odometry on rendered frames, the pose graph, `trustloc track`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.pose import Pose, pose_error
from localizer.odometry import Edge, Frame, RGBDOdometry
from pipeline import posegraph, track
from pipeline.cli import main as cli

from .conftest import SEVEN_SCENES, with_database_of


def _turned(pose: Pose, offset, yaw_deg: float) -> Pose:
    turn = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    return Pose(turn @ pose.R, turn @ pose.t + np.asarray(offset, float))


def test_odometry_on_consecutive_rendered_frames(tiny_dataset, mesh_renderer):
    """Consecutive renders (10 cm and 3° apart) with their depth: the odometry's motion is
    the true one; a blank frame breaks the chain instead of failing."""
    camera = tiny_dataset.query_camera(tiny_dataset.query_names()[0])
    odometry = RGBDOdometry()
    checked = 0
    for name in tiny_dataset.database_names()[::30]:
        first = tiny_dataset.database_pose(name)
        second = _turned(first, [0.06, 0.0, -0.08], 3.0)
        frames = [Frame(color, camera, depth) for color, depth in
                  (mesh_renderer.render(camera, p) for p in (first, second))]
        edge = odometry(*frames)
        if edge.inliers < 100:  # a view of a bare wall: too little texture to test on
            continue
        t_err, r_err = pose_error(edge.relative, second * first.inverse())
        assert t_err < 0.01 and r_err < 0.3, (name, t_err, r_err)
        checked += 1
    assert checked >= 3
    blank = Frame(np.full((camera.height, camera.width, 3), 128, np.uint8), camera,
                  np.ones((camera.height, camera.width)))
    edge = odometry(frames[1], blank)
    assert not edge.ok and edge.relative is None and "inliers" in edge.reason


def _walk(n: int = 30) -> list[Pose]:
    """A camera walking 10 cm a frame and turning 2° a frame (cam_from_world poses)."""
    poses = []
    for i in range(n):
        rotation = Rotation.from_euler("y", 2 * i, degrees=True).as_matrix()
        poses.append(Pose.from_center(rotation, np.array([0.1 * i, 0.0, 0.02 * i])))
    return poses


def _edges(poses: list[Pose], noise: float = 0.0, seed: int = 0) -> list[Edge]:
    rng = np.random.default_rng(seed)
    edges = []
    for a, b in zip(poses, poses[1:], strict=False):
        relative = b * a.inverse()
        if noise:
            relative = Pose(Rotation.from_rotvec(rng.normal(0, noise / 10, 3)).as_matrix()
                            @ relative.R, relative.t + rng.normal(0, noise, 3))
        edges.append(Edge(relative, 100, 200))
    return edges


def _errors(estimates, truth):
    return [pose_error(e, t)[0] for e, t in zip(estimates, truth, strict=True)]


def test_pose_graph_with_perfect_fixes_returns_them():
    truth = _walk()
    edges = _edges(truth)
    every = posegraph.fuse(edges, {i: posegraph.Fix(p) for i, p in enumerate(truth)})
    assert max(_errors(every, truth)) < 1e-6
    one = posegraph.fuse(edges, {7: posegraph.Fix(truth[7])})  # exact odometry carries it
    assert max(_errors(one, truth)) < 1e-6


def _wrong(pose: Pose, offset: float = 1.0) -> track.FrameFix:
    """A fix `offset` metres off, at γ 0.2 (the gate rejects it), on 80 inliers."""
    return track.FrameFix(Pose.from_center(pose.R, pose.center + [offset, 0, 0]), 0.2, False,
                          80)


def test_one_wrong_fix_with_low_gamma_does_not_pull_the_trajectory():
    """A segment (after a broken edge) with two fixes: one 1 m off at γ 0.2, one right at
    γ 0.9. With the γ-gated fixes the segment is where the truth is; with every fix it is
    pulled towards the wrong one (two priors of equal weight disagree); by inlier count (80
    against the threshold 100) the wrong one is left out too."""
    truth = _walk(20)
    edges = _edges(truth, noise=0.002)
    edges[9] = Edge(None, 5, 30, "broken")
    fixes = [track.FrameFix(None, 0.0, False, 0) for _ in truth]
    for i in (2, 18):
        fixes[i] = track.FrameFix(truth[i], 0.9, True, 120)
    fixes[12] = _wrong(truth[12])
    gamma = _errors(posegraph.fuse(edges, track.select_fixes(fixes, "gamma", 100)), truth)
    every = _errors(posegraph.fuse(edges, track.select_fixes(fixes, "all", 100)), truth)
    by_inliers = _errors(posegraph.fuse(edges, track.select_fixes(fixes, "inliers", 100)),
                         truth)
    assert max(gamma[10:]) < 0.03 and max(by_inliers[10:]) < 0.03
    assert min(every[10:]) > 0.2


def test_a_wrong_fix_among_many_right_ones_is_outvoted_even_when_used():
    """The fixes' Cauchy kernel: one fix 1 m off among 29 right ones moves the fused
    trajectory by centimetres even with --fixes all."""
    truth = _walk()
    edges = _edges(truth, noise=0.005)
    fixes = [track.FrameFix(p, 0.9, True, 120) for p in truth]
    fixes[15] = _wrong(truth[15])
    every = _errors(posegraph.fuse(edges, track.select_fixes(fixes, "all", 100)), truth)
    assert max(every) < 0.03


def _shifted(pose: Pose, metres: float) -> Pose:
    return Pose.from_center(pose.R, pose.center + [metres, 0.0, 0.0])


def test_the_solver_starts_from_the_fix_most_fixes_agree_with():
    """Two wrong fixes that agree with each other (5 m off) come first in the walk, then 13
    right ones, all of weight 1: started from the first fix (the heaviest, ties to the
    earliest), the Cauchy kernel would keep the wrong pair and discount the rest; the
    consensus start places the walk where the right fixes say."""
    truth = _walk(30)
    edges = _edges(truth, noise=0.002)
    fixes = {i: posegraph.Fix(_shifted(truth[i], 5.0)) for i in (0, 1)}
    fixes.update({i: posegraph.Fix(truth[i]) for i in range(4, 30, 2)})
    joined = posegraph.links(edges)
    assert posegraph.consensus_anchor(joined, list(range(30)), fixes) == 4
    assert max(_errors(posegraph.fuse(edges, fixes), truth)) < 0.03


# shifts of the fixes whose differences stay 0.7 m or more from AGREE_M (1 m), so that
# rounding cannot tip a fix in or out of agreement
SHIFTS = (0.0, 0.3, 2.5, 4.2, -2.0)


def test_of_two_starts_the_solution_of_lower_cost_is_kept(monkeypatch):
    """Whatever the consensus proposes, the heaviest fix is tried too and the solution of
    the lower robust cost wins: with the consensus made to propose one of two wrong fixes
    (5 m off, weight 0.5) among 13 right ones, the fused walk is still the right one."""
    truth = _walk(30)
    edges = _edges(truth, noise=0.002)
    fixes = {i: posegraph.Fix(truth[i]) for i in range(0, 26, 2)}
    fixes.update({i: posegraph.Fix(_shifted(truth[i], 5.0), 0.5) for i in (27, 28)})
    monkeypatch.setattr(posegraph, "consensus_anchor", lambda joined, frames, fixes: 27)
    assert posegraph.starts(posegraph.links(edges), list(range(30)), fixes) == [0, 27]
    assert max(_errors(posegraph.fuse(edges, fixes), truth)) < 0.03
    monkeypatch.setattr(posegraph, "starts", lambda joined, frames, fixes: [27])
    assert min(_errors(posegraph.fuse(edges, fixes), truth)) > 4.0  # that start alone


def _brute_force_anchor(joined, frames, fixes) -> int:
    """The consensus start by its definition: chain the segment from each fix, count."""
    def score(b):
        placed = posegraph.chain(joined, frames, b, fixes[b].pose)
        return sum(f.weight for i, f in fixes.items()
                   if np.linalg.norm(placed[i].center - f.pose.center) < posegraph.AGREE_M)

    return min(sorted(fixes), key=lambda b: (-score(b), -fixes[b].weight, b))


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 25),
       st.lists(st.tuples(st.integers(0, 24), st.sampled_from(SHIFTS),
                          st.sampled_from([0.2, 0.5, 1.0])), min_size=1, max_size=12),
       st.integers(0, 2**16))
def test_consensus_anchor_against_brute_force(n, fix_specs, seed):
    """On random noisy walks with fixes shifted by up to 4 m and weights that tie, the
    vectorised placements pick the fix that chaining from each one in turn picks."""
    truth = _walk(n)
    joined = posegraph.links(_edges(truth, noise=0.01, seed=seed))
    fixes = {i % n: posegraph.Fix(_shifted(truth[i % n], shift), weight)
             for i, shift, weight in fix_specs}
    frames = list(range(n))
    assert posegraph.consensus_anchor(joined, frames, fixes) == _brute_force_anchor(
        joined, frames, fixes)


def test_weighted_fixes_outvote_a_few_confident_wrong_ones():
    """Two consecutive wrong fixes (5 m off, γ 0.9) are the only ones the gate accepts in a
    segment whose other fixes are right but below γ0 (γ 0.4); a second segment holds wrong
    fixes alone, all rejected. `gamma` (the accepted fixes alone) carries the first
    segment 5 m off; `weighted` keeps the rejected fixes at their γ, places the first
    segment where they say and leaves the second unplaced (`all` places it 8 m off)."""
    truth = _walk(40)
    edges = _edges(truth, noise=0.002)
    edges[29] = Edge(None, 5, 30, "broken")
    fixes = [track.FrameFix(None, 0.0, False, 0) for _ in truth]
    for i in range(0, 26, 2):
        fixes[i] = track.FrameFix(truth[i], 0.4, False, 60)
    for i in (26, 27):
        fixes[i] = track.FrameFix(_shifted(truth[i], 5.0), 0.9, True, 120)
    for i in range(30, 40, 2):
        fixes[i] = track.FrameFix(_shifted(truth[i], 8.0), 0.1, False, 40)
    groups = posegraph.segments(edges)
    fused = {mode: posegraph.fuse(edges, track.select_fixes(fixes, mode, 100, groups))
             for mode in ("gamma", "weighted", "all")}
    fused["mixture"], right = posegraph.fuse_mixture(
        edges, track.select_fixes(fixes, "mixture", 100, groups))
    assert max(_errors(fused["weighted"][:30], truth[:30])) < 0.05
    assert max(_errors(fused["mixture"][:30], truth[:30])) < 0.05
    assert min(_errors(fused["gamma"][:30], truth[:30])) > 4.0
    assert all(p is None for mode in ("gamma", "weighted", "mixture") for p in fused[mode][30:])
    assert min(_errors(fused["all"][30:], truth[30:])) > 7.0
    # the mixture's verdict on each fix: the right ones right, the confident wrong ones wrong
    assert sorted(right) == [*range(0, 26, 2), 26, 27]
    assert min(right[i] for i in range(0, 26, 2)) > 0.8 and max(right[26], right[27]) < 1e-3
    for mode in ("weighted", "mixture"):
        with pytest.raises(ValueError, match="segments"):
            track.select_fixes(fixes, mode, 100)


def _jittered(poses: list[Pose], metres: float, seed: int) -> list[Pose]:
    rng = np.random.default_rng(seed)
    return [Pose.from_center(p.R, p.center + rng.normal(0, metres, 3)) for p in poses]


def test_mixture_counts_right_fixes_at_low_gamma_in_full():
    """A drifting walk (2 cm of odometry noise a frame) whose fixes are all right (2 cm of
    noise), two accepted at γ 0.9 and the rest rejected at γ 0.3: the mixture finds them
    all likely right (a right fix's density near the trajectory is ten times the flat one
    of a wrong fix, so γ 0.3 becomes more than 0.8) and fuses them as well as every fix
    does, well below the drift `gamma` keeps between its two fixes; `weighted` counts them
    γ² as much."""
    truth = _walk(60)
    edges = _edges(truth, noise=0.02, seed=3)
    seen = _jittered(truth, 0.02, seed=4)
    fixes = [track.FrameFix(p, 0.9 if i in (0, 59) else 0.3, i in (0, 59), 100)
             for i, p in enumerate(seen)]
    groups = posegraph.segments(edges)
    mixture, right = posegraph.fuse_mixture(
        edges, track.select_fixes(fixes, "mixture", 100, groups))
    assert min(right.values()) > 0.8 and len(right) == 60
    rmse = {mode: float(np.sqrt(np.mean(np.square(_errors(poses, truth)))))
            for mode, poses in (("mixture", mixture), *(
                (m, posegraph.fuse(edges, track.select_fixes(fixes, m, 100, groups)))
                for m in ("all", "gamma", "weighted")))}
    assert rmse["mixture"] < 1.1 * rmse["all"], rmse
    assert rmse["mixture"] < 0.75 * rmse["gamma"], rmse
    assert rmse["mixture"] < rmse["weighted"], rmse


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 60.0), st.floats(1e-4, 1 - 1e-4)), min_size=1,
                max_size=8), st.sampled_from([0.25, 0.5, 1.0]))
def test_mixture_posteriors_and_cost_against_bayes(specs, wrong_m):
    """Each fix's probability of being right is Bayes' rule on its two densities (the
    Cauchy kernel's 1 / √(1 + d²) in its squared distance d² times the envelope's
    exp(−d² / 2D²), a flat one of that value at the distance a fix is wrong, D² = 100 at
    1 m), and the cost is minus the log of their γ-weighted sum, computed here the long
    way."""
    squared, gamma = (np.array(v, float) for v in zip(*specs, strict=True))
    wrong_squared = (wrong_m / 0.1) ** 2  # the fix σ, 0.1 m
    assert posegraph.wrong_squared(wrong_m) == pytest.approx(wrong_squared)
    right = gamma / np.sqrt(1 + squared) * np.exp(-squared / (2 * wrong_squared))
    wrong = (1 - gamma) / np.sqrt(1 + wrong_squared) * np.exp(-0.5)
    np.testing.assert_allclose(posegraph.mixture_posteriors(squared, gamma, wrong_squared),
                               right / (right + wrong), rtol=1e-9, atol=1e-12)
    assert posegraph.mixture_cost(squared, gamma, wrong_squared) == pytest.approx(
        -np.sum(np.log(right + wrong)), rel=1e-9)
    if wrong_m == 1.0:  # the default
        np.testing.assert_allclose(posegraph.mixture_posteriors(squared, gamma),
                                   right / (right + wrong), rtol=1e-9, atol=1e-12)


def test_mixture_deems_a_fix_wrong_beyond_the_threshold_gamma_was_trained_at():
    """One fix 0.75 m off at γ 0.9 among right ones: likely right within a 1 m model's
    threshold, wrong beyond a 0.25 m one's, where it pulls the walk less (the Cauchy kernel
    already discounts it to millimetres either way)."""
    truth = _walk(30)
    edges = _edges(truth, noise=0.002, seed=5)
    fixes = {i: posegraph.Fix(truth[i], 0.9) for i in range(0, 30, 5)}
    fixes[12] = posegraph.Fix(_shifted(truth[12], 0.75), 0.9)
    wide, wide_right = posegraph.fuse_mixture(edges, fixes, wrong_m=1.0)
    narrow, narrow_right = posegraph.fuse_mixture(edges, fixes, wrong_m=0.25)
    assert wide_right[12] > 0.9 and narrow_right[12] < 0.1
    assert _errors(narrow, truth)[12] < _errors(wide, truth)[12] < 0.02


def test_mixture_ends_where_its_probabilities_and_poses_agree():
    """EM's fixed point: the probabilities it reports are those of its own residuals (a fix
    5 m off at γ 0.95 among right ones at γ 0.5 ends with none), and it is a stationary
    point of the mixture's likelihood: moving the whole walk (which leaves the odometry's
    cost as it is) does not lower the fixes' cost to first order (a 5 cm move gives a slope
    of ~30 a metre; an M step weighting a fix by its weight squared, 1.8, one without the
    envelope's weight, 0.3)."""
    truth = _walk(30)
    edges = _edges(truth, noise=0.005, seed=1)
    seen = _jittered(truth, 0.03, seed=2)
    fixes = {i: posegraph.Fix(seen[i], 0.5) for i in range(0, 30, 3)}
    fixes[16] = posegraph.Fix(_shifted(truth[16], 5.0), 0.95)
    fixes[22] = posegraph.Fix(_shifted(truth[22], 0.4), 0.5)  # neither clearly right nor wrong
    fused, right = posegraph.fuse_mixture(edges, fixes)
    assert right[16] < 1e-4 and min(q for i, q in right.items() if i != 16) > 0.5
    ids = sorted(fixes)

    def squared(poses):
        return np.array([pose_error(poses[i], fixes[i].pose)[0] ** 2
                         / posegraph.FIX_SIGMA_T ** 2 for i in ids])

    gamma = np.array([fixes[i].weight for i in ids])
    np.testing.assert_allclose([right[i] for i in ids],
                               posegraph.mixture_posteriors(squared(fused), gamma), atol=0.05)

    def moved(shift):
        return posegraph.mixture_cost(squared([Pose.from_center(p.R, p.center + shift)
                                               for p in fused]), gamma)

    slope = [(moved(1e-3 * e) - moved(-1e-3 * e)) / 2e-3 for e in np.eye(3)]
    assert np.max(np.abs(slope)) < 0.05, slope


def test_a_broken_odometry_edge_splits_the_sequence():
    truth = _walk(20)
    edges = _edges(truth)
    edges[9] = Edge(None, 3, 40, "3 inliers of 40 matches (under 30)")
    assert posegraph.segments(edges) == [list(range(0, 10)), list(range(10, 20))]
    fused = posegraph.fuse(edges, {2: posegraph.Fix(truth[2])})  # fixes in the first only
    assert all(p is not None for p in fused[:10]) and all(p is None for p in fused[10:])
    metrics = track.trajectory_metrics(fused, truth)
    assert metrics["placed"] == 0.5 and metrics["ate_rmse_m"] < 1e-6
    assert metrics["within_1.0m_10deg"] == 0.5
    fixes = [track.FrameFix(p, 0.9, i in (4, 12), 100) for i, p in enumerate(truth)]
    alone = track.odometry_alone(edges, fixes)  # chained from each segment's first fix
    placed = [4 <= i < 10 or i >= 12 for i in range(20)]
    assert [p is not None for p in alone] == placed
    assert max(e for e, p in zip(_errors(alone, truth), placed, strict=True) if p) < 1e-6


def test_a_bridge_over_one_bad_frame_keeps_the_walk_in_one_segment():
    """Frame 10 is bad (both its edges failed); the bridge from frame 9 to 11 joins the
    frames around it, so one fix places every frame but 10 (a segment of its own), exactly
    with exact odometry, and odometry alone chains across the bridge too."""
    truth = _walk(20)
    edges = _edges(truth)
    edges[9] = edges[10] = Edge(None, 4, 20, "blurred")
    bridges = {9: Edge(truth[11] * truth[9].inverse(), 90, 150)}
    assert posegraph.segments(edges, bridges) == [[*range(10), *range(11, 20)], [10]]
    assert posegraph.segments(edges) == [list(range(10)), [10], list(range(11, 20))]
    fused = posegraph.fuse(edges, {2: posegraph.Fix(truth[2])}, bridges)
    assert [p is None for p in fused] == [i == 10 for i in range(20)]
    errors = _errors([p or truth[10] for p in fused], truth)
    assert max(errors) < 1e-6
    fixes = [track.FrameFix(p, 0.9, i == 4, 100) for i, p in enumerate(truth)]
    alone = track.odometry_alone(edges, fixes, bridges)
    assert [p is not None for p in alone] == [i >= 4 and i != 10 for i in range(20)]
    assert max(e for e, p in zip(_errors([p or truth[0] for p in alone], truth), alone,
                                 strict=True) if p is not None) < 1e-6


def test_bench_track_compares_on_common_frames_and_on_each_fusions_own():
    """scripts/bench_track.py's comparisons: every fix places 100 frames (the last 40 two
    metres off), γ only the first 60 (0.05 m off, where every fix is 0.1 m off): on the
    frames both place γ is half every fix's ATE; over each one's own frames (evo's reading)
    it is 0.05 against every fix's RMSE over all 100; the intervals hold the point. The
    mixture (as every fix here) is compared with γ on the frames both place: 0.05 m worse."""
    from core.scripts import load_script

    module = load_script("bench_track")
    every = [[0.1, 1.0]] * 60 + [[2.0, 5.0]] * 40
    gamma = [[0.05, 1.0]] * 60 + [None] * 40
    errors = {"localization": every, "fusion_all": every, "fusion_inliers": every,
              "fusion_gamma": gamma, "fusion_weighted": every, "fusion_mixture": every}
    paired = module.comparisons(errors)
    value, low, high = paired["gamma_vs_all_ate_reduction"]
    assert value == pytest.approx(0.5) and low <= value <= high
    every_ate = np.sqrt((60 * 0.1 ** 2 + 40 * 2.0 ** 2) / 100)
    value, low, high = paired["gamma_vs_all_ate_reduction_own_frames"]
    assert value == pytest.approx(1 - 0.05 / every_ate) and low <= value <= high
    assert paired["weighted_vs_all_ate_reduction_own_frames"][0] == pytest.approx(0.0)
    assert paired["gamma_minus_localization_within_1m"][0] == pytest.approx(0.0)
    assert paired["mixture_minus_gamma_ate_m"][0] == pytest.approx(0.05)
    assert "gamma_minus_gamma_ate_m" not in paired


def test_trajectory_reads_back_in_evo_with_the_same_ate(tmp_path):
    """TUM output as evo reads it, and evo's APE (translation, no alignment) equals ours."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    truth = _walk(12)
    estimate = [Pose.from_center(p.R, p.center + [0.05 * (i % 3), 0.0, 0.01]) if i != 4
                else None for i, p in enumerate(truth)]
    track.write_trajectory(tmp_path / "est.txt", estimate)
    track.write_trajectory(tmp_path / "gt.txt", truth)
    est = file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    gt = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
    placed = [p for p in estimate if p is not None]
    np.testing.assert_allclose(est.positions_xyz, [p.center for p in placed], atol=1e-6)
    np.testing.assert_allclose(est.timestamps, [i for i in range(12) if i != 4])
    gt, est = sync.associate_trajectories(gt, est)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    ours = track.trajectory_metrics(estimate, truth)["ate_rmse_m"]
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(ours, rel=1e-6)


needs_shared = pytest.mark.skipif(not SEVEN_SCENES.is_dir(),
                                  reason="../shared/data/7scenes_redkitchen_0-499 is absent")


@needs_shared
@pytest.mark.slow
def test_track_on_real_kitchen_frames(tiny_model, tmp_path):
    """`trustloc track` on 5 consecutive 7-Scenes frames against every tenth database frame:
    every odometry edge works, the outputs are written, and the fused trajectory is
    placed and close to the truth."""
    split = tmp_path / "kitchen"
    split.mkdir()
    db, frames = list(range(0, 250, 10)), list(range(250, 255))
    for f in db + frames:
        for path in SEVEN_SCENES.glob(f"frame-{f:06d}.*"):
            (split / path.name).symlink_to(path)
    (split / "database.txt").write_text("".join(f"frame-{f:06d}\n" for f in db))
    (split / "queries.txt").write_text("".join(f"frame-{f:06d}\n" for f in frames))
    run = tmp_path / "run"
    assert cli(["-q", "track", str(split), "--out", str(run), "--model", str(tiny_model),
                "--fixes", "all"]) == 0
    lines = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    assert len(lines) == 5 and all(r["odometry_inliers"] >= 30 for r in lines[1:])
    metrics = json.loads((run / "track_metrics.json").read_text())
    assert metrics["segments"] == 1 and metrics["fusion_all"]["placed"] == 1.0
    assert metrics["fusion_all"]["ate_rmse_m"] < 0.25
    assert len((run / "trajectory.txt").read_text().splitlines()) == 5
    assert len((run / "results_track.txt").read_text().splitlines()) == 5
    assert (run / "trajectory.png").stat().st_size > 0


def test_track_on_a_synthetic_walk(tiny_walk, tiny_run, tiny_model, tmp_path):
    """`trustloc track` on the tiny building's walk (its database stages from the session's
    run, the same bytes): the floor change breaks the odometry (the building has no stairs);
    the wing's wrong fixes have a low γ and are not used, while the fusion with every fix is
    pulled by them; an odometry edge that holds has the true relative motion."""
    run = with_database_of(tiny_run, tmp_path / "run")
    assert cli(["-q", "track", str(tiny_walk), "--out", str(run), "--model", str(tiny_model),
                "--fixes", "gamma"]) == 0
    info = json.loads((tiny_walk / "dataset.json").read_text())["queries"]
    frames = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    legs = [info[f["frame"]]["leg"] for f in frames]
    first_upstairs = legs.index(1)
    from localizer.odometry import confs  # the cut to the other floor breaks the walk

    assert (frames[first_upstairs]["odometry_inliers"] or 0) < confs["default"]["min_inliers"]
    assert all(f["fix_used"] == f["accepted"] for f in frames)
    wing = [f for f in frames if not info[f["frame"]]["mapped"]]
    assert len(wing) >= 10 and not any(f["accepted"] for f in wing)
    metrics = json.loads((run / "track_metrics.json").read_text())
    assert metrics["segments"] >= 2
    assert metrics["mixture_wrong_m"] == 1.0  # the tiny model's threshold
    assert metrics["fusion_gamma"]["ate_rmse_m"] < metrics["fusion_all"]["ate_rmse_m"] / 1.5
    data = track.open_dataset(tiny_walk)
    names = data.query_names()
    edges = [json.loads(line) for line in (run / "odometry.jsonl").read_text().splitlines()[1:]]
    assert [(e["from"], e["to"]) for e in edges] == [(i, i + 1) for i in range(len(names) - 1)]
    errors = [pose_error(Pose.from_qt(e["qvec"], e["tvec"]),
                         data.query_pose(names[e["to"]]) * data.query_pose(names[e["from"]]
                                                                           ).inverse())
              for e in edges if e["qvec"] is not None]
    assert len(errors) > len(edges) / 2
    assert np.median([t for t, _ in errors]) < 0.03 and np.median([r for _, r in errors]) < 1.0

    # the mixture's fusion (the default), on the same run's caches: each fix used with its
    # probability
    assert cli(["-q", "track", str(tiny_walk), "--out", str(run), "--model", str(tiny_model)]
               ) == 0
    mixed = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    used = [f for f in mixed if f["fix_used"]]
    assert len(used) > sum(f["accepted"] for f in mixed)  # rejected fixes of gated segments
    assert all(0.0 <= f["fix_right"] <= 1.0 for f in used)
    assert all(f["fix_right"] is None for f in mixed if not f["fix_used"])
    assert not any(f["fix_used"] for f in mixed if not info[f["frame"]]["mapped"])

    # the same walk gated by a gate model of the same features: the fixes follow its γ and γ0
    from confidence.model import load_model

    ranker, gate = tmp_path / "ranker.json", tmp_path / "gate.json"
    assert cli(["-q", "train", str(tiny_run), "--out", str(ranker), "--gate-out", str(gate),
                "--features", "full", "--threshold", "0.5", "10"]) == 0
    assert load_model(ranker).features_ == load_model(tiny_model).features_
    assert cli(["-q", "track", str(tiny_walk), "--out", str(run), "--model", str(ranker),
                "--gate-model", str(gate), "--target-precision", "0.9"]) == 0
    gamma0 = load_model(gate).gate_for_precision(0.9)
    assert json.loads((run / "track_metrics.json").read_text())["mixture_wrong_m"] == 0.5
    records = {r["query"]: r for r in map(json.loads,
                                          (run / "queries.jsonl").read_text().splitlines())}
    gated = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    assert len(gated) == len(frames)
    for frame in gated:
        record = records[frame["frame"]]
        assert record["gamma0"] == pytest.approx(gamma0)
        assert frame["gamma"] == pytest.approx(record["gamma"])
        assert frame["accepted"] == record["accepted"] == (record["gamma"] >= gamma0)


def test_bad_sequences_are_named(tiny_building, tiny_model, tmp_path, capsys):
    """Frames without depth, a sequence list naming an unknown frame or a single frame: one
    error naming the file (and line), exit code 1, nothing localized."""
    run = tmp_path / "run"
    assert cli(["-q", "track", str(tiny_building), "--out", str(run), "--model",
                str(tiny_model)]) == 1
    assert "no depth" in capsys.readouterr().err and not run.exists()
    from pipeline.datasets import load_dataset

    data = load_dataset(tiny_building)
    listing = tmp_path / "sequence.txt"
    listing.write_text(f"{data.query_names()[0]}\nnope.jpg\n")
    with pytest.raises(track.DataError, match=r"sequence.txt:2: 'nope.jpg' is not a query"):
        track.read_sequence(data, listing)
    listing.write_text(f"# one frame\n{data.query_names()[0]}\n")
    with pytest.raises(track.DataError, match="at least two frames"):
        track.read_sequence(data, listing)


def test_trajectory_figure_draws_each_floor_from_above(tmp_path):
    """Two floors 3 m apart: two panels, each drawing its own frames' ground truth and the
    fused centres in the plane of the walk; fixes coloured by the gate."""
    from pipeline import plots

    rng = np.random.default_rng(0)
    walk = np.column_stack([np.linspace(0, 8, 40), np.zeros(40), np.sin(np.linspace(0, 6, 40))])
    truth = np.vstack([walk, walk + [0, 3.0, 0]])  # the second floor: 3 m higher (y)
    fused = truth + rng.normal(0, 0.02, truth.shape)
    fused[5] = np.nan  # not placed
    accepted = np.arange(80) % 4 != 0
    fig = plots.trajectory_figure(tmp_path / "t.png", truth, fused, truth, accepted,
                                  up=np.array([0.0, 1.0, 0.0]))
    assert len(fig.axes) == 2 and (tmp_path / "t.png").is_file()
    for ax, rows in zip(fig.axes, (slice(0, 40), slice(40, 80)), strict=True):
        drawn = ax.lines[0].get_xydata()
        kept = np.isfinite(drawn).all(axis=1)
        assert kept.sum() == 40  # this floor's frames, the other floor's left out
        spread = np.ptp(drawn[kept], axis=0)
        assert max(spread) == pytest.approx(8.0, abs=0.05)  # the walk's 8 m, seen from above
        green, red = ax.collections
        assert len(green.get_offsets()) + len(red.get_offsets()) == 80
        assert np.isfinite(green.get_offsets()).all(axis=1).sum() == accepted[rows].sum()


def test_inlier_gate_is_chosen_on_the_models_training_queries(tiny_model, tiny_run):
    """The `inliers` fusion's gate: the smallest inlier count at which the most-inliers poses
    of the model's training queries reach the target precision, as a brute force finds it."""
    import h5py

    from confidence.model import load_model
    from confidence.table import model_held_out
    from core.pose import is_correct
    from localizer.candidate import read_candidates
    from pipeline.datasets import load_dataset

    model = load_model(tiny_model)
    data = load_dataset(json.loads((tiny_run / "run.json").read_text())["dataset"])
    held_out = model_held_out(model, data.query_names())
    picks = []
    with h5py.File(tiny_run / "candidates.h5", "r") as h5:
        for q in sorted(set(data.query_names()) - held_out):
            posed = [c for c in read_candidates(h5, q) if c.pose is not None]
            if posed:
                best = max(posed, key=lambda c: (c.num_inliers, -c.rank))
                picks.append((best.num_inliers, is_correct(best.pose, data.query_pose(q),
                                                           *model.threshold_)))
    for target in (0.8, 0.9):
        reaching = [n for n, _ in picks
                    if np.mean([ok for m, ok in picks if m >= n]) >= target]
        expected = min(reaching) if reaching else np.inf
        assert track.inlier_gate(tiny_model, target) == expected


def _rendered_frames(tiny_dataset, mesh_renderer, count: int = 4):
    """`count` renders 3 cm and 1° apart with their depth: their true poses, the renders
    (name → (image, depth), to spoil one), and a dataset-like view of them."""
    camera = tiny_dataset.query_camera(tiny_dataset.query_names()[0])
    start = tiny_dataset.database_pose(tiny_dataset.database_names()[30])
    poses = {f"f{k}.png": _turned(start, [0.03 * k, 0.0, 0.0], 1.0 * k) for k in range(count)}
    rendered = {n: mesh_renderer.render(camera, p) for n, p in poses.items()}

    class Frames:
        def query_image(self, name):
            return rendered[name][0]

        def query_camera(self, name):
            return camera

        def query_depth(self, name):
            return rendered[name][1]

    return poses, rendered, Frames()


def test_odometry_is_journalled_and_a_rerun_computes_only_new_edges(tiny_dataset, mesh_renderer,
                                                                    tmp_path, monkeypatch):
    """Rendered frames with depth: the edges are journalled by frame pair; a rerun over the
    same frames computes nothing, one frame more computes the one new edge, and another
    value of the odometry conf computes every edge anew."""
    poses, rendered, frames = _rendered_frames(tiny_dataset, mesh_renderer)
    calls = []
    original = RGBDOdometry.__call__
    monkeypatch.setattr(RGBDOdometry, "__call__",
                        lambda self, a, b: calls.append(1) or original(self, a, b))
    names = sorted(poses)
    edges, bridges = track.compute_odometry(frames, names[:3], tmp_path)
    assert len(calls) == 2 and all(e.ok for e in edges) and bridges == {}
    for edge, (a, b) in zip(edges, zip(names[:2], names[1:3], strict=True), strict=True):
        t_err, r_err = pose_error(edge.relative, poses[b] * poses[a].inverse())
        assert t_err < 0.01 and r_err < 0.3
    again, _ = track.compute_odometry(frames, names[:3], tmp_path)
    assert len(calls) == 2 and [e.inliers for e in again] == [e.inliers for e in edges]
    longer, _ = track.compute_odometry(frames, names, tmp_path)
    assert len(calls) == 3 and len(longer) == 3
    header = json.loads((tmp_path / "odometry.jsonl").read_text().splitlines()[0])
    assert header["frames"] == names
    from localizer.odometry import confs  # the journal is keyed by the conf's values too

    monkeypatch.setitem(confs["default"], "min_inliers", 31)
    track.compute_odometry(frames, names, tmp_path)
    assert len(calls) == 6


def test_a_blank_frame_is_bridged_by_odometry_from_the_frame_before_to_the_one_after(
        tiny_dataset, mesh_renderer, tmp_path, monkeypatch):
    """With `bridge`, the two edges around a blank frame fail and the bridge over it (frame 1
    to 3) gives the true motion; it is journalled and listed in odometry.jsonl, and a rerun
    computes nothing."""
    poses, rendered, frames = _rendered_frames(tiny_dataset, mesh_renderer)
    rendered["f2.png"] = (np.zeros_like(rendered["f2.png"][0]), rendered["f2.png"][1])
    names = sorted(poses)
    edges, bridges = track.compute_odometry(frames, names, tmp_path, bridge=True)
    assert [e.ok for e in edges] == [True, False, False] and list(bridges) == [1]
    t_err, r_err = pose_error(bridges[1].relative, poses["f3.png"] * poses["f1.png"].inverse())
    assert t_err < 0.01 and r_err < 0.3
    assert posegraph.segments(edges, bridges) == [[0, 1, 3], [2]]
    lines = (tmp_path / "odometry.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["bridges"] is True
    assert [(r["from"], r["to"]) for r in map(json.loads, lines[1:])] == [(0, 1), (1, 2), (2, 3),
                                                                          (1, 3)]
    calls = []
    original = RGBDOdometry.__call__
    monkeypatch.setattr(RGBDOdometry, "__call__",
                        lambda self, a, b: calls.append(1) or original(self, a, b))
    again, bridged = track.compute_odometry(frames, names, tmp_path, bridge=True)
    assert calls == [] and bridged[1].inliers == bridges[1].inliers


@pytest.mark.slow
def test_track_verifies_with_the_pv_conf_its_model_learnt(tiny_walk, tiny_building, tiny_run,
                                                         tmp_path, capsys):
    """A model whose PV feature is the colour check's: `track --pv` with DensePV is refused
    before any work; with `--pv-conf colour` every frame's candidates get the colour check
    and the fixes are gated on that model's γ. `--sequence` names the walk's first frames:
    only those are localized, and the run reopens with them; `--conf` names the localizer's."""
    import shutil

    colour = shutil.copytree(tiny_run, tmp_path / "colour")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(colour), "--pv",
                "--pv-conf", "colour"]) == 0
    model = tmp_path / "model.json"
    assert cli(["-q", "train", str(colour), "--out", str(model), "--features",
                "full+pv"]) == 0
    run = with_database_of(tiny_run, tmp_path / "run")
    first = tmp_path / "first.txt"
    first.write_text("\n".join(
        (tiny_walk / "queries" / "sequence.txt").read_text().split()[:16]) + "\n")
    args = ["-q", "track", str(tiny_walk), "--out", str(run), "--model", str(model), "--pv",
            "--sequence", str(first)]
    assert cli(args) == 2
    assert "--pv-conf colour" in capsys.readouterr().err and not (run / "pv.h5").exists()
    assert cli(args + ["--pv-conf", "colour", "--conf", "vlad"]) == 0
    assert json.loads((run / "run.json").read_text())["pv_conf"] == "colour"
    assert json.loads((run / "localizer_conf.json").read_text())["name"] == "vlad"
    records = [json.loads(line) for line in (run / "queries.jsonl").read_text().splitlines()]
    frames = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    assert len(frames) == len(records) == 16 and any(c["pv"] > 0 for r in records
                                               for c in r["candidates"])
    by_name = {r["query"]: r for r in records}
    assert all(f["gamma"] == pytest.approx(by_name[f["frame"]]["gamma"]) for f in frames)
    from pipeline.runs import open_run

    assert open_run(run)[0].query_names() == first.read_text().split()


def test_some_queries_keeps_the_order_named_and_refuses_a_name_it_lacks(tiny_walk):
    from pipeline.datasets import DatasetError, open_dataset

    whole = open_dataset(tiny_walk)
    names = whole.query_names()
    some = open_dataset(tiny_walk, only=[names[3], names[1], names[3]])
    assert some.query_names() == [names[3], names[1]]
    assert some.query_pose(names[1]).center == pytest.approx(whole.query_pose(names[1]).center)
    assert some.has_query_depth and some.database_names() == whole.database_names()
    wing = sorted(whole.unmapped_queries)
    assert open_dataset(tiny_walk, only=[wing[0], names[0]]).unmapped_queries == (
        {wing[0]} | ({names[0]} & whole.unmapped_queries))
    with pytest.raises(DatasetError, match="'nope.jpg' is not one of its queries"):
        open_dataset(tiny_walk, only=["nope.jpg"])
