"""`trustloc localize DATASET --out RUN`: the top-k candidates of every query, InLoc's
inlier-count choice, optionally pose verification (`--pv`: of every candidate; `--pv cascade`:
only where γ without PV is unsure, `confidence.cascade`), and with `--model` the final pose
of every query after reranking by γ, its γ, and whether it is accepted.

Writes RUN/candidates.h5, RUN/results_inliers.txt, RUN/results_pv.txt (with --pv), and with
a model RUN/results.txt (accepted poses), RUN/results_all.txt (every final pose) and
RUN/queries.jsonl; RUN/metrics.json where ground truth exists; RUN/submission.txt for the
benchmarks that withhold it (InLoc, Aachen)."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Collection
from pathlib import Path

import h5py

from confidence.cascade import (
    DEFAULT_MARGIN,
    DEFAULT_MAX_DROP,
    DEFAULT_MAX_VERIFIED,
    DEFAULT_STOP_GAMMA,
    check_cascade,
    check_sequential,
    default_rival_ratio,
)
from confidence.gate import check_gate, check_target_precision, resolve_gate
from confidence.stage import FinalPose, final_poses
from core.atomic import atomic_write_text
from core.jsonfile import dumps, write_json
from core.pose import write_poses
from localizer import localize as localizer_stage
from localizer.candidate import (
    Candidate,
    pick_by_inliers,
    pick_by_score,
    read_error,
    read_timings,
)
from verification import verify

from .datasets import DatasetError, open_dataset
from .metrics import accuracy, localization_metrics, median_error
from .run_folder import RESULTS, RUN_INFO
from .runs import candidate_table, check_pv_conf, read_run_candidates

logger = logging.getLogger("pipeline")

PV_MODES = ("full", "cascade", "sequential")
# the PV modes that verify where a model is unsure, each with its rule's options (of `main`)
CASCADE_OPTIONS = {"cascade": ("pv_margin", "pv_rival_ratio"),
                   "sequential": ("pv_stop_gamma", "pv_max_verified", "pv_max_drop")}
CASCADES = tuple(CASCADE_OPTIONS)
# the folder of a cascade's first-stage scores (the colour check of every candidate: its own
# pv.h5 and journal, resumed as the verification's are)
FIRST_STAGE = "cascade-first"
# queries.jsonl's name for that score, beside DensePV's `pv` of the candidates rendered
FIRST_STAGE_FEATURE = "first_stage_pv"


def _pv_mode(pv: bool | str | None) -> str | None:
    """None (no PV), 'full' (every candidate; also `True`), 'cascade' or 'sequential'."""
    if pv is None or pv is False:
        return None
    if pv is True:
        return "full"
    if pv not in PV_MODES:
        raise ValueError(f"--pv must be one of {', '.join(PV_MODES)}, got {pv!r}")
    return pv


def _check_cascade(pv_mode, loaded, pv_model, gate_model, gate, target_precision,
                   pv_conf="default"):
    """The PV model, its γ0 and the PV conf of the first stage (`first_stage_conf`) for `--pv
    cascade` or `sequential` (all None otherwise), before any work."""
    if pv_mode not in CASCADES:
        if pv_model is not None:
            raise ValueError("--pv-model is for --pv cascade or sequential")
        return None, None, None
    if loaded is None or pv_model is None:
        raise ValueError(f"--pv {pv_mode} needs --model (a model without PV, which decides "
                         "what to verify) and --pv-model (a model with PV, which chooses "
                         "among the verified candidates)")
    if gate_model is not None:
        raise ValueError(f"--gate-model is not used with --pv {pv_mode}")
    first = first_stage_conf(loaded)
    from confidence.model import load_model

    checked = load_model(pv_model)
    if "pv" not in checked.features_:
        raise ValueError(f"{pv_model}: --pv-model must use the PV score (e.g. features "
                         "full+pv or all+pv)")
    check_pv_conf(pv_model, checked, pv_conf)
    return checked, resolve_gate(checked, gate, target_precision), first


def first_stage_conf(model) -> str | None:
    """The PV conf the cascade's first stage computes for every candidate: None for a model
    without PV; a colour check's conf (no render) for a model whose PV feature it is."""
    if "pv" not in model.features_:
        return None
    trained = model.training_.get("pv_conf")
    if trained not in verify.colour.confs:
        raise ValueError("--pv cascade: --model must be a model without PV, or one whose PV "
                         "feature is the colour check's (trained on a run verified with "
                         f"--pv-conf colour), not features {'+'.join(model.features_)} "
                         f"learnt from --pv-conf {trained} scores")
    return trained


