"""Fusion of odometry and absolute fixes in a pose graph (gtsam), per unbroken segment.

The odometry: `edges[i]` joins frames i and i + 1; where it failed, `bridges[i]` (when
given) joins i and i + 2 over the frame between (a blurred frame, a view of a blank wall: a
single bad frame need not break the walk). A segment is the frames joined by working edges
and bridges (a frame that only a bridge passes over is a segment of its own).

Variables are camera-to-world poses (gtsam's convention). Each working odometry edge is a
between-factor whose standard deviations shrink with its inlier count (σ = σ_odo ·
√(100 / inliers)); each fix used is a prior on its frame with a Cauchy kernel, so a fix far
from what the odometry and the other fixes agree on pulls little. A fix's weight w scales its
standard deviations as σ_fix / w: with `--fixes gamma` and `weighted`, w = γ (a fix at
γ = 0.5 counts a quarter as much as one at γ = 1); with `all` and `inliers`, w = 1. A
segment (frames joined by working edges) without any fix used cannot be placed in the map:
its frames get no pose.
The solver (Levenberg–Marquardt) starts from the odometry chained from a fix: from the
heaviest and from the one the most fix weight agrees with (`consensus_anchor`), the solution
of lower robust cost kept (`starts`).

`fuse_mixture` (`--fixes mixture`) reads a fix's weight as the probability γ that it is
right instead: each fix is a mixture of a right one and a wrong one. A right fix's cost is
the Cauchy kernel of the other fusions' priors (heavy-tailed: the fixes γ calls right are
mostly a few centimetres off, some tens of centimetres) within a Gaussian envelope of
MIXTURE_WRONG_M, the distance beyond which γ calls a fix wrong; a wrong fix's cost is flat,
the right one's at that distance. Solved by expectation–maximisation, the kernel by
iteratively reweighted least squares: each fix's posterior probability q of being right and
its cost's weight u given the trajectory, then the pose graph with Gaussian priors of
information q·u, until those settle (a stationary point of the mixture's likelihood). A
right fix at low γ that agrees with the odometry and the other fixes counts in full (where
`weighted` counts it γ² as much), and a confident fix far from them counts for nothing.
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import expit

from core.pose import Pose
from localizer.odometry import Edge

# Fix: 0.1 m and 2° at weight 1 (a right fix is within a few centimetres; the kernel's scale
# is one σ). Odometry: 1 cm and 0.5° per edge at 100 inliers.
FIX_SIGMA_T, FIX_SIGMA_R = 0.1, np.radians(2.0)
ODO_SIGMA_T, ODO_SIGMA_R = 0.01, np.radians(0.5)
ODO_REFERENCE_INLIERS = 100
# where the solver starts: a fix agrees with a placement of its segment within this (the
# benchmarks' 1 m, a fix's σ ten times over)
AGREE_M = 1.0
ANCHOR_CHUNK = 256  # placements scored at once (memory: chunk × frames × 3 floats)
# `fuse_mixture`: a wrong fix's flat cost is the right one's this far off, by default (`track`
# passes the threshold its model's γ was trained at) the benchmarks' 1 m, at which the
# synthetic models' γ calls a pose wrong (10 σ), so a fix at γ = 0.5 that far from the
# trajectory is as likely right as wrong; γ is clipped to
# [MIXTURE_MIN_GAMMA, 1 − MIXTURE_MIN_GAMMA]; the EM stops when no fix's weight q·u moves by
# more than MIXTURE_TOLERANCE.
MIXTURE_WRONG_M = 1.0
MIXTURE_MIN_GAMMA = 1e-6
MIXTURE_ITERATIONS, MIXTURE_TOLERANCE = 50, 1e-4
MIN_WEIGHT = 1e-6  # a fix of less weight q·u than this is left out of the M step


@dataclass
class Fix:
    """An absolute pose of one frame (cam_from_world) and how much it is trusted (> 0)."""

    pose: Pose
    weight: float = 1.0


Bridges = Mapping[int, Edge]  # frame i → the edge from frame i to frame i + 2


def links(edges: Sequence[Edge | None], bridges: Bridges | None = None
          ) -> dict[tuple[int, int], Edge]:
    """The working edges and bridges as (frame a, frame b > a) → the edge cam_b ← cam_a, in
    time order of (a, b)."""
    joined = {(i, i + 1): e for i, e in enumerate(edges) if e is not None and e.ok}
    joined.update({(i, i + 2): e for i, e in (bridges or {}).items() if e.ok})
    return dict(sorted(joined.items()))


def segments(edges: Sequence[Edge | None], bridges: Bridges | None = None) -> list[list[int]]:
    """The frames joined by working edges and bridges, each segment in time order, the
    segments by their first frame."""
    root = list(range(len(edges) + 1))

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for a, b in links(edges, bridges):
        root[find(b)] = find(a)
    groups: dict[int, list[int]] = {}
    for i in range(len(root)):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values())


def _gtsam_pose(pose: Pose):
    import gtsam

    world_from_cam = pose.inverse()
    return gtsam.Pose3(gtsam.Rot3(world_from_cam.R), np.asarray(world_from_cam.t, float))


def _from_gtsam(value) -> Pose:
    return Pose(np.asarray(value.rotation().matrix()), np.asarray(value.translation())).inverse()


def _sigmas(rotation: float, translation: float) -> np.ndarray:
    return np.array([rotation] * 3 + [translation] * 3)  # gtsam's Pose3 tangent: rotation first


def chain(joined: Mapping[tuple[int, int], Edge], frames: Sequence[int], anchor: int,
          pose: Pose) -> dict[int, Pose]:
    """Poses of `frames` (joined by the edges of `joined` among them) from one frame's pose
    and the odometry, breadth first from it (along a walk: frame by frame, both ways)."""
    inside, neighbours = set(frames), {i: [] for i in frames}
    for (a, b), edge in joined.items():
        if a in inside and b in inside:
            neighbours[a].append((b, edge.relative))
            neighbours[b].append((a, edge.relative.inverse()))
    poses, queue = {anchor: pose}, deque([anchor])
    while queue:
        i = queue.popleft()
        for j, relative in neighbours[i]:
            if j not in poses:
                poses[j] = relative * poses[i]
                queue.append(j)
    return poses


def consensus_anchor(joined: Mapping[tuple[int, int], Edge], frames: Sequence[int],
                     fixes: Mapping[int, Fix]) -> int:
    """A start for the solver (`starts`): the fix whose placement of the segment (chained by
    the odometry from it) puts the most fix weight within AGREE_M of the poses those fixes
    give (ties: the heavier fix, then the earlier frame). The Cauchy kernel makes the fused
    poses depend on the start where the fixes disagree: started on a few confident wrong
    fixes that agree with each other, it keeps them and discounts the many right ones that
    disagree with them."""
    ids = sorted(fixes)
    base = chain(joined, frames, ids[0], fixes[ids[0]].pose)
    chained = np.array([base[i].center for i in ids])
    given = np.array([fixes[i].pose.center for i in ids])
    weight = np.array([fixes[i].weight for i in ids])
    score = np.empty(len(ids))
    for start in range(0, len(ids), ANCHOR_CHUNK):
        # world_from_chain of the placement from each fix: its pose, and the chain's there
        moves = [fixes[b].pose.inverse() * base[b] for b in ids[start:start + ANCHOR_CHUNK]]
        rotation, shift = np.stack([m.R for m in moves]), np.stack([m.t for m in moves])
        placed = np.einsum("bjk,ik->bij", rotation, chained) + shift[:, None, :]
        score[start:start + len(moves)] = (
            np.linalg.norm(placed - given[None], axis=2) < AGREE_M) @ weight
    return ids[min(range(len(ids)), key=lambda k: (-score[k], -weight[k], k))]


def fuse(edges: Sequence[Edge | None], fixes: dict[int, Fix],
         bridges: Bridges | None = None) -> list[Pose | None]:
    """The fused pose of every frame (None for frames of a segment without a fix)."""
    return _by_segment(edges, fixes, bridges, _solve)[0]


def fuse_mixture(edges: Sequence[Edge | None], fixes: dict[int, Fix],
                 bridges: Bridges | None = None, wrong_m: float = MIXTURE_WRONG_M
                 ) -> tuple[list[Pose | None], dict[int, float]]:
    """`fuse` with each fix's weight read as the probability γ that it is right (see the
    module's docstring), a fix more than `wrong_m` off being wrong (the threshold γ was
    trained at): the fused poses, and each fix's posterior probability of being right given
    them."""
    return _by_segment(edges, fixes, bridges, functools.partial(
        _solve_mixture, wrong_squared=wrong_squared(wrong_m)))


def wrong_squared(wrong_m: float) -> float:
    """The squared distance, in fix σ's, at which a fix is `wrong_m` off."""
    return (float(wrong_m) / FIX_SIGMA_T) ** 2


