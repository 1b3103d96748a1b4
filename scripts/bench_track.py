"""Sequence mode on a dataset with RGB-D queries (7-Scenes): `trustloc track` once, then the
trajectory error of localization alone, odometry alone and the three fusions side by side,
with the time per frame beyond localization. Prints a table and writes JSON.

    python scripts/bench_track.py DATASET --model MODEL.json --out RUN
        [--target-precision 0.95] [--json bench_track.json]

RUN is a run folder (a rerun reuses its candidates and its odometry.jsonl; remove
odometry.jsonl to time the odometry again).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import track  # noqa: E402

ROWS = {"localization": "localization alone", "odometry": "odometry alone (first fix)",
        "fusion_all": "fusion, every fix", "fusion_inliers": "fusion, fixes by inliers",
        "fusion_gamma": "fusion, fixes by γ"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--target-precision", type=float, default=0.95)
    parser.add_argument("--min-inliers", type=int, default=None,
                        help="default: chosen on the model's training queries")
    parser.add_argument("--json", type=Path, default=Path("bench_track.json"))
    args = parser.parse_args()
    metrics = track.main(args.dataset, args.out, args.model,
                         target_precision=args.target_precision, min_inliers=args.min_inliers)
    if not metrics:
        raise SystemExit(f"{args.dataset}: no ground truth, nothing to measure")
    print(f"{metrics['frames']} frames, {metrics['segments']} segment(s); per frame beyond "
          f"localization: odometry {1000 * metrics['s_per_frame']['odometry']:.0f} ms, fusion "
          f"{1000 * metrics['s_per_frame']['fusion']:.1f} ms")
    print(f"{'trajectory':28s} {'ATE m':>7s} {'placed':>7s} {'≤0.25m,10°':>11s} {'≤1m,10°':>8s}")
    for key, label in ROWS.items():
        m = metrics[key]
        ate = "—" if m["ate_rmse_m"] is None else f"{m['ate_rmse_m']:.3f}"
        print(f"{label:28s} {ate:>7s} {100 * m['placed']:6.1f}% "
              f"{100 * m['within_0.25m_10deg']:10.1f}% {100 * m['within_1.0m_10deg']:7.1f}%")
    args.json.write_text(json.dumps({"dataset": str(args.dataset), "model": str(args.model),
                                     "target_precision": args.target_precision,
                                     "metrics": metrics}, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
