"""`trustloc benchmark DATASET --out REPORT [--pv]`: the paper's experiments on one dataset.

Localize (with pose verification under --pv), train the confidence model at (1 m, 10°) on
the training split, evaluate it on the held-out split, and optionally evaluate the same model
unchanged on other datasets (generalization). Writes REPORT/report.md with the paper's numbers
beside ours, REPORT/metrics.json (the keys the README lists), the figures of `trustloc
evaluate` and the failure taxonomy of the most-inliers poses (REPORT/taxonomy/).
"""

from __future__ import annotations

import logging
from pathlib import Path

from core.atomic import atomic_write_text
from core.jsonfile import write_json

from . import evaluate, localize, report_html, taxonomy, train

logger = logging.getLogger("pipeline")

PAPER = {  # Ferranti et al. 2020 on InLoc (Table 1, Figs. 5-7): inliers, ours
    "auc_extended": (0.698, 0.750), "auc_best": (0.869, 0.912),
    "auc_by_threshold": {"1.5m_10deg": (0.871, 0.918), "1.0m_10deg": (0.869, 0.911),
                         "0.5m_10deg": (0.687, 0.768), "0.25m_10deg": (0.518, 0.568)},
    "ablation": {"full": 0.750, "inliers": 0.698, "inliers+db": 0.694,
                 "inliers+query": 0.740, "query+db": 0.723},
    "accuracy_no_pv": (0.495, 0.606), "accuracy_pv": (0.647, 0.667),
}


CV_FOLDS = 5  # the report's intervals come from grouped 5-fold cross-validation
TARGET_PRECISION = 0.95  # the gate of the report (evaluate's default) and of its site


def _verdict(name: str, row: dict) -> str:
    """What a paired interval of a difference to the inlier count allows one to say."""
    lo, hi = row["difference_interval"]
    interval = (f"{100 * row['difference']:+.1f} points, 95% interval "
                f"[{100 * lo:+.1f}, {100 * hi:+.1f}]")
    if lo > 0:
        return f"γ beats the inlier count on {name} ({interval})"
    if hi < 0:
        return f"γ is worse than the inlier count on {name} ({interval})"
    return f"γ and the inlier count do not differ on {name} beyond noise ({interval})"


def cv_section(cv: dict) -> list[str]:
    """The cross-validated comparison, said only as far as its intervals allow."""
    name = next(k for k in cv["ranking"] if k != "inliers")
    r, base = cv["ranking"][name], cv["ranking"]["inliers"]
    lines = ["", f"## Cross-validated ({cv['k']}-fold over {cv['num_queries']} queries, "
             "every query tested once; 95% bootstrap intervals over queries)", "",
             "| measure | inliers | γ | γ − inliers |", "| --- | --- | --- | --- |"]
    for key, label in (("pr_auc_best", "PR-AUC, best candidates"),
                       ("pr_auc_extended", "PR-AUC, extended"),
                       ("accuracy", "accuracy after reranking")):
        lo, hi = r[key]["difference_interval"]
        lines.append(f"| {label} | {_pct(base[key]['value'])} | {_pct(r[key]['value'])} | "
                     f"{100 * r[key]['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] |")
    lines += ["", _verdict("the best candidates' PR-AUC", r["pr_auc_best"]) + "; "
              + _verdict("accuracy", r["accuracy"]) + "."]
    return lines


def _interval(r: dict) -> str:
    lo, hi = r["interval"]
    return f"{_pct(r['value'])} [{_pct(lo)}, {_pct(hi)}]"