def _by_segment(edges, fixes, bridges, solve) -> tuple[list[Pose | None], dict[int, float]]:
    out: list[Pose | None] = [None] * (len(edges) + 1)
    posteriors: dict[int, float] = {}
    joined = links(edges, bridges)
    for frames in segments(edges, bridges):
        inside = set(frames)
        used = {i: f for i, f in fixes.items() if i in inside}
        if used:
            poses, segment_posteriors = solve(joined, frames, used)
            for i, pose in poses.items():
                out[i] = pose
            posteriors.update(segment_posteriors)
    return out, posteriors


def _odometry_graph(joined: Mapping[tuple[int, int], Edge], frames: list[int]):
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    inside = set(frames)
    for (a, b), edge in joined.items():
        if a not in inside:
            continue
        scale = np.sqrt(ODO_REFERENCE_INLIERS / max(edge.inliers, 1))
        noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(ODO_SIGMA_R, ODO_SIGMA_T) * scale)
        # T_wc(a)⁻¹ · T_wc(b) maps cam_b's points into cam_a's: the inverse of the edge's
        # cam_b ← cam_a, which is how _gtsam_pose turns a cam_from_world around
        graph.add(gtsam.BetweenFactorPose3(a, b, _gtsam_pose(edge.relative), noise))
    return graph


