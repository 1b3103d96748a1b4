"""`trustloc track DATASET --out RUN --model MODEL.json`: a sequence of frames localized one by
one, joined by RGB-D odometry and fused in a pose graph whose absolute fixes are chosen (and
weighted) by the confidence γ — the paper's motivating use: of the frames of a video, trust
the ones whose pose is reliable.

The frames: `--sequence LIST` (a frame name per line, in time order), else a trustloc-layout
dataset's `queries/sequence.txt`, else the dataset's queries in their order (7-Scenes: its
query list, frames in time order); only those frames are localized. Every frame needs
depth (`has_query_depth`: 7-Scenes, and the synthetic building made with `--trajectory`).

Writes, beside what `localize --model` writes into RUN (the per-frame candidates, γ, gate):
- `odometry.journal/`: the edges in atomic shards keyed by their two frames and the
  odometry conf's values (a killed run resumes; a rerun computes only edges it has not seen)
  and `odometry.jsonl`, their plain text: one edge per consecutive pair, then (`--bridge`)
  one per bridge over a frame where the edge to it failed, each with its two frames' indices,
  inliers, matches, and the relative motion or why it failed;
- `trajectory.txt`: the fused trajectory in TUM format (`timestamp tx ty tz qx qy qz qw`,
  camera-to-world, the frame's index as its timestamp, as evo reads it), and
  `results_track.txt` the same poses in the results format (`name qw qx qy qz tx ty tz`,
  cam_from_world); frames that cannot be placed (a segment without a fix) are left out;
- `frames.jsonl`: per frame its γ, whether its fix was used, its odometry inliers, its pose;
- with ground truth, `track_metrics.json` (the run's `metrics.json` stays localize's) and
  `trajectory.png` (the trajectories seen from above per floor: ground truth, fused, and the
  frames' fixes coloured by accepted or rejected): ATE RMSE (no alignment: the map frame is
  known) and the share of all frames within 0.25 m, 10° and 1 m, 10°, for localization
  alone, odometry alone (chained from the first accepted fix of each segment), and fusion
  with every fix, with fixes gated by inlier count, with fixes gated and weighted by γ, and
  with every fix weighted by γ in the segments the gate anchors (`--fixes weighted`), and
  with those fixes each right with probability γ (`--fixes mixture`: the pose graph's EM,
  `posegraph.fuse_mixture`, a fix being wrong beyond the distance the model's γ was trained
  at, `mixture_wrong_m`; `frames.jsonl` keeps the probability that each fix is right as
  `fix_right`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.atomic import atomic_write_text
from core.errors import DataError
from core.jsonfile import dumps, write_json
from core.pose import Pose, pose_error, write_poses
from core.store import ShardedH5, batches, clean_temporaries, write_shard
from core.textfile import numbered_lines
from localizer.odometry import Edge, Frame, RGBDOdometry

from . import localize
from .datasets import layout, open_dataset
from .posegraph import Fix, chain, fuse, fuse_mixture, links, segments

logger = logging.getLogger("pipeline")

FIXES = ("all", "inliers", "gamma", "weighted", "mixture")
ODOMETRY, ODOMETRY_JOURNAL = "odometry.jsonl", "odometry.journal"
EDGE_BATCH = 16  # edges per journal shard: a kill loses at most this many
THRESHOLDS = ((0.25, 10.0), (1.0, 10.0))
DEFAULT_MIN_INLIERS = 50  # the `inliers` fusion's gate when γ0 is given, not a precision
BRIDGE = False  # join a frame to the one after the next where the odometry to the next fails


@dataclass
class FrameFix:
    """What localization says of one frame: its final pose (None if none), γ, accepted, and
    the chosen candidate's inlier count."""

    pose: Pose | None
    gamma: float
    accepted: bool
    inliers: int


