"""The PV cascade against full PV: renders (PV calls) per query, PV time per query, and the
accuracy at (1 m, 10°), ROC AUC and AP of the final γ, the share of queries accepted and the
precision realised, for γ without PV, γ with full PV and the cascade at several margins and
rival ratios (`confidence.cascade`). Prints a table, writes JSON.

    python scripts/bench_pv_cascade.py --train RUN0 --test RUN2 RUN3 --out DIR
        [--margins 0.1 0.2 0.3] [--rival-ratios 0.5 0.7 1] [--target-precision 0.9]
        [--sequential [--stop-gammas 0.5] [--max-verified 6] [--max-drops 1]] [--colour R]

Every run must be localized with `--pv` (every candidate verified). Two models are fitted on
RUN0's training split, one without PV (`--features`, default `all`) and one with (`+pv`),
each with its γ0 for the target precision on its training queries. On each test run the
cascade's choices follow from the scores full PV already computed (a candidate's PV score does
not depend on which others are verified); with the default rule the cascade is also run for
real (`localize --pv cascade` on a copy of the run without its PV scores), its PV time
measured and its final poses checked to be the simulated ones.

`--sequential` adds the sequential cascade (`localize --pv sequential`) at each of
`--stop-gammas` × `--max-verified` × `--max-drops`, replayed on full PV's scores the same way
(what it verifies next depends only on the scores before), its default rule run for real.

`--colour R` adds the cascade whose first stage is the colour check of every candidate: each
run is copied and verified with `--pv-conf colour` (no render; into OUT), a third model
(`+pv`) is fitted on RUN0's copy, and its γ decides what to render; rival ratio R is the rule
also run for real (with the default margin). With `--sequential` too, the sequential cascade
ordered by that γ as well (its default rule run for real).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from confidence import cascade  # noqa: E402
from confidence.metrics import average_precision, roc_auc  # noqa: E402
from confidence.model import load_model  # noqa: E402
from confidence.stage import final_poses  # noqa: E402
from confidence.table import gamma_of  # noqa: E402
from pipeline import localize, train  # noqa: E402
from pipeline.runs import read_run_candidates, run_table  # noqa: E402
from verification.verify import read_scores  # noqa: E402


def _models(train_run: Path, out: Path, features: str, target: float, colour: bool = False):
    paths = {"without": out / "model.json", "with": out / "model_pv.json"}
    runs = {"without": train_run, "with": train_run}
    if colour:
        paths["colour"], runs["colour"] = out / "model_colour.json", _colour_copy(train_run, out)
    for key, path in paths.items():
        if not path.is_file():
            train.main(runs[key], path, features=features + ("" if key == "without" else "+pv"))
    models = {k: load_model(p) for k, p in paths.items()}
    return paths, models, {k: m.gate_for_precision(target) for k, m in models.items()}


# what a real cascade run's copy keeps once it has been read
REAL_RUN_KEPT = {"metrics.json", "queries.jsonl", "run.json", "pv.h5", "results.txt",
                 "results_all.txt", "results_pv.txt", "results_inliers.txt"}


def _copy_without_pv(run: Path, out: Path) -> dict:
    """`run` copied to `out` (replacing it) without its PV scores; returns its record."""
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(run, out, ignore=shutil.ignore_patterns(
        "pv.h5", "pv.journal", "results_pv.txt", localize.FIRST_STAGE))
    return json.loads((run / "run.json").read_text())


def _colour_copy(run: Path, out: Path) -> Path:
    """A copy of `run`'s stages under `out`, verified with the colour check (made once)."""
    copy = out / f"{run.name}-colour"
    if not (copy / "pv.h5").is_file():
        info = _copy_without_pv(run, copy)
        localize.main(info["dataset"], copy, conf=info["conf"], pv=True, pv_conf="colour")
    return copy


def _summary(finals, table, renders: float, pv_seconds: float | None) -> dict:
    """Accuracy, AUC/AP of the final γ, accepted share and precision over every query."""
    right = table.labels()
    row_of = {(str(q), int(r)): i for i, (q, r) in enumerate(zip(table.query, table.rank,
                                                                 strict=True))}
    correct = np.array([f.candidate is not None and bool(right[row_of[(q, f.rank)]])
                        for q, f in sorted(finals.items())])
    gamma = np.array([f.gamma for _, f in sorted(finals.items())])
    accepted = np.array([f.accepted for _, f in sorted(finals.items())])
    return {"renders_per_query": renders, "pv_s_per_query": pv_seconds,
            "correct": int(correct.sum()), "queries": len(correct),
            "accuracy_1m_10deg": float(correct.mean()), "roc_auc": roc_auc(gamma, correct),
            "ap": average_precision(gamma, correct), "accepted": float(accepted.mean()),
            "precision": float(correct[accepted].mean()) if accepted.any() else None,
            "right_per_query": correct}


