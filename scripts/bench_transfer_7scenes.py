"""Does a γ trained on synthetic buildings transfer to real frames? Train on a synthetic run
(every query), evaluate on the real 7-Scenes redkitchen frames of ../shared/data (dev-hard
split: database frames 0–249, queries 250–498 every 2nd), then recalibrate on N labelled
real queries and measure on the others.

    python scripts/bench_transfer_7scenes.py SYNTHETIC_RUN [--out outputs/bench_transfer]
        [--recalibrate 20] [--seeds 0 1 2 3 4] [--jobs 2] [--method sigmoid|beta|isotonic]
        [--split dev-hard|dev-hard-odd] [--train-threshold 1.0 10] [--conf default]

`--split dev-hard-odd` takes the frames 251–499 that dev-hard's every 2nd leaves out as the
queries: where a recalibration method is chosen before it is measured on dev-hard.
`--train-threshold M DEG` is what "right" means when γ is fitted on the synthetic run (1 m,
10° by default, the synthetic benchmarks' threshold; the real frames are judged at 0.25 m, 10°).

Prints a table and the issue's targets; writes OUT/results.json. Needs ../shared/data.
"""

from __future__ import annotations

import argparse
import logging
import sys
from copy import deepcopy
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SEVEN_SCENES = ROOT.parent / "shared" / "data" / "7scenes_redkitchen_0-499"
REAL_THRESHOLD = (0.25, 10.0)
MODELS = {"full": ("full", "logistic"), "all": ("all", "logistic"),
          "all/boosted": ("all", "boosted"), "all+projection": ("all+projection", "logistic"),
          "all+projection+plane": ("all+projection+plane", "logistic")}
FLOOR_DRAWS = 1000  # label draws for the ECE a perfectly calibrated γ would show


def _split_run(out: Path, jobs: int, split: str = "dev-hard", conf: str = "default") -> Path:
    from core.scripts import load_script
    from pipeline import localize

    module = load_script("make_7scenes_split")
    folder = out / f"7scenes_{split}"
    if not folder.is_dir():
        module.main(SEVEN_SCENES, folder, split, 1, 2)
    run = out / ("run_7scenes" if split == "dev-hard" else f"run_7scenes_{split}")
    localize.main(folder, run, conf=conf, jobs=jobs)
    return run


def _models(table, threshold):
    from confidence.table import extended
    from pipeline.train import _gate_curve, fit_on

    out = {}
    for name, (features, kind) in MODELS.items():
        out[name] = fit_on(extended(table), features, threshold, kind)
        _gate_curve(out[name], table, threshold)
    return out


def measure(real, models: dict, num_labelled: int, seeds: list[int],
            method: str = "sigmoid") -> dict:
    from confidence import metrics as cm
    from confidence.validation import bootstrap, finals
    from pipeline.calibrate import fit_recalibration

    scores = {"inliers": real.features["inliers"]}
    scores.update({n: m.gamma(real.matrix(m.features_), valid=real.valid)
                   for n, m in models.items()})
    result = {"ranking": bootstrap(real, scores, REAL_THRESHOLD, num_samples=1000)}
    for name, model in models.items():
        query, gamma, correct, _ = finals(real, scores[name], REAL_THRESHOLD)
        gamma0 = model.gate_for_precision(0.95)
        after, after_all, floor, unfitted = [], [], [], 0
        for seed in seeds:
            rng = np.random.default_rng(seed)
            chosen = rng.choice(np.unique(query), num_labelled, replace=False)
            labelled = np.isin(query, chosen)
            copy = deepcopy(model)
            if correct[labelled].all() or not correct[labelled].any():
                unfitted += 1  # every labelled final right (or wrong): no map to fit
            else:
                fit_recalibration(copy, real, scores[name], chosen, REAL_THRESHOLD, method,
                                  on="finals")
                mapped = copy.recalibrate(gamma[~labelled])
                after.append(cm.reliability(mapped, correct[~labelled])["ece"])
                floor.append(ece_floor(mapped, rng))
            # every posed candidate of the labelled queries: ten labels a query, not one
            copy = deepcopy(model)
            fit_recalibration(copy, real, scores[name], chosen, REAL_THRESHOLD, method)
            after_all.append(cm.reliability(copy.recalibrate(gamma[~labelled]),
                                            correct[~labelled])["ece"])
        result[name] = {
            "ece": cm.reliability(gamma, correct)["ece"],
            "gamma0_for_0.95": gamma0 if np.isfinite(gamma0) else None,
            "accepted_of_right": float((gamma[correct] >= gamma0).mean()) if correct.any()
            else None,
            "precision_accepted": float(correct[gamma >= gamma0].mean())
            if (gamma >= gamma0).any() else None,
            "median_gamma_right": float(np.median(gamma[correct])) if correct.any() else None,
            "ece_after_recalibration": {"num_labelled": num_labelled, "seeds": seeds,
                                        "method": method, "draws_unfitted": unfitted,
                                        "mean": float(np.mean(after)) if after else None,
                                        "max": float(np.max(after)) if after else None},
            "ece_after_recalibration_on_candidates": {"mean": float(np.mean(after_all)),
                                                      "max": float(np.max(after_all))},
            "ece_floor_after_recalibration": float(np.mean(floor)) if floor else None,
        }
    return result