def check_arguments(conf, model, pv, gate, target_precision, gate_model=None,
                    pv_conf="default"):
    """The ranker, the gate model (None without one) and γ0 (all None without a model),
    before any work. With a gate model, γ0 is the gate model's."""
    check_gate(gate)
    check_target_precision(target_precision)
    if conf not in localizer_stage.confs:
        raise ValueError(f"unknown localizer conf {conf!r}; choose one of "
                         f"{', '.join(localizer_stage.confs)}")
    if (gate is not None or target_precision is not None or gate_model is not None) \
            and model is None:
        raise ValueError("--gate, --target-precision and --gate-model need --model")
    if model is None:
        return None, None, None
    from confidence.model import load_gate_model, load_model  # scikit-learn: only with a model

    loaded = load_model(model)
    if "pv" in loaded.features_ and not pv:
        raise ValueError(f"{model}: the model uses the PV score; run with --pv")
    if pv not in CASCADES:  # a cascade's --model is checked by _check_cascade
        check_pv_conf(model, loaded, pv_conf)
    gater = None if gate_model is None else load_gate_model(gate_model, model, loaded)
    return loaded, gater, resolve_gate(gater or loaded, gate, target_precision)


def main(dataset: str | Path, out: str | Path, top_k: int = 10, conf: str = "default",
         format: str | None = None, pv: bool = False,  # noqa: A002
         pv_conf: str = "default", model: str | Path | None = None,
         gate: float | None = None, target_precision: float | None = None,
         jobs: int = 1, dask_scheduler: str | None = None,
         queries: str | Path | None = None, recompute: bool = False,
         exclude_database: list[str] | None = None,
         gate_model: str | Path | None = None, pv_model: str | Path | None = None,
         pv_margin: float = DEFAULT_MARGIN,
         pv_rival_ratio: float | None = None, only: list[str] | None = None,
         pv_stop_gamma: float = DEFAULT_STOP_GAMMA,
         pv_max_verified: int = DEFAULT_MAX_VERIFIED,
         pv_max_drop: float = DEFAULT_MAX_DROP,
         pv_images: bool | Collection[str] = False) -> dict:
    """Localize all queries of `dataset` (or the images of the folder `queries`; of either
    `only` those named, in that order) into `out`;
    returns the metrics (empty without ground truth). The run folder is bound to its inputs:
    a changed database image or query is refused unless `recompute`. `pv`: False, True or
    'full' (verify every candidate), 'cascade' (with `model` and `pv_model`; the rival ratio
    by default `confidence.cascade.default_rival_ratio` of its first stage), 'sequential'
    (with both models too; `pv_stop_gamma`, `pv_max_verified`, `pv_max_drop`:
    `confidence.cascade`). `pv_images`: keep DensePV's images in pv.h5 for the inspection
    site (`verification.verify.read_images`), of every query or of those named."""
    pv = _pv_mode(pv)
    confidence_model, gater, gamma0 = check_arguments(conf, model, pv, gate, target_precision,
                                                       gate_model, pv_conf)
    pv_ranker, pv_gamma0, first_conf = _check_cascade(
        pv, confidence_model, pv_model, gate_model, gate, target_precision, pv_conf)
    rule = (pv_margin,
            default_rival_ratio(first_conf) if pv_rival_ratio is None else pv_rival_ratio)
    check_cascade(*rule)
    check_sequential(pv_stop_gamma, pv_max_verified, pv_max_drop)
    if pv == "sequential":
        rule = (pv_stop_gamma, pv_max_verified, pv_max_drop)
    data = open_dataset(dataset, format, queries, exclude_database, only)
    if pv:
        for needed in {pv_conf, first_conf} - {None}:
            verify.load_dense_model(data, needed)  # fail before any work
    _check_query_names(data, Path(queries) if queries is not None else Path(dataset))
    out = Path(out)
    client = _dask_client(dask_scheduler)
    try:
        path = localizer_stage.main(data, out, conf=conf, top_k=top_k, jobs=jobs,
                                    client=client, recompute=recompute,
                                    before_work=lambda: _remove_results(out))
    finally:
        if client is not None:
            client.close()
    run_info = {"dataset": str(Path(dataset).resolve()), "format": format, "conf": conf,
                "top_k": top_k, "pv": pv is not None, "pv_mode": pv,
                "pv_conf": pv_conf if pv else None,
                "queries": str(Path(queries).resolve()) if queries is not None else None,
                "exclude_database": sorted(exclude_database or []),
                "only": data.query_names() if only is not None else None}
    write_json(out / RUN_INFO, run_info)
    names = data.query_names()
    candidates = read_run_candidates(out, names)  # read once for the stages after it too
    with h5py.File(path, "r") as h5:
        timings = {q: read_timings(h5, q) for q in names}
        failed = {q: error for q in names if (error := read_error(h5, q))}
    by_inliers = {q: c.pose for q in names if (c := pick_by_inliers(candidates[q]))}
    write_poses(out / "results_inliers.txt", by_inliers)
    final, cascade_info = None, None
    if pv in CASCADES:
        final, by_pv, cascade_info = _cascade(data, candidates, out, (first_conf, pv_conf),
                                              timings, (confidence_model, gamma0),
                                              (pv_ranker, pv_gamma0), (pv, rule), jobs,
                                              pv_images)
    else:
        pv_scores, by_pv = (_verify(data, candidates, out, pv_conf, timings, jobs, pv_images)
                            if pv else (None, None))
        if confidence_model is not None:
            final = _confidence_stage(data, candidates, pv_scores, confidence_model, gater,
                                      gamma0, out, timings)
    _write_submission(data, out, final, by_pv, by_inliers)
    truth = {q: p for q in names if (p := data.query_pose(q)) is not None}
    metrics = _metrics(data, candidates, truth, timings, by_pv, final, failed)
    if metrics and cascade_info:
        metrics["pv_cascade"] = cascade_info
    if metrics:
        write_json(out / "metrics.json", metrics)
    if failed:
        raise QueriesFailed(f"{len(failed)} of {len(names)} queries failed (the others' results "
                            f"are written): " + "; ".join(list(failed.values())[:3])
                            + (" ..." if len(failed) > 3 else ""))
    return metrics


