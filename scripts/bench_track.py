"""Sequence mode on datasets with RGB-D queries (7-Scenes; the synthetic building made with
`--trajectory`): `trustloc track` on each, then the trajectory error of localization alone,
odometry alone and the five fusions side by side, the time per frame beyond localization,
and paired comparisons with 95% block-bootstrap intervals (blocks of consecutive frames, so
that the frames' correlation along the walk is kept). Prints a table and writes JSON.

    python scripts/bench_track.py DATASET [DATASET ...] --model MODEL.json --out DIR
        [--gate-model GATE] [--target-precision 0.95] [--json bench_track.json]

Each dataset's run folder is DIR/<dataset folder's name> (a rerun reuses its candidates and
its odometry journal; remove odometry.journal/ to time the odometry again).

The comparisons, for each of the three γ fusions (`gamma`: the accepted fixes weighted by γ;
`weighted`: every fix weighted by γ in the segments holding an accepted one; `mixture`: those
fixes each right with probability γ, the pose graph's EM): its ATE and
every fix's on the frames both place (the relative reduction), the same with each fusion's
ATE over the frames it places itself (`..._own_frames`: how evo reads a trajectory's ATE,
which does not charge a fusion for the frames it leaves unplaced — the placed shares and the
within-1 m comparison do), its ATE and the inlier-count gate's (the difference), and its
share of all frames within 1 m, 10° against localization alone's; and for `weighted` and
`mixture` their ATE minus `gamma`'s on the frames both place.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import track  # noqa: E402

ROWS = {"localization": "localization alone", "odometry": "odometry alone (first fix)",
        "fusion_all": "fusion, every fix", "fusion_inliers": "fusion, fixes by inliers",
        "fusion_gamma": "fusion, fixes by γ",
        "fusion_weighted": "fusion, weighted by γ",
        "fusion_mixture": "fusion, right with prob. γ"}
GAMMA_FUSIONS = ("gamma", "weighted", "mixture")  # each compared with every fix, the inlier
# gate and localization alone, and those after `gamma` with `gamma`
BLOCK = 25  # frames per bootstrap block (2.5 m of walk)
RESAMPLES = 2000


def _blocks(n: int) -> list[np.ndarray]:
    return [np.arange(i, min(i + BLOCK, n)) for i in range(0, n, BLOCK)]


def _interval(statistic, n: int, seed: int = 0) -> tuple[float, float, float]:
    """statistic(frame indices) on all frames, and its 95% block-bootstrap interval."""
    rng, blocks = np.random.default_rng(seed), _blocks(n)
    values = [statistic(np.concatenate([blocks[k] for k in
                                        rng.integers(len(blocks), size=len(blocks))]))
              for _ in range(RESAMPLES)]
    low, high = np.nanpercentile(values, [2.5, 97.5])
    return float(statistic(np.arange(n))), float(low), float(high)


def _ate(metres: np.ndarray, idx: np.ndarray) -> float:
    """RMSE of the frames `idx` that are placed (NaN: not placed; NaN if none is)."""
    chosen = metres[idx][np.isfinite(metres[idx])]
    return float(np.sqrt(np.mean(chosen ** 2))) if len(chosen) else np.nan


def comparisons(errors: dict[str, list], within: tuple[float, float] = (1.0, 10.0)) -> dict:
    """The paired comparisons of one run's per-frame errors ([m, °] or None; see the
    docstring)."""
    def common(a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
        both = [(x[0], y[0]) for x, y in zip(errors[a], errors[b], strict=True)
                if x is not None and y is not None]
        return np.array(both, float).reshape(-1, 2).T

    def placed(key: str) -> np.ndarray:  # each frame's error in metres, NaN where unplaced
        return np.array([np.nan if e is None else e[0] for e in errors[key]], float)

    def inside(key: str) -> np.ndarray:
        return np.array([e is not None and e[0] <= within[0] and e[1] <= within[1]
                         for e in errors[key]], float)

    def minus(key: str, a: str, b: str) -> None:  # ATE of a − b on the frames both place
        g, h = common(f"fusion_{a}", f"fusion_{b}")
        if len(g):
            out[key] = _interval(lambda i: _ate(g, i) - _ate(h, i), len(g))

    out, alone = {}, inside("localization")
    for mode in GAMMA_FUSIONS:
        g, a = common(f"fusion_{mode}", "fusion_all")
        if len(g):
            out[f"{mode}_vs_all_ate_reduction"] = _interval(
                lambda i, g=g, a=a: 1.0 - _ate(g, i) / _ate(a, i), len(g))
        g, a = placed(f"fusion_{mode}"), placed("fusion_all")
        if np.isfinite(g).any():
            out[f"{mode}_vs_all_ate_reduction_own_frames"] = _interval(
                lambda i, g=g, a=a: 1.0 - _ate(g, i) / _ate(a, i), len(g))
        minus(f"{mode}_minus_inliers_ate_m", mode, "inliers")
        if mode != "gamma":
            minus(f"{mode}_minus_gamma_ate_m", mode, "gamma")
        fused = inside(f"fusion_{mode}")
        out[f"{mode}_minus_localization_within_1m"] = _interval(
            lambda i, fused=fused: fused[i].mean() - alone[i].mean(), len(alone))
    return out


def _print_run(name: str, metrics: dict, paired: dict) -> None:
    print(f"\n{name}: {metrics['frames']} frames, {metrics['segments']} segment(s); per frame "
          f"beyond localization: odometry {1000 * metrics['s_per_frame']['odometry']:.0f} ms, "
          f"fusion {1000 * metrics['s_per_frame']['fusion']:.1f} ms; inlier gate "
          f"{metrics['min_inliers']:g}")
    print(f"{'trajectory':28s} {'ATE m':>7s} {'placed':>7s} {'≤0.25m,10°':>11s} {'≤1m,10°':>8s}")
    for key, label in ROWS.items():
        m = metrics[key]
        ate = "—" if m["ate_rmse_m"] is None else f"{m['ate_rmse_m']:.3f}"
        print(f"{label:28s} {ate:>7s} {100 * m['placed']:6.1f}% "
              f"{100 * m['within_0.25m_10deg']:10.1f}% {100 * m['within_1.0m_10deg']:7.1f}%")
    for key, (value, low, high) in paired.items():
        print(f"  {key}: {value:+.3f} [{low:+.3f}, {high:+.3f}]")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", type=Path, nargs="+")
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--target-precision", type=float, default=0.95)
    parser.add_argument("--min-inliers", type=int, default=None,
                        help="default: chosen on the model's training queries")
    parser.add_argument("--bridge", action=argparse.BooleanOptionalAction, default=track.BRIDGE,
                        help="odometry bridges over a frame where the next edge fails")
    parser.add_argument("--gate-model", type=Path, default=None,
                        help="a gate model of MODEL (`train --gate-out`) that accepts and "
                             "weighs the fixes, as `track --gate-model`")
    parser.add_argument("--pv-conf", default=None,
                        help="verify every candidate with this PV conf (a MODEL with the PV "
                             "feature needs it; `colour`: the colour check, no render)")
    parser.add_argument("--json", type=Path, default=Path("bench_track.json"))
    args = parser.parse_args()
    report = {"model": str(args.model), "gate_model": args.gate_model and str(args.gate_model),
              "target_precision": args.target_precision, "pv_conf": args.pv_conf,
              "bridge": args.bridge,
              "block_frames": BLOCK, "resamples": RESAMPLES, "runs": {}}
    for dataset in args.datasets:
        metrics = track.main(dataset, args.out / dataset.name, args.model,
                             target_precision=args.target_precision,
                             min_inliers=args.min_inliers, bridge=args.bridge,
                             gate_model=args.gate_model, pv=args.pv_conf is not None,
                             pv_conf=args.pv_conf or "default")
        if not metrics:
            raise SystemExit(f"{dataset}: no ground truth, nothing to measure")
        paired = comparisons(metrics["errors"])
        _print_run(dataset.name, metrics, paired)
        report["runs"][dataset.name] = {
            "dataset": str(dataset), "paired": paired,
            "metrics": {k: v for k, v in metrics.items() if k != "errors"}}
    args.json.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
