"""The colour check (`--pv-conf colour`: the candidate's database RGB-D projected at its pose,
the share of samples whose chroma agrees with the query's; no rendering) on buildings nobody
tuned on: the choice by colour against the most-inliers choice, and confidence models that
take the colour score as their `pv` feature against the same models without it and the best
model without PV, trained on one run and tested on the others (bootstrap intervals over
queries and the gate at each target precision, as `bench_confidence_quality.py`).

    python scripts/bench_colour_check.py --train RUN --test RUN [RUN ...]
        [--out outputs/bench_colour_check.json] [--bootstrap 1000]

Each RUN is a `trustloc localize BUILDING --out RUN --pv --pv-conf colour` (default conf).
Prints the tables and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

THRESHOLD = (1.0, 10.0)
MODELS = {"full": ("full", "logistic"), "full+colour": ("full+pv", "logistic"),
          "all": ("all", "logistic"), "all+colour": ("all+pv", "logistic"),
          "all+projection+plane": ("all+projection+plane", "logistic")}


def choices(run: Path) -> dict[str, float]:
    """The run's accuracy at 1 m, 10° of the oracle, the most inliers and the colour check."""
    accuracy = json.loads((run / "metrics.json").read_text())["accuracy"]
    return {name: accuracy[key]["1.0m_10deg"] for name, key in
            (("oracle", "oracle"), ("most inliers", "inliers"), ("colour", "pv"))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=Path, required=True)
    parser.add_argument("--test", type=Path, nargs="+", required=True)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_colour_check.json"))
    parser.add_argument("--bootstrap", type=int, default=1000)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from confidence.compare import compare
    from pipeline.benchmark import comparison_section
    from pipeline.run_folder import RUN_INFO
    from pipeline.runs import run_table

    for run in [args.train, *args.test]:
        info = json.loads((run / RUN_INFO).read_text()) if (run / RUN_INFO).is_file() else {}
        if info.get("pv_conf") != "colour" or info.get("pv_mode") != "full":
            parser.error(f"{run}: not localized with --pv --pv-conf colour (its {RUN_INFO} "
                         f"says pv {info.get('pv_mode')}, conf {info.get('pv_conf')})")
    train = run_table(args.train)[1]
    results = {"train": str(args.train), "threshold": THRESHOLD, "test": {}}
    lines = []
    for run in args.test:
        result = compare(train, run_table(run)[1], THRESHOLD, MODELS,
                         num_samples=args.bootstrap)
        result["choices"] = choices(run)
        results["test"][str(run)] = result
        lines += comparison_section(f"trained on {args.train}, tested on {run}", result)
        lines += ["accuracy at 1 m, 10° of each query's choice: " + ", ".join(
            f"{k} {100 * v:.1f}%" for k, v in result["choices"].items()), ""]
    print("\n".join(lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