class QueriesFailed(DatasetError):
    """Some queries' images could not be used; the run finished the others."""


def _metrics(data, candidates, truth, timings, by_pv, final, failed) -> dict:
    if not truth:
        logger.info("no ground truth: wrote candidates and results only")
        return {}
    metrics = localization_metrics({q: candidates[q] for q in truth}, truth,
                                   data.database_pose, timings, by_pv)
    metrics["failed_queries"] = failed
    if final is not None:
        chosen = {q: f.pose for q, f in final.items()}
        metrics["accuracy"]["confidence"] = accuracy(chosen, truth)
        metrics["median_error"]["confidence"] = median_error(chosen, truth)
    acc = metrics["accuracy"]
    logger.info("accuracy at 1 m, 10°: " + ", ".join(
        f"{k} {100 * v['1.0m_10deg']:.1f}%" for k, v in acc.items()))
    return metrics


def _check_query_names(data, where: Path) -> None:
    """Before any work: every query name must be writable in the results format
    (`name qw qx qy qz tx ty tz`: no white space), and there must be queries at all."""
    names = data.query_names()
    if not names:
        raise DatasetError(f"{where}: no query images to localize")
    bad = [n for n in names if not n or any(c.isspace() for c in n)]
    if bad:
        raise DatasetError(f"{where / bad[0]}: a query name with white space cannot be written "
                           "in the results format ('name qw qx qy qz tx ty tz'); rename it"
                           + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""))