def _fix_prior(i: int, fix: Fix, scale: float = 1.0, robust: bool = False):
    """The prior of a fix, its σ divided by `scale` (with a Cauchy kernel if `robust`)."""
    import gtsam

    noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(FIX_SIGMA_R, FIX_SIGMA_T) / scale)
    if robust:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(1.0),
                                               noise)
    return gtsam.PriorFactorPose3(i, _gtsam_pose(fix.pose), noise)


def _start(joined, frames, fixes, anchor):
    import gtsam

    initial = gtsam.Values()
    for i, pose in chain(joined, frames, anchor, fixes[anchor].pose).items():
        initial.insert(i, _gtsam_pose(pose))
    return initial


def _poses(values, frames: list[int]) -> dict[int, Pose]:
    return {i: _from_gtsam(values.atPose3(i)) for i in frames}


def _solve(joined: Mapping[tuple[int, int], Edge], frames: list[int], fixes: dict[int, Fix]
           ) -> tuple[dict[int, Pose], dict[int, float]]:
    import gtsam

    graph = _odometry_graph(joined, frames)
    for i, fix in fixes.items():
        graph.add(_fix_prior(i, fix, fix.weight, robust=True))
    best, best_cost = None, np.inf
    for anchor in starts(joined, frames, fixes):
        result = gtsam.LevenbergMarquardtOptimizer(
            graph, _start(joined, frames, fixes, anchor)).optimize()
        cost = graph.error(result)
        if best is None or cost < best_cost:
            best, best_cost = result, cost
    return _poses(best, frames), {}