def read_sequence(dataset, listing: Path | None) -> list[str]:
    """The frames in time order (see the module's docstring for where they come from)."""
    path = listing or Path(dataset.root) / layout.QUERY_SEQUENCE
    if listing is None and not path.is_file():
        return dataset.query_names()
    known = set(dataset.query_names())
    names = []
    for line in numbered_lines(path, "frame names in time order, one per line"):
        if line.tokens[0] not in known:
            raise line.fault(f"{line.tokens[0]!r} is not a query of the dataset")
        names.append(line.tokens[0])
    if len(names) < 2:
        raise DataError(f"{path}: a sequence needs at least two frames, it lists {len(names)}")
    return names


def select_fixes(fixes: list[FrameFix], mode: str, min_inliers: float,
                 groups: list[list[int]] | None = None) -> dict[int, Fix]:
    """The fixes the fusion uses: every pose (`all`), those on at least `min_inliers` inliers
    (`inliers`), those the gate accepts, weighted by their γ (`gamma`), or every pose of each
    of the `groups` (the odometry's segments) that holds one the gate accepts, weighted by
    its γ (`weighted`; `mixture` the same fixes, their weight read as the probability that
    each is right: `posegraph.fuse_mixture`).

    `weighted` lets the gate decide where the map may place the walk at all and γ how hard
    each fix pulls: a rejected fix still counts a little, so the many right fixes just below
    γ0 along a segment out-vote (with the pose graph's Cauchy kernel) a few confident wrong
    ones, where `gamma`, which drops them, can be carried off by those few."""
    if mode not in FIXES:
        raise ValueError(f"--fixes must be one of {', '.join(FIXES)}, not {mode!r}")

    def by_gamma(f: FrameFix) -> Fix:
        return Fix(f.pose, max(f.gamma, 1e-3))

    if mode in ("weighted", "mixture"):
        if groups is None:
            raise ValueError(f"--fixes {mode} needs the odometry's segments")
        return {i: by_gamma(fixes[i]) for g in groups
                if any(fixes[k].accepted and fixes[k].pose is not None for k in g)
                for i in g if fixes[i].pose is not None}
    out = {}
    for i, f in enumerate(fixes):
        if f.pose is None:
            continue
        if mode == "all" or (mode == "inliers" and f.inliers >= min_inliers):
            out[i] = Fix(f.pose)
        elif mode == "gamma" and f.accepted:
            out[i] = by_gamma(f)
    return out


def inlier_gate(model_path: str | Path, target_precision: float) -> float:
    """The inlier count at which the most-inliers poses of the model's training queries (on
    the run it was trained on) reach `target_precision`: the inlier-count gate that the γ
    gate is compared with (+inf where no count reaches it)."""
    from confidence.gate import gate_for_precision
    from confidence.model import load_model
    from confidence.table import model_held_out
    from confidence.validation import finals

    from .runs import run_table

    model = load_model(model_path)
    _, table = run_table(model.training_["run"])
    held_out = model_held_out(model, table.queries)
    train = table.subset(~np.isin(table.query, sorted(held_out)))
    _, inliers, correct, _ = finals(train, train.features["inliers"], tuple(model.threshold_))
    return gate_for_precision(inliers, correct, target_precision)


def gamma_threshold(model_path: str | Path) -> float:
    """The distance in metres beyond which the model's γ calls a pose wrong (its training
    threshold): where `--fixes mixture` deems a fix wrong."""
    from confidence.model import load_model

    return float(load_model(model_path).threshold_[0])


def odometry_alone(edges: list[Edge | None], fixes: list[FrameFix],
                   bridges: dict[int, Edge] | None = None) -> list[Pose | None]:
    """Each segment chained by odometry from its first accepted fix (None before it)."""
    out: list[Pose | None] = [None] * len(fixes)
    joined = links(edges, bridges)
    for frames in segments(edges, bridges):
        first = next((i for i in frames if fixes[i].accepted and fixes[i].pose), None)
        if first is None:
            continue
        poses = chain(joined, [i for i in frames if i >= first], first, fixes[first].pose)
        for i, pose in poses.items():
            out[i] = pose
    return out


def frame_errors(estimates: list[Pose | None], truth: list[Pose]
                 ) -> list[tuple[float, float] | None]:
    """Each frame's (metres, degrees) error, None where it is not placed."""
    return [pose_error(p, t) if p is not None else None
            for p, t in zip(estimates, truth, strict=True)]


