"""Does γ know when the pose is wrong, on buildings nobody tuned on? Train on one synthetic
building (seed), evaluate on others, with 95% bootstrap intervals over queries and paired
intervals of the difference to the inlier count; plus grouped K-fold on the training building.

    python scripts/bench_confidence_quality.py [--size large] [--train-seed 0]
        [--test-seeds 2 3] [--cv 5] [--jobs 2] [--out outputs/bench_confidence_quality]
        [--run SEED=RUN ...]

Buildings and runs are cached under OUT (a rerun resumes); `--run SEED=RUN` reads the
building of SEED from RUN instead, a finished `trustloc localize` run of it (default conf).
Prints the tables and the targets of the issue "Confidence that sees the whole candidate
set", and writes OUT/results.json.
No PV: the targets are about the candidates alone. The gate is each model's gate model of
`confidence.compare`'s default (`recalibrate`); the gate table's `[refit gate]` rows are the
same rankers gated by the earlier refitted gate model, as a control.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from confidence.compare import GATE_METHODS  # noqa: E402  (the targets' gate, then the control)

THRESHOLD = (1.0, 10.0)


def _table(out: Path, size: str, seed: int, jobs: int, runs: dict[int, Path]):
    from pipeline import localize
    from pipeline.runs import run_table
    from pipeline.synthetic import generate

    if seed in runs:
        return run_table(runs[seed])[1]
    building = out / "buildings" / f"{size}_seed{seed}"
    if not (building / "dataset.json").is_file():
        generate.main(building, size=size, seed=seed, overwrite=True)
    run = out / "runs" / f"{size}_seed{seed}"
    localize.main(building, run, jobs=jobs)
    return run_table(run)[1]


def _pct(v) -> str:
    return "—" if v is None else f"{100 * v:5.1f}"


def chosen_model(cv: dict) -> str:
    """The new model the targets are checked on, chosen before any test building is looked
    at: the best best-candidate PR-AUC in the training building's cross-validation (ties: the
    first listed, i.e. the simpler)."""
    new = [k for k in cv["ranking"] if k not in ("inliers", "full")]
    return max(new, key=lambda k: round(cv["ranking"][k]["pr_auc_best"]["value"] or 0, 6))


def targets(result: dict, best_name: str) -> list[str]:
    """The issue's targets on one test building for the model `best_name`, each said met or
    not."""
    from confidence.compare import control_name

    ranking, gate = result["ranking"], result["gate"]
    base = ranking["inliers"]["pr_auc_best"]["value"]
    need = max(0.05, (1 - base) / 2)
    new = ranking
    best = new[best_name]["pr_auc_best"]
    lo = best["difference_interval"][0]
    g_in, g_new = gate["inliers"]["0.9"], gate[best_name]["0.9"]
    acc_new, acc_in = new[best_name]["accuracy"]["value"], ranking["inliers"]["accuracy"]["value"]
    rows = [
        (f"best-candidate PR-AUC of {best_name} ≥ inliers + {100 * need:.1f} pts, paired "
         "interval above 0", best["difference"] >= need and lo > 0,
         f"{100 * best['difference']:+.1f} pts, interval low {100 * lo:+.1f}"),
        ("gate at 0.9 accepts ≥ 1.5× the inlier threshold's mapped share and ≥ 20%",
         g_new["accepted_mapped"] >= max(0.2, 1.5 * g_in["accepted_mapped"]),
         f"{_pct(g_new['accepted_mapped'])}% vs inliers {_pct(g_in['accepted_mapped'])}%"),
        ("realised precision ≥ 0.85 at target 0.9",
         g_new["precision"] is not None and g_new["precision"] >= 0.85,
         f"{_pct(g_new['precision'])}%"),
        ("no unmapped query accepted", not g_new["accepted_unmapped"],
         f"{_pct(g_new['accepted_unmapped'])}%"),
        ("γ reranking accuracy ≥ the inlier count's", acc_new >= acc_in,
         f"{_pct(acc_new)}% vs {_pct(acc_in)}%"),
    ]
    lines = [f"- [{'x' if ok else ' '}] {what}: {got}" for what, ok, got in rows]
    for method in GATE_METHODS[1:]:  # the same ranker gated by the control method
        control = gate.get(control_name(best_name, method), {}).get("0.9")
        if control:
            lines.append(f"- (control: the {method} gate at 0.9 accepts "
                         f"{_pct(control['accepted_mapped'])}% of mapped queries at "
                         f"{_pct(control['precision'])}% precision, "
                         f"{_pct(control['accepted_unmapped'])}% of unmapped)")
    return lines


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="large")
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--test-seeds", type=int, nargs="+", default=[2, 3])
    parser.add_argument("--cv", type=int, default=5, help="folds on the training building")
    parser.add_argument("--bootstrap", type=int, default=1000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_confidence_quality"))
    parser.add_argument("--run", action="append", default=[], metavar="SEED=RUN",
                        help="a finished run of the building of SEED to read instead")
    parser.add_argument("--report", action="store_true",
                        help="only print OUT/results.json again (no computation)")
    args = parser.parse_args(argv)
    try:
        args.runs = {int(s): Path(r) for s, _, r in (item.partition("=") for item in args.run)}
    except ValueError:
        parser.error(f"--run takes SEED=RUN, got {args.run}")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from core.jsonfile import read_json_object, write_json

    if args.report:
        results = read_json_object(args.out / "results.json", "benchmark results")
    else:
        results = _compute(args)
        write_json(args.out / "results.json", results)
    lines = render(results)
    (args.out / "results.md").write_text("\n".join(lines), encoding="utf-8")
    print("\n".join(lines))
    return results


def _compute(args) -> dict:
    from confidence.compare import CANDIDATE_MODELS, MONOTONE_MODELS, compare, cross_validate

    models = {**CANDIDATE_MODELS, **MONOTONE_MODELS}
    train = _table(args.out, args.size, args.train_seed, args.jobs, args.runs)
    results = {"size": args.size, "train_seed": args.train_seed, "threshold": THRESHOLD,
               "cv_folds": args.cv,
               "cv": cross_validate(train, THRESHOLD, args.cv, models, num_samples=args.bootstrap,
                                    gate_methods=GATE_METHODS),
               "test": {}}
    for seed in args.test_seeds:
        test = _table(args.out, args.size, seed, args.jobs, args.runs)
        results["test"][str(seed)] = compare(train, test, THRESHOLD, models,
                                             num_samples=args.bootstrap,
                                             gate_methods=GATE_METHODS)
    return results


def render(results: dict) -> list[str]:
    size, train_seed = results["size"], results["train_seed"]
    chosen = chosen_model(results["cv"])
    from pipeline.benchmark import comparison_section

    lines = comparison_section(f"{size} seed {train_seed}, grouped "
                               f"{results.get('cv_folds', 5)}-fold CV", results["cv"])
    lines += [f"The targets are checked on `{chosen}`: the best new model of this "
              "cross-validation, chosen before any test building is looked at.", ""]
    for seed, result in results["test"].items():
        lines += comparison_section(f"trained on {size} seed {train_seed}, tested on seed "
                                    f"{seed}", result)
        lines += [f"Targets on seed {seed} ({chosen}):", *targets(result, chosen), ""]
    return lines


if __name__ == "__main__":
    main()