def _difference(r: dict) -> str:
    if r["difference"] is None:
        return "—"
    lo, hi = r["difference_interval"]
    return f"{100 * r['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def comparison_section(title: str, result: dict) -> list[str]:
    """Markdown tables of `confidence.compare.compare`/`cross_validate`: each model's ranking
    metrics with intervals and paired differences to the inlier count, and its gate at each
    target precision (mapped and unmapped queries accepted, realised precision)."""
    lines = [f"## {title}", "",
             "| model | best PR-AUC [95%] | Δ vs inliers [95%] | extended PR-AUC | "
             "accuracy 1 m 10° | Δ accuracy | AURC |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in result["ranking"].items():
        aurc = r["aurc"]["value"]
        lines.append(f"| {name} | {_interval(r['pr_auc_best'])} | "
                     f"{_difference(r['pr_auc_best'])} | {_pct(r['pr_auc_extended']['value'])} | "
                     f"{_interval(r['accuracy'])} | {_difference(r['accuracy'])} | "
                     f"{'—' if aurc is None else f'{aurc:.3f}'} |")
    lines += ["", "| model | target | γ0 (train) | accepted mapped | precision | "
              "accepted unmapped |", "| --- | --- | --- | --- | --- | --- |"]
    for name, by_target in result["gate"].items():
        for target, g in by_target.items():
            threshold = g.get("threshold")
            lines.append(f"| {name} | {target} | "
                         f"{'—' if threshold is None else f'{threshold:.3f}'} | "
                         f"{_pct(g['accepted_mapped'])} | {_pct(g['precision'])} | "
                         f"{_pct(g['accepted_unmapped'])} |")
    return lines + [""]


def _cross_building(run: Path, other_run: Path) -> dict:
    """Every candidate model (`confidence.compare`) trained on all of `run`'s queries and
    tested on `other_run`'s, beside the inlier count, with intervals."""
    from confidence.candidate_set import DEFAULT_THRESHOLD
    from confidence.compare import compare

    from .runs import run_table

    return compare(run_table(run)[1], run_table(other_run)[1], DEFAULT_THRESHOLD)


def _held_out(dataset: str | Path, format: str | None) -> list[str]:  # noqa: A002
    """The queries `train.main`'s default split holds out, which the site shows: PV keeps
    their images (a query it does not keep is rendered by the site, as before)."""
    from confidence.table import TEST_SHARE, held_out_queries

    from .datasets import load_dataset

    return sorted(held_out_queries(load_dataset(dataset, format).query_names(), TEST_SHARE, 0))


def _site(run: Path, out: Path, model_path: Path, pv: bool) -> Path:
    """`trustloc inspect` of the held-out queries, gated at the report's target precision."""
    from confidence.model import load_model
    from confidence.table import model_held_out

    from . import inspection
    from .runs import open_run

    held_out = sorted(model_held_out(load_model(model_path), open_run(run)[0].query_names()))
    return inspection.main(run, out, model=model_path, queries=held_out, pv=pv,
                           target_precision=TARGET_PRECISION)


def main(dataset: str | Path, out: str | Path, pv: bool = False, jobs: int = 1,
         conf: str = "default", generalize: list[tuple[str, Path, str]] | None = None,
         format: str | None = None, pv_conf: str = "default") -> dict:  # noqa: A002
    """`generalize`: (name, dataset, localizer conf) to evaluate the trained model on;
    `pv_conf`: DensePV's preset, or `colour` for the colour check (with `pv`)."""
    out = Path(out)
    run = out / "run"
    loc = localize.main(dataset, run, conf=conf, pv=pv, jobs=jobs, format=format,
                        pv_conf=pv_conf, pv_images=pv and _held_out(dataset, format))
    model_path = out / "model.json"
    train.main(run, model_path, features="full")
    metrics = evaluate.main(run, model_path, out / "eval", cv=CV_FOLDS)
    metrics["localization"] = loc
    found = taxonomy.main(run, out / "taxonomy")
    metrics["taxonomy"] = {k: v for k, v in found.items() if k != "failures"}
    metrics["timing_s_per_query"] = {**loc.get("timing_s_per_query", {}),
                                     **metrics.get("timing_s_per_query", {})}
    metrics["pv_conf"] = pv_conf if pv else None
    metrics["site"] = str(_site(run, out / "site", model_path, pv))
    if generalize:
        metrics["generalization"] = {}
        for name, other, other_conf in generalize:
            other_run = out / "generalization" / name / "run"
            localize.main(other, other_run, conf=other_conf, jobs=jobs)
            result = evaluate.main(other_run, model_path, out / "generalization" / name / "eval",
                                 split="all")
            metrics["generalization"][name] = {
                "auc_best": result["auc"]["best"], "auc_extended": result["auc"]["extended"],
                "accuracy": result["accuracy_test"]["no_pv"],
                "compare": _cross_building(run, other_run)}
    write_json(out / "metrics.json", metrics)
    text = report(metrics, dataset)
    atomic_write_text(out / "report.md", text)
    report_html.write(out, text, f"trustloc benchmark: {dataset}")
    logger.info("wrote %s", out / "report.md")
    return metrics


def precision_counts(gate: dict) -> str:
    """' (12 of 15; 95% interval 55–93%)' after a gate's precision: how much a precision on
    a few dozen held-out queries says ('' where nothing was accepted)."""
    if not gate.get("precision_interval"):
        return ""
    low, high = gate["precision_interval"]
    return (f" ({gate['correct']} of {gate['accepted']}; 95% interval "
            f"{100 * low:.0f}–{100 * high:.0f}%)")


def _pct(value) -> str:
    return "—" if value is None else f"{100 * value:.1f}%"


def report(m: dict, dataset) -> str:
    lines = [f"# trustloc benchmark: {dataset}", "",
             f"{m['num_test_queries']} held-out queries, {m['num_test_candidates']} candidates "
             "in their extended set; the model is trained at (1 m, 10°) on the other 75% of "
             "the queries. The paper's numbers are on InLoc; ours are on this dataset.", "",
             "## PR-AUC (the paper's Fig. 5, Section 6.1)", "",
             "| set | paper: inliers | paper: ours | inliers | γ | AP (inliers / γ) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for key in ("extended", "best"):
        p_in, p_ours = PAPER[f"auc_{key}"]
        auc, ap = m["auc"][key], m["average_precision"][key]
        lines.append(f"| {key} | {_pct(p_in)} | {_pct(p_ours)} | {_pct(auc['inliers'])} | "
                     f"{_pct(auc['confidence'])} | {_pct(ap['inliers'])} / "
                     f"{_pct(ap['confidence'])} |")
    lines += ["", "## AUC by threshold, best candidates, trained at 1 m (Table II)", "",
              "| threshold | paper: inliers | paper: ours | inliers | γ |",
              "| --- | --- | --- | --- | --- |"]
    for key, (p_in, p_ours) in PAPER["auc_by_threshold"].items():
        row = m["auc_by_threshold"][key]
        lines.append(f"| {key} | {_pct(p_in)} | {_pct(p_ours)} | {_pct(row['inliers'])} | "
                     f"{_pct(row['confidence'])} |")
    lines += ["", "## Ablation, extended test set (Table III; beyond it, the candidate-set "
              "features)", "", "| features | paper | ours |", "| --- | --- | --- |"]
    for key in [*PAPER["ablation"], *(k for k in m["ablation"] if k not in PAPER["ablation"])]:
        lines.append(f"| {key} | {_pct(PAPER['ablation'].get(key))} | "
                     f"{_pct(m['ablation'].get(key))} |")
    acc = m["accuracy_test"]
    lines += ["", "## Accuracy at (1 m, 10°) on the held-out queries (Table IV)", "",
              "| ranking | paper: InLoc | paper: ours | InLoc-style | γ | oracle |",
              "| --- | --- | --- | --- | --- | --- |"]
    if "no_pv" in acc:
        a = acc["no_pv"]
        lines.append(f"| without PV (inliers vs γ) | {_pct(PAPER['accuracy_no_pv'][0])} | "
                     f"{_pct(PAPER['accuracy_no_pv'][1])} | {_pct(a['inliers'])} | "
                     f"{_pct(a['confidence'])} | {_pct(a['oracle'])} |")
    if "pv" in acc:
        a = acc["pv"]
        pv_name = "PV" if m.get("pv_conf") in (None, "default") else f"PV `{m['pv_conf']}`"
        lines.append(f"| with {pv_name} (PV vs γ with PV) | {_pct(PAPER['accuracy_pv'][0])} | "
                     f"{_pct(PAPER['accuracy_pv'][1])} | {_pct(a['pv'])} | "
                     f"{_pct(a['confidence+pv'])} | {_pct(acc.get('oracle'))} |")
    if "pv_feature" in m:
        lines += ["", "## PV score as a fourth feature (Fig. 6)", "",
                  "| set | inliers | full | full+pv |", "| --- | --- | --- | --- |"]
        for key, row in m["pv_feature"].items():
            lines.append(f"| {key} | {_pct(row['inliers'])} | {_pct(row['full'])} | "
                         f"{_pct(row['full+pv'])} |")
    cal, gate = m["calibration"], m["gate"]
    lines += ["", "## Beyond the paper: calibration and the gate", "",
              f"Expected calibration error {cal['ece']:.3f}, Brier score {cal['brier']:.3f} "
              "(reliability.png).", "",
              f"Gate for a target precision of {gate['target_precision']}: γ0 = "
              f"{gate['gamma0'] if gate['gamma0'] is None else round(gate['gamma0'], 3)} "
              f"(chosen on the {gate['chosen_on']} queries); on the held-out queries the "
              f"accepted poses are {_pct(gate['precision'])} correct"
              f"{precision_counts(gate)} and "
              f"{_pct(gate['accepted_fraction'])} of the queries are accepted; "
              f"{_pct(gate.get('unmapped_accepted_fraction'))} of the unmapped queries are "
              "accepted (risk_coverage.png)."]
    if m.get("generalization"):
        lines += ["", "## Generalization: the same model, unchanged (Section 6.6)", "",
                  "| dataset | AUC best: inliers | AUC best: γ | accuracy: inliers | "
                  "accuracy: γ |", "| --- | --- | --- | --- | --- |"]
        for name, g in m["generalization"].items():
            lines.append(f"| {name} | {_pct(g['auc_best']['inliers'])} | "
                         f"{_pct(g['auc_best']['confidence'])} | "
                         f"{_pct(g['accuracy']['inliers'])} | "
                         f"{_pct(g['accuracy']['confidence'])} |")
        for name, g in m["generalization"].items():
            if "compare" in g:
                lines += ["", *comparison_section(
                    f"Generalization to {name}: every candidate model, trained on all of "
                    "this dataset's queries (95% bootstrap intervals over the other's)",
                    g["compare"])]
    if "cross_validation" in m:
        lines += cv_section(m["cross_validation"])
    if "taxonomy" in m:
        lines += ["", *taxonomy.report(m["taxonomy"]).splitlines()]
    timing = m.get("timing_s_per_query", {})
    if timing:
        lines += ["", "## Time per query (the paper: PV 47 s, confidence milliseconds)", "",
                  "| stage | ms |", "| --- | --- |"]
        lines += [f"| {k} | {1000 * v:.1f} |" for k, v in timing.items()]
    if "site" in m:
        lines += ["", f"The held-out queries one by one (why each pose was chosen, accepted or "
                  f"rejected): {m['site']}"]
    lines += ["", "Figures (in eval/): pr_extended.png, pr_best.png, accuracy_vs_threshold.png, "
              "feature_histograms.png, coverage_example.png, reliability.png, "
              "risk_coverage.png" + (", pv_feature.png" if "pv_feature" in m else "") + ".",
              ""]
    return "\n".join(lines)