def _remove_results(out: Path) -> None:
    for name in RESULTS:
        (out / name).unlink(missing_ok=True)


def _write_submission(data, out: Path, final, by_pv, by_inliers) -> None:
    """RUN/submission.txt for benchmarks that withhold the ground truth (InLoc, Aachen): the
    final pose of every query (γ's choice with a model, else PV's, else the most inliers)
    under the name the benchmark expects."""
    names = {q: n for q in data.query_names() if (n := data.submission_name(q)) is not None}
    if not names:
        return
    if final is not None:
        poses = {q: f.pose for q, f in final.items() if f.pose is not None}
    else:
        poses = by_pv if by_pv is not None else by_inliers
    write_poses(out / "submission.txt", {names[q]: p for q, p in poses.items() if q in names})


def _dask_client(address: str | None):
    if address is None:
        return None
    from dask.distributed import Client

    return Client(address)


def _verify(data, candidates, out, pv_conf, timings, jobs=1, images=False):
    """PV scores (query → rank → score) and InLoc's PV choice (query → pose), written to
    results_pv.txt."""
    scores, seconds = verify.read_scores(verify.main(data, candidates, out, conf=pv_conf,
                                                     jobs=jobs, images=images),
                                         list(candidates))
    for q, t in seconds.items():
        timings[q]["pv"] = t
    by_pv = {q: c.pose for q in candidates if (c := pick_by_score(candidates[q], scores[q]))}
    write_poses(out / "results_pv.txt", by_pv)
    return scores, by_pv


def _confidence_stage(data, candidates: dict[str, list[Candidate]], pv_scores, ranker,
                      gater, gamma0: float, out: Path, timings) -> dict[str, FinalPose]:
    """Rerank every query's candidates by the ranker's γ, gate the final pose (on the gate
    model's γ where there is one, `gater`, else the ranker's), write the results."""
    start = time.perf_counter()
    table = candidate_table(data, candidates, pv=pv_scores)
    finals, gamma = final_poses(table, candidates, ranker, gamma0, gater)
    per_query = (time.perf_counter() - start) / max(len(candidates), 1)
    for query in candidates:
        timings[query]["confidence"] = per_query
    _write_finals(out, table, gamma, finals, timings)
    logger.info("γ0 = %.3f: accepted %d of %d queries", gamma0,
                sum(f.accepted for f in finals.values()), len(finals))
    return finals