def trajectory_metrics(estimates: list[Pose | None], truth: list[Pose]) -> dict:
    """ATE RMSE (camera centres, no alignment) over the placed frames, the share placed, and
    the share of all frames within each threshold."""
    return error_metrics(frame_errors(estimates, truth))


def error_metrics(errors: list[tuple[float, float] | None]) -> dict:
    """`trajectory_metrics` of the frames' errors (`frame_errors`)."""
    placed = [e for e in errors if e is not None]
    out = {"placed": len(placed) / len(errors),
           "ate_rmse_m": float(np.sqrt(np.mean([e[0] ** 2 for e in placed]))) if placed
           else None}
    for t_max, r_max in THRESHOLDS:
        out[f"within_{t_max}m_{r_max:g}deg"] = sum(
            e is not None and e[0] <= t_max and e[1] <= r_max for e in errors) / len(errors)
    return out


def _edge_record(edge: Edge) -> dict:
    rel = edge.relative
    return {"inliers": edge.inliers, "matches": edge.matches, "reason": edge.reason,
            "qvec": rel.qvec.tolist() if rel else None, "tvec": rel.t.tolist() if rel else None}


def edge_key(previous: str, current: str, params: dict) -> str:
    """An edge's name in the journal: its two frames and the odometry conf's values (a
    digest, as frame names may hold any character): a changed value computes anew."""
    return hashlib.sha1(json.dumps([previous, current, params], sort_keys=True).encode()
                        ).hexdigest()


def _write_edge(group, edge: Edge) -> None:
    group.attrs.update(inliers=edge.inliers, matches=edge.matches, reason=edge.reason)
    if edge.relative is not None:
        group.create_dataset("qvec", data=edge.relative.qvec)
        group.create_dataset("tvec", data=edge.relative.t)


def _read_edge(group) -> Edge:
    relative = (Pose.from_qt(group["qvec"][()], group["tvec"][()]) if "qvec" in group
                else None)
    return Edge(relative, int(group.attrs["inliers"]), int(group.attrs["matches"]),
                str(group.attrs["reason"]))


def compute_odometry(dataset, names: list[str], out: Path, conf: str = "default",
                     bridge: bool = False) -> tuple[list[Edge], dict[int, Edge]]:
    """The edges between consecutive frames and, with `bridge`, where one failed (frame i to
    i + 1), the bridge from frame i to i + 2 over it. Each batch of edges is journalled in
    an atomic shard (`out/odometry.journal`, keyed by the two frames and the conf's values), so a
    killed run loses at most the batch in progress and a rerun computes only the edges not
    yet there; `out/odometry.jsonl` is their plain-text copy, one line per edge (its two
    frames' indices, `from` and `to`) after a header: the consecutive ones, then the
    bridges."""
    journal = out / ODOMETRY_JOURNAL
    clean_temporaries(journal)
    odometry, frames = RGBDOdometry(conf), _RecentFrames(dataset, names)
    edges = _journalled_edges(journal, odometry, frames,
                              [(i, i + 1) for i in range(len(names) - 1)], "odometry")
    failed = [i for i, e in enumerate(edges) if not e.ok and i + 2 < len(names)]
    bridges = dict(zip(failed, _journalled_edges(
        journal, odometry, frames, [(i, i + 2) for i in failed], "odometry bridges"),
        strict=True)) if bridge else {}
    records = [{"from": i, "to": i + 1, **_edge_record(e)} for i, e in enumerate(edges)]
    records += [{"from": i, "to": i + 2, **_edge_record(e)} for i, e in bridges.items()]
    atomic_write_text(out / ODOMETRY, "".join(
        dumps(r, indent=None) + "\n"
        for r in [{"frames": names, "conf": conf, "params": odometry.conf, "bridges": bridge},
                  *records]))
    return edges, bridges