def ece_floor(gamma: np.ndarray, rng: np.random.Generator) -> float:
    """The mean ECE a perfectly calibrated γ of these values shows on this many queries:
    labels drawn right with probability γ. The noise of the measure, below which no
    recalibration can be seen to go."""
    from confidence import metrics as cm

    labels = rng.random((FLOOR_DRAWS, len(gamma))) < gamma
    return float(np.mean([cm.reliability(gamma, y)["ece"] for y in labels]))


def report(result: dict) -> list[str]:
    r = result["ranking"]
    lines = ["| model | best PR-AUC [95%] | Δ vs inliers [95%] | ECE | accepts right at γ0(0.95) "
             "| median γ of right | ECE after recalibration (mean / max) | the same, fitted on "
             "every candidate of the labelled queries | ECE of a perfectly calibrated γ "
             "(noise floor) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in MODELS:
        m, b = result[name], r[name]["pr_auc_best"]
        lo, hi = b["interval"]
        dlo, dhi = b["difference_interval"]
        rec, rec_all = m["ece_after_recalibration"], m["ece_after_recalibration_on_candidates"]
        lines.append(f"| {name} | {100 * b['value']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | "
                     f"{100 * b['difference']:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}] | "
                     f"{m['ece']:.3f} | {_pct(m['accepted_of_right'])} | "
                     f"{m['median_gamma_right']:.2f} | {_num(rec['mean'])} / {_num(rec['max'])}"
                     f"{_unfitted(rec)} | {rec_all['mean']:.3f} / {rec_all['max']:.3f} | "
                     f"{_num(m['ece_floor_after_recalibration'])} |")
    base = r["inliers"]["pr_auc_best"]
    lines.append(f"| inliers | {100 * base['value']:.1f} | | | | | | | |")
    return lines


def _pct(v) -> str:
    return "—" if v is None else f"{100 * v:.1f}%"


def _num(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def _unfitted(rec: dict) -> str:
    """Draws whose labelled finals were all right (or all wrong): no map could be fitted."""
    n = rec.get("draws_unfitted", 0)
    return f" ({n} of {len(rec['seeds'])} draws with finals of one kind only: no map)" if n else ""


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("synthetic_run", type=Path)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_transfer"))
    parser.add_argument("--recalibrate", type=int, default=20)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--method", default="sigmoid", choices=["sigmoid", "beta", "isotonic"])
    parser.add_argument("--split", default="dev-hard", choices=["dev-hard", "dev-hard-odd"])
    parser.add_argument("--conf", default="default",
                        help="the localizer conf of the real frames' run (the synthetic run's own "
                        "should match it)")
    parser.add_argument("--train-threshold", type=float, nargs=2, default=[1.0, 10.0],
                        metavar=("M", "DEG"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not SEVEN_SCENES.is_dir():
        sys.exit(f"bench_transfer_7scenes: {SEVEN_SCENES} is missing")
    from core.jsonfile import write_json
    from pipeline.runs import run_table

    _, synthetic = run_table(args.synthetic_run)
    train_threshold = tuple(args.train_threshold)
    models = _models(synthetic, train_threshold)
    _, real = run_table(_split_run(args.out, args.jobs, args.split, args.conf))
    result = measure(real, models, args.recalibrate, args.seeds, args.method)
    result["split"], result["train_threshold"] = args.split, list(train_threshold)
    result["conf"] = args.conf
    # results.json for dev-hard with Platt trained at 1 m, 10°; results-{split}-{method}
    # [-trained{M}m{DEG}deg].json for the others
    stem = ("results" if (args.split, args.method) == ("dev-hard", "sigmoid")
            else f"results-{args.split}-{args.method}")
    if train_threshold != (1.0, 10.0):
        stem = f"{stem}-trained{train_threshold[0]:g}m{train_threshold[1]:g}deg"
    write_json(args.out / f"{stem}.json", result)
    lines = report(result)
    (args.out / f"{stem}.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return result


if __name__ == "__main__":
    main()