def _cascade(data, candidates: dict[str, list[Candidate]], out: Path, pv_confs, timings,
             without_pv, with_pv, rule: tuple[str, tuple], jobs: int = 1,
             images: bool | Collection[str] = False):
    """The PV cascade (`confidence.cascade`): γ of the first model (without PV, or with the
    colour check of every candidate), PV of the candidates it is unsure of, the final poses.
    `pv_confs` are (the first stage's PV conf or None, the verification's), `without_pv` and
    `with_pv` (model, γ0), `rule` ('cascade', (margin, rival ratio)) or ('sequential', (stop
    γ, most renders)). Returns the final poses, PV's choice per query (the first model's
    where nothing was verified) and what it did."""
    from confidence import cascade
    from confidence.table import gamma_of

    first_conf, pv_conf = pv_confs
    first_seconds = dict.fromkeys(candidates, 0.0)
    start = time.perf_counter()
    table = candidate_table(data, candidates)
    first_table = table
    if first_conf is not None:  # the colour check of every candidate (no render), in a store
        (out / FIRST_STAGE).mkdir(exist_ok=True)  # of its own
        first, first_seconds = verify.read_scores(
            verify.main(data, candidates, out / FIRST_STAGE, conf=first_conf, jobs=jobs),
            list(candidates))
        first_table = cascade.with_pv(table, first)
    gamma = gamma_of(without_pv[0], first_table)
    mode, rule = rule
    if mode == "sequential":
        plans = cascade.sequential_plans(table, gamma, candidates, with_pv[0], *rule)
        by_rank = {q: {c.rank: c for c in candidates[q]} for q in candidates}
        chosen = {q: [by_rank[q][k] for k in plans[q].ranks] for q in candidates}
    else:
        plans = None
        plan = cascade.to_verify(table, gamma, candidates, without_pv[1], *rule)
        chosen = {q: [c for c in candidates[q] if c.rank in plan[q]] for q in candidates}
    seconds = time.perf_counter() - start
    scores, pv_seconds = verify.read_scores(
        verify.main(data, chosen, out, conf=pv_conf, cascade=True, jobs=jobs, plans=plans,
                    images=images),
        list(candidates), partial=True)
    if plans is not None:  # what was verified in turn
        plan = {q: sorted(scores[q]) for q in candidates}
        chosen = {q: [c for c in candidates[q] if c.rank in plan[q]] for q in candidates}
    start = time.perf_counter()
    table = cascade.with_pv(table, scores)
    if first_conf is not None:  # what each γ without DensePV was computed from
        table = dataclasses.replace(table, features={
            **table.features, FIRST_STAGE_FEATURE: first_table.features["pv"]})
    finals, decided, verified = cascade.cascade_final_poses(
        table, candidates, gamma, without_pv[1], with_pv[0], with_pv[1], plan)
    per_query = (seconds + time.perf_counter() - start) / max(len(candidates), 1)
    for query in candidates:
        timings[query].update(pv=pv_seconds[query] + first_seconds[query],
                              confidence=per_query)
    _write_finals(out, table, decided, finals, timings, verified)
    # a query not verified keeps γ's choice without PV, which is its final pose
    by_pv = {q: f.pose for q, f in finals.items() if not plan[q] and f.pose is not None}
    by_pv.update({q: c.pose for q in candidates
                  if plan[q] and (c := pick_by_score(chosen[q], scores[q]))})
    write_poses(out / "results_pv.txt", by_pv)
    info = {"mode": mode, **{option.removeprefix("pv_"): value for option, value in zip(
                CASCADE_OPTIONS[mode], rule, strict=True)},
            "first_stage_pv_conf": first_conf,
            "gamma0_without_pv": without_pv[1],
            "gamma0_with_pv": with_pv[1],
            "queries": len(candidates), "queries_verified": sum(bool(p) for p in plan.values()),
            "renders_per_query": sum(map(len, plan.values())) / max(len(candidates), 1)}
    logger.info("PV cascade: verified %d of %d queries, %.2f candidates a query",
                info["queries_verified"], len(candidates), info["renders_per_query"])
    return finals, by_pv, info


def _write_finals(out: Path, table, gamma, finals: dict[str, FinalPose], timings,
                  verified=None) -> None:
    write_poses(out / "results_all.txt", {q: f.pose for q, f in finals.items() if f.pose})
    write_poses(out / "results.txt", {q: f.pose for q, f in finals.items() if f.accepted})
    _write_jsonl(out / "queries.jsonl", table, gamma, finals, timings, verified)


def _write_jsonl(path: Path, table, gamma, finals: dict[str, FinalPose], timings,
                 verified=None) -> None:
    """One line per query: its final pose, γ, the gate, every candidate's features and γ
    (with the cascade, whether it was verified: its γ is then the PV model's)."""
    rows_of = table.rows_by_query()
    lines = []
    for query in sorted(finals):
        final = finals[query]
        cands = [{"db_name": str(table.db_name[i]), "rank": int(table.rank[i]),
                  "has_pose": bool(table.has_pose[i]),
                  **{k: float(v[i]) for k, v in table.features.items()},
                  "gamma": float(gamma[i]),
                  **({} if verified is None else {"verified": bool(verified[i])})}
                 for i in rows_of.get(query, [])]
        pose = final.pose
        lines.append(dumps({
            "query": query, "chosen_rank": final.rank, "gamma": final.gamma,
            "rank_gamma": final.rank_gamma, "accepted": final.accepted,
            "gamma0": final.gamma0,
            "qvec": pose.qvec.tolist() if pose else None,
            "tvec": pose.t.tolist() if pose else None,
            "candidates": cands, "timing_s": timings.get(query, {})}, indent=None))
    atomic_write_text(path, "".join(line + "\n" for line in lines))