class _RecentFrames:
    """The frames of a sequence by index, the last three loaded kept (an edge, the next
    one, and a bridge's far end)."""

    def __init__(self, dataset, names: list[str], keep: int = 3) -> None:
        self.dataset, self.names, self.keep, self.loaded = dataset, names, keep, {}

    def __getitem__(self, i: int) -> Frame:
        if i not in self.loaded:
            while len(self.loaded) >= self.keep:
                del self.loaded[min(self.loaded)]
            name = self.names[i]
            self.loaded[i] = Frame(self.dataset.query_image(name),
                                   self.dataset.query_camera(name),
                                   self.dataset.query_depth(name))
        return self.loaded[i]


def _journalled_edges(journal: Path, odometry: RGBDOdometry, frames: _RecentFrames,
                      pairs: list[tuple[int, int]], desc: str) -> list[Edge]:
    """The edges of `pairs` of frame indices, computed where the journal lacks them."""
    keys = [edge_key(frames.names[a], frames.names[b], odometry.conf) for a, b in pairs]
    with ShardedH5(journal) as done:
        todo = [k for k, key in enumerate(keys) if key not in done]
    with tqdm(total=len(todo), desc=desc, unit="edge") as bar:
        for batch in batches(todo, EDGE_BATCH):
            write_shard(journal, {keys[k]: functools.partial(
                _write_edge, edge=odometry(frames[pairs[k][0]], frames[pairs[k][1]]))
                for k in batch})
            bar.update(len(batch))
    if not keys:
        return []
    with ShardedH5(journal) as done:
        return [_read_edge(done[key]) for key in keys]


def _frame_fixes(out: Path, names: list[str]) -> list[FrameFix]:
    records = {}
    for line in (out / "queries.jsonl").read_text(encoding="utf-8").splitlines():
        r = json.loads(line)
        records[r["query"]] = r
    fixes = []
    for name in names:
        r = records[name]
        chosen = [c for c in r["candidates"] if c["rank"] == r["chosen_rank"]]
        pose = Pose.from_qt(r["qvec"], r["tvec"]) if r["qvec"] is not None else None
        fixes.append(FrameFix(pose, float(r["gamma"]), bool(r["accepted"]),
                              int(chosen[0]["inliers"]) if chosen else 0))
    return fixes