def _with_differences(rows: dict, samples: int = 1000, seed: int = 0) -> dict:
    """Each row's queries right minus full PV's, with its 95% paired bootstrap interval over
    queries (the per-query columns dropped)."""
    full = rows["γ with full PV"]["right_per_query"]
    draws = np.random.default_rng(seed).integers(len(full), size=(samples, len(full)))
    for row in rows.values():
        right = row.pop("right_per_query")
        differences = (right[draws].astype(int) - full[draws]).sum(axis=1)
        lo, hi = np.percentile(differences, [2.5, 97.5])
        row["right_vs_full_pv"] = {"difference": int(right.sum()) - int(full.sum()),
                                   "interval_95": [int(lo), int(hi)]}
    return rows


def _real_cascade(run: Path, out: Path, paths, target: float, rule: tuple,
                  first: str = "without", mode: str = "cascade"):
    """`localize --pv MODE` (its first model `paths[first]`, `rule` the mode's options) on a
    copy of `run` without its PV scores: its final poses (query → rank) and its PV seconds
    per query. Of the copy only its results are kept (`REAL_RUN_KEPT`): its localizer stages
    are the run's, 1–2 GB a large building, and a rerun makes the copy anew."""
    info = _copy_without_pv(run, out)
    metrics = localize.main(info["dataset"], out, conf=info["conf"], pv=mode,
                            model=paths[first], pv_model=paths["with"], target_precision=target,
                            **dict(zip(localize.CASCADE_OPTIONS[mode], rule, strict=True)))
    chosen = {}
    for line in (out / "queries.jsonl").read_text().splitlines():
        record = json.loads(line)
        chosen[record["query"]] = record["chosen_rank"]
    for path in out.iterdir():
        if path.name not in REAL_RUN_KEPT:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    return chosen, metrics["timing_s_per_query"]["pv"], metrics["pv_cascade"]


def _cascade_row(table, candidates, scores, gamma, first_gamma0, models, gamma0, rule):
    """The cascade of `rule` whose first γ is `gamma` (held to `first_gamma0`), its choices
    from full PV's `scores`: (final poses, its summary row)."""
    return _plan_row(table, candidates, scores, gamma, first_gamma0, models, gamma0,
                     cascade.to_verify(table, gamma, candidates, first_gamma0, *rule))


def _sequential_row(table, candidates, scores, gamma, first_gamma0, models, gamma0, rule):
    """`_cascade_row` of the sequential cascade of `rule` (stop γ, most renders, max drop)."""
    plans = cascade.sequential_plans(table, gamma, candidates, models["with"], *rule)
    return _plan_row(table, candidates, scores, gamma, first_gamma0, models, gamma0,
                     {q: p.replay(scores[q]) for q, p in plans.items()})


def _plan_row(table, candidates, scores, gamma, first_gamma0, models, gamma0, plan):
    """The final poses when `plan` (query → ranks) was verified, full PV's `scores` theirs,
    and the summary row."""
    names = sorted(candidates)
    partial = {q: {r: scores[q][r] for r in plan[q]} for q in names}
    finals, _, _ = cascade.cascade_final_poses(
        cascade.with_pv(table, partial), candidates, gamma, first_gamma0, models["with"],
        gamma0["with"], plan)
    return finals, _summary(finals, table, sum(map(len, plan.values())) / len(names), None)


def _checked_real_run(row, finals, run, out, paths, target, rule, first="without",
                      mode="cascade") -> None:
    chosen, pv_time, _ = _real_cascade(run, out, paths, target, rule, first, mode)
    row["pv_s_per_query"] = pv_time
    row["real_run_identical"] = chosen == {q: f.rank for q, f in finals.items()}


def bench_run(run: Path, out: Path, paths, models, gamma0, rules, target,
              colour_ratio: float | None = None, sequential: list | None = None) -> dict:
    """Every path's summary row on `run`, each with its difference to full PV."""
    return _with_differences(_bench_rows(run, out, paths, models, gamma0, rules, target,
                                         colour_ratio, sequential))


def _bench_rows(run: Path, out: Path, paths, models, gamma0, rules, target,
                colour_ratio: float | None, sequential: list | None) -> dict:
    table = run_table(run)[1]
    names = sorted(set(table.query.tolist()))
    candidates = read_run_candidates(run, names)
    scores, seconds = read_scores(run / "pv.h5", names)
    gamma = gamma_of(models["without"], table)
    posed = float(table.has_pose.sum()) / len(names)
    full_seconds = float(np.mean([seconds[q] for q in names]))
    rows = {"γ without PV": _summary(final_poses(table, candidates, models["without"],
                                                 gamma0["without"])[0], table, 0.0, 0.0),
            "γ with full PV": _summary(final_poses(table, candidates, models["with"],
                                                   gamma0["with"])[0], table, posed,
                                       full_seconds)}

    def add(mode: str, mode_rules, real_rule: tuple, first: str, first_gamma) -> None:
        """A row for each rule of `mode` whose first γ is `first_gamma` (model `first`);
        `real_rule` also run for real."""
        row_of, name = ((_cascade_row, lambda r: f"cascade m={r[0]:g} r={r[1]:g}")
                        if mode == "cascade" else
                        (_sequential_row, lambda r: f"sequential {_sequential_name(r)}"))
        prefix, folder = ("", mode) if first == "without" else (f"{first} ", f"{mode}-{first}")
        for rule in mode_rules:
            finals, row = row_of(table, candidates, scores, first_gamma, gamma0[first], models,
                                 gamma0, rule)
            if rule == real_rule:
                _checked_real_run(row, finals, run, out / folder, paths, target, rule, first,
                                  mode)
            rows[prefix + name(rule)] = row

    add("cascade", rules, (cascade.DEFAULT_MARGIN, cascade.DEFAULT_RIVAL_RATIO), "without",
        gamma)
    add("sequential", sequential or [], cascade.DEFAULT_SEQUENTIAL, "without", gamma)
    if colour_ratio is None:
        return rows
    first = cascade.with_pv(table, read_scores(_colour_copy(run, out) / "pv.h5", names)[0])
    rows["γ with the colour check"] = _summary(
        final_poses(first, candidates, models["colour"], gamma0["colour"])[0], table, 0.0, 0.0)
    gamma = gamma_of(models["colour"], first)
    add("cascade", rules, (cascade.DEFAULT_MARGIN, colour_ratio), "colour", gamma)
    add("sequential", sequential or [], cascade.DEFAULT_SEQUENTIAL, "colour", gamma)
    return rows