def _solve_mixture(joined: Mapping[tuple[int, int], Edge], frames: list[int],
                   fixes: dict[int, Fix], wrong_squared: float
                   ) -> tuple[dict[int, Pose], dict[int, float]]:
    """EM from each of `starts`, the solution of lowest negative log-likelihood kept."""
    import gtsam

    odometry = _odometry_graph(joined, frames)
    ids = sorted(fixes)
    priors = [_fix_prior(i, fixes[i]) for i in ids]
    gamma = np.clip([fixes[i].weight for i in ids], MIXTURE_MIN_GAMMA, 1 - MIXTURE_MIN_GAMMA)

    def expectation(values):
        """Each fix's squared distance, probability q of being right, and weight q·u."""
        squared = _squared_distances(priors, values)
        right = mixture_posteriors(squared, gamma, wrong_squared)
        return squared, right, right * _right_weight(squared, wrong_squared)

    best, best_cost = None, np.inf
    for anchor in starts(joined, frames, fixes):
        values = _start(joined, frames, fixes, anchor)
        squared, right, weight = expectation(values)
        for _ in range(MIXTURE_ITERATIONS):
            graph = odometry.clone()
            kept = np.flatnonzero(weight >= MIN_WEIGHT)
            for k in kept if len(kept) else [int(np.argmax(weight))]:
                graph.add(_fix_prior(ids[k], fixes[ids[k]], np.sqrt(weight[k])))
            values = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
            previous = weight
            squared, right, weight = expectation(values)
            if np.max(np.abs(weight - previous)) < MIXTURE_TOLERANCE:
                break
        cost = odometry.error(values) + mixture_cost(squared, gamma, wrong_squared)
        if best is None or cost < best_cost:
            best, best_cost, best_right = values, cost, right
    return _poses(best, frames), {i: float(q) for i, q in zip(ids, best_right, strict=True)}


def _squared_distances(priors: list, values) -> np.ndarray:
    """Each fix's squared Mahalanobis distance from the trajectory (a Gaussian factor's
    error is half of it)."""
    return np.array([2.0 * prior.error(values) for prior in priors])


DEFAULT_WRONG_SQUARED = wrong_squared(MIXTURE_WRONG_M)


def _right_log_density(squared, wrong: float) -> np.ndarray:
    """Minus a right fix's cost: gtsam's Cauchy kernel (scale 1: ½·log(1 + d²)) and the
    envelope's ½·d² / D², D² = `wrong` (the squared distance at which a fix is wrong)."""
    return -0.5 * np.log1p(squared) - 0.5 * np.asarray(squared) / wrong


def _right_weight(squared: np.ndarray, wrong: float) -> np.ndarray:
    """The information (in units of the fix σ's) of the Gaussian prior whose gradient is
    that of a right fix's cost at d²: its derivative in ½·d²."""
    return 1.0 / (1.0 + squared) + 1.0 / wrong


def mixture_posteriors(squared: np.ndarray, gamma: np.ndarray,
                       wrong: float = DEFAULT_WRONG_SQUARED) -> np.ndarray:
    """Each fix's probability of being right: γ·p(d) / (γ·p(d) + (1 − γ)·p(D)), p the
    right fix's density (exp of minus its cost) and D² = `wrong`."""
    log_odds = (np.log(gamma) - np.log1p(-gamma) + _right_log_density(squared, wrong)
                - _right_log_density(wrong, wrong))
    return expit(log_odds)


def mixture_cost(squared: np.ndarray, gamma: np.ndarray,
                 wrong: float = DEFAULT_WRONG_SQUARED) -> float:
    """The fixes' negative log-likelihood under the mixture, in the units of gtsam's factor
    error."""
    return float(-np.sum(np.logaddexp(
        np.log(gamma) + _right_log_density(squared, wrong),
        np.log1p(-gamma) + _right_log_density(wrong, wrong))))


def starts(joined: Mapping[tuple[int, int], Edge], frames: Sequence[int],
           fixes: Mapping[int, Fix]) -> list[int]:
    """The fixes the solver starts from, each start solved and the lowest robust cost kept:
    the heaviest fix (ties: the earliest) and the consensus anchor, where they differ. The
    consensus counts agreement through the chained odometry, whose drift along a long
    segment can make a compact cluster of wrong fixes agree better than right ones spread
    along it; the cost of the solution, which weighs every fix and edge, decides."""
    heaviest = max(sorted(fixes), key=lambda i: fixes[i].weight)
    consensus = consensus_anchor(joined, frames, fixes)
    return [heaviest] if consensus == heaviest else [heaviest, consensus]