def write_trajectory(path: Path, poses: list[Pose | None]) -> None:
    """TUM format: `timestamp tx ty tz qx qy qz qw`, camera-to-world, placed frames only."""
    lines = []
    for i, pose in enumerate(poses):
        if pose is None:
            continue
        world = pose.inverse()
        qw, qx, qy, qz = world.qvec
        lines.append(" ".join(f"{v:.9g}" for v in (float(i), *world.t, qx, qy, qz, qw)))
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def main(dataset: str | Path, out: str | Path, model: str | Path,
         sequence: str | Path | None = None, gate: float | None = None,
         target_precision: float | None = None, fixes: str = "mixture",
         min_inliers: float | None = None, pv: bool = False, conf: str = "default",
         bridge: bool = BRIDGE, gate_model: str | Path | None = None,
         pv_conf: str = "default") -> dict:
    """Track the sequence into `out`; returns the metrics (empty without ground truth).
    `min_inliers` (the `inliers` fusion's gate): by default chosen on the model's training
    queries at `target_precision` (`inlier_gate`), or DEFAULT_MIN_INLIERS with `gate`.
    `bridge`: where the odometry from one frame to the next fails, join the frame to the
    one after the next (`compute_odometry`). `gate_model`: a gate model of `model`
    (`train --gate-out`) whose γ and γ0 accept and weight the fixes, as in `localize`.
    `pv_conf`: the PV conf with `pv` (`colour`: the colour check, no render)."""
    if fixes not in FIXES:
        raise ValueError(f"--fixes must be one of {', '.join(FIXES)}, not {fixes!r}")
    data = open_dataset(dataset)
    if not data.has_query_depth:
        raise DataError(f"{dataset}: its frames have no depth, which the odometry needs "
                        "(7-Scenes has it, and `trustloc dataset synthetic --trajectory`)")
    names = read_sequence(data, Path(sequence) if sequence else None)
    out = Path(out)
    localize.main(dataset, out, model=model, gate=gate, target_precision=target_precision,
                  pv=pv, pv_conf=pv_conf, conf=conf, gate_model=gate_model, only=names)
    frame_fixes = _frame_fixes(out, names)
    if min_inliers is None:
        min_inliers = (DEFAULT_MIN_INLIERS if target_precision is None
                       else inlier_gate(model, target_precision))
        logger.info("fixes by inlier count: at least %s inliers", min_inliers)
    start = time.perf_counter()
    edges, bridges = compute_odometry(data, names, out, bridge=bridge)
    odometry_s = time.perf_counter() - start
    start = time.perf_counter()
    groups = segments(edges, bridges)
    selected = {mode: select_fixes(frame_fixes, mode, min_inliers, groups) for mode in FIXES}
    fused = {mode: fuse(edges, used, bridges) for mode, used in selected.items()
             if mode != "mixture"}
    wrong_m = gamma_threshold(gate_model or model)
    fused["mixture"], right = fuse_mixture(edges, selected["mixture"], bridges, wrong_m)
    fusion_s = (time.perf_counter() - start) / len(FIXES)
    _write_outputs(out, names, fused[fixes], frame_fixes, edges, selected[fixes],
                   right if fixes == "mixture" else None)
    truth = [data.query_pose(n) for n in names]
    if any(t is None for t in truth):
        return {}
    estimates = {"localization": [f.pose for f in frame_fixes],
                 "odometry": odometry_alone(edges, frame_fixes, bridges),
                 **{f"fusion_{mode}": fused[mode] for mode in FIXES}}
    errors = {key: frame_errors(poses, truth) for key, poses in estimates.items()}
    metrics = {"frames": len(names), "fixes": fixes, "min_inliers": min_inliers,
               "mixture_wrong_m": wrong_m,
               "segments": len(groups),
               "bridges": {"tried": len(bridges), "working": sum(e.ok for e in bridges.values())},
               # beyond localization, per frame: odometry (≈ 0 where the journal had the
               # edges) and one fusion
               "s_per_frame": {"odometry": odometry_s / len(names),
                               "fusion": fusion_s / len(names)},
               **{key: error_metrics(e) for key, e in errors.items()},
               # per trajectory, each frame's error [m, °] (None: not placed), in time
               # order: what paired comparisons of two trajectories resample
               "errors": {key: [None if x is None else list(x) for x in e]
                          for key, e in errors.items()}}
    write_json(out / "track_metrics.json", metrics)
    _figure(out / "trajectory.png", truth, fused[fixes], frame_fixes)
    return metrics


def _write_outputs(out: Path, names: list[str], fused: list[Pose | None],
                   frame_fixes: list[FrameFix], edges: list[Edge], used: dict[int, Fix],
                   right: dict[int, float] | None = None) -> None:
    """trajectory.txt (TUM), results_track.txt and frames.jsonl of the chosen fusion (with
    `right`, the mixture's probability that each fix used is right, as `fix_right`)."""
    write_trajectory(out / "trajectory.txt", fused)
    write_poses(out / "results_track.txt",
                {n: p for n, p in zip(names, fused, strict=True) if p is not None})
    atomic_write_text(out / "frames.jsonl", "".join(dumps({
        "frame": name, "gamma": f.gamma, "accepted": f.accepted, "fix_used": i in used,
        "fix_inliers": f.inliers, "odometry_inliers": edges[i - 1].inliers if i else None,
        "placed": fused[i] is not None,
        **({} if right is None else {"fix_right": right.get(i)})}, indent=None) + "\n"
        for i, (name, f) in enumerate(zip(names, frame_fixes, strict=True))))


def _figure(path: Path, truth: list[Pose], fused: list[Pose | None],
            fixes: list[FrameFix]) -> None:
    from . import plots

    def centres(poses):
        return np.array([p.center if p is not None else [np.nan] * 3 for p in poses])

    # the vertical: the mean of the cameras' up directions (−y of an upright camera)
    up = -np.mean([p.R[1] for p in truth], axis=0)
    plots.trajectory_figure(path, centres(truth), centres(fused),
                            centres([f.pose for f in fixes]),
                            np.array([f.accepted for f in fixes]), up)