def _sequential_name(rule: tuple) -> str:
    """A sequential rule's row name (its max drop only where it is a condition)."""
    stop_gamma, most, max_drop = rule
    return f"g={stop_gamma:g} n={most}" + (f" d={max_drop:g}" if max_drop < 1 else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=Path, required=True)
    parser.add_argument("--test", type=Path, nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--features", default="all")
    parser.add_argument("--margins", type=float, nargs="+", default=[0.1, 0.2, 0.3])
    parser.add_argument("--rival-ratios", type=float, nargs="+", default=[0.5, 0.7, 1.0])
    parser.add_argument("--target-precision", type=float, default=0.9)
    parser.add_argument("--sequential", action="store_true",
                        help="also the sequential cascade (`--pv sequential`) at each stop γ "
                             "and most renders; the defaults' rule is run for real")
    parser.add_argument("--stop-gammas", type=float, nargs="+", default=[0.5])
    parser.add_argument("--max-verified", type=int, nargs="+", default=[6])
    parser.add_argument("--max-drops", type=float, nargs="+", default=[1.0])
    parser.add_argument("--colour", type=float, default=None, metavar="R",
                        help="also the cascade whose first stage is the colour check; its "
                             "rule with rival ratio R is run for real")
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)
    paths, models, gamma0 = _models(args.train, args.out, args.features, args.target_precision,
                                    args.colour is not None)
    rules = sorted({(m, r) for m in args.margins for r in args.rival_ratios}
                   | {(cascade.DEFAULT_MARGIN, cascade.DEFAULT_RIVAL_RATIO)}
                   | ({(cascade.DEFAULT_MARGIN, args.colour)} if args.colour is not None
                      else set()))
    sequential = sorted({(g, n, d) for g in args.stop_gammas for n in args.max_verified
                         for d in args.max_drops} | {cascade.DEFAULT_SEQUENTIAL}
                        ) if args.sequential else None
    results = {run.name: bench_run(run, args.out / run.name, paths, models, gamma0, rules,
                                   args.target_precision, args.colour, sequential)
               for run in args.test}
    print(f"γ0 without PV {gamma0['without']:.3f}, with PV {gamma0['with']:.3f} "
          f"(target precision {args.target_precision} on {args.train.name}'s training queries)")
    print(f"{'run':16s} {'path':28s} {'renders/q':>9s} {'PV s/q':>7s} {'acc':>6s} "
          f"{'right':>7s} {'vs full [95%]':>14s} {'ROC AUC':>8s} {'AP':>6s} {'accepted':>9s} "
          f"{'precision':>9s}")
    for run, rows in results.items():
        for path, r in rows.items():
            seconds = "" if r["pv_s_per_query"] is None else f"{r['pv_s_per_query']:.3f}"
            cells = [f"{100 * r['accuracy_1m_10deg']:5.1f}%",
                     f"{r['correct']:3d}/{r['queries']:<3d}",
                     "{:+4d} [{:+d}, {:+d}]".format(r["right_vs_full_pv"]["difference"],
                                                    *r["right_vs_full_pv"]["interval_95"]),
                     "   -" if r["roc_auc"] is None else f"{r['roc_auc']:8.3f}",
                     "   -" if r["ap"] is None else f"{r['ap']:6.3f}",
                     f"{100 * r['accepted']:8.1f}%",
                     "   -" if r["precision"] is None else f"{100 * r['precision']:8.1f}%"]
            print(f"{run:16s} {path:28s} {r['renders_per_query']:9.2f} {seconds:>7s} "
                  + " ".join(cells)
                  + ("" if "real_run_identical" not in r else
                     f"  real run {'identical' if r['real_run_identical'] else 'DIFFERS'}"))
    (args.out / "bench_pv_cascade.json").write_text(json.dumps(
        {"train": str(args.train), "features": args.features,
         "target_precision": args.target_precision, "gamma0": gamma0,
         "results": results}, indent=1))
    print(f"wrote {args.out / 'bench_pv_cascade.json'}")


if __name__ == "__main__":
    main()
