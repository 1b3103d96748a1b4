"""The PV cascade: what it verifies against a brute-force reading of its rule, and a real run
on the tiny building beside full PV."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from confidence.cascade import cascade_final_poses, to_verify, with_pv
from confidence.table import MIN_INLIERS, CandidateTable
from core.pose import Pose, rotation_angle_deg
from localizer.candidate import Candidate
from pipeline.cli import main as cli

THRESHOLD = (1.0, 10.0)

queries = st.lists(st.lists(st.tuples(
    st.integers(0, 50),  # inliers (fewer than MIN_INLIERS: not valid)
    st.one_of(st.none(), st.tuples(st.sampled_from([0.0, 0.5, 3.0]),
                                   st.sampled_from([0.0, 5.0, 90.0]))),
    st.floats(0.0, 1.0)), min_size=1, max_size=6), min_size=1, max_size=4)


def _pose(x: float, yaw: float) -> Pose:
    return Pose.from_center(Rotation.from_euler("z", yaw, degrees=True).as_matrix().T,
                            np.array([x, 0.0, 1.5]))


def _run(spec):
    """Candidates and their table from [[(inliers, (x, yaw) | None, γ), ...] per query]."""
    candidates, rows, gamma = {}, [], []
    for q, cands in enumerate(spec):
        name = f"q{q}"
        candidates[name] = [Candidate(name, f"db{r}", r, 1.0, 10, 10, n,
                                      None if p is None else _pose(*p))
                            for r, (n, p, _) in enumerate(cands)]
        for c, (_, _, g) in zip(candidates[name], cands, strict=True):
            rows.append((name, c.db_name, c.rank, c.num_inliers, c.pose is not None))
            gamma.append(g)
    q, db, rank, inliers, posed = (np.array(col) for col in zip(*rows, strict=True))
    table = CandidateTable(q.astype(str), db.astype(str), rank.astype(int),
                           np.full(len(q), 10), posed.astype(bool),
                           {"inliers": inliers.astype(float)})
    return candidates, table, np.array(gamma)


def _brute_force(cands, gammas, gamma0, margin, ratio):
    valid = [(g, -c.rank, c) for c, g in zip(cands, gammas, strict=True)
             if c.pose is not None and c.num_inliers >= MIN_INLIERS]
    if not valid:
        return []
    best_g, _, best = max(valid, key=lambda v: v[:2])

    def far(c):
        return (np.linalg.norm(c.pose.center - best.pose.center) > THRESHOLD[0]
                or rotation_angle_deg(c.pose.R @ best.pose.R.T) > THRESHOLD[1])

    contenders = [c for g, _, c in valid if g >= best_g - margin]
    rivals = [c for _, _, c in valid if far(c) and c.num_inliers >= ratio * best.num_inliers]
    if best_g >= gamma0 and not any(far(c) for c in contenders) and not rivals:
        return []
    return sorted({c.rank for c in contenders + rivals})


@given(queries, st.floats(0.0, 1.0), st.sampled_from([0.0, 0.1, 0.3, 1.0]),
       st.sampled_from([0.0, 0.5, 0.7, 1.0]))
def test_what_the_cascade_verifies_matches_its_rule(spec, gamma0, margin, ratio):
    candidates, table, gamma = _run(spec)
    plan = to_verify(table, gamma, candidates, gamma0, margin, ratio, THRESHOLD)
    assert set(plan) == set(candidates)
    for q, cands in candidates.items():
        rows = table.query == q
        assert sorted(plan[q]) == _brute_force(cands, gamma[rows], gamma0, margin, ratio)


class _PVOnly:
    """A stand-in for a model with PV whose γ is its PV score (the final choice among verified
    candidates must follow it)."""

    features_ = ("pv",)

    def gamma(self, matrix, valid):
        return np.where(valid, matrix[:, 0], 0.0)


@given(queries, st.floats(0.0, 1.0))
def test_the_final_pose_is_the_pv_choice_among_the_verified_or_gamma_without_pv(spec, gamma0):
    candidates, table, gamma = _run(spec)
    plan = to_verify(table, gamma, candidates, gamma0, 0.2, 0.7, THRESHOLD)
    rng = np.random.default_rng(len(table))
    scores = {q: {r: float(rng.random()) for r in ranks} for q, ranks in plan.items()}
    finals, decided, verified = cascade_final_poses(
        with_pv(table, scores), candidates, gamma, gamma0, _PVOnly(), 0.7, plan)
    for q, cands in candidates.items():
        final = finals[q]
        if plan[q]:
            best = max(plan[q], key=lambda r: (scores[q][r], -r))
            assert final.rank == best and final.gamma0 == 0.7
            assert final.gamma == pytest.approx(scores[q][best])
        else:
            valid = [(g, -c.rank, c) for c, g in zip(cands, gamma[table.query == q],
                                                     strict=True)
                     if c.pose is not None and c.num_inliers >= MIN_INLIERS]
            assert final.rank == (max(valid, key=lambda v: v[:2])[2].rank if valid else None)
            assert final.gamma0 == gamma0
            assert not valid or final.accepted  # skipped: its γ already reached γ0
    assert verified.sum() == sum(map(len, plan.values()))


def _jsonl(path):
    return {(d := json.loads(line))["query"]: d for line in path.read_text().splitlines()}


@pytest.fixture(scope="module")
def full_pv(tiny_building, tiny_run, tmp_path_factory):
    """The tiny run verified in full (PV conf `fast`) and a `full+pv` model trained on it."""
    full = tmp_path_factory.mktemp("full_pv") / "run"
    shutil.copytree(tiny_run, full)
    assert cli(["-q", "localize", str(tiny_building), "--out", str(full), "--pv",
                "--pv-conf", "fast"]) == 0
    pv_model = full.parent / "pv_model.json"
    assert cli(["-q", "train", str(full), "--out", str(pv_model), "--features",
                "full+pv"]) == 0
    return full, pv_model


@pytest.mark.slow
def test_cascade_verifies_fewer_candidates_with_the_scores_of_full_pv(
        tiny_building, tiny_run, tiny_model, full_pv, tmp_path):
    (full, pv_model), cascade = full_pv, tmp_path / "cascade"
    shutil.copytree(tiny_run, cascade)
    args = ["-q", "localize", str(tiny_building), "--out", str(cascade), "--pv", "cascade",
            "--pv-conf", "fast", "--model", str(tiny_model)]
    assert cli(args) == 2  # no --pv-model: refused before any work
    assert cli(args + ["--pv-model", str(pv_model), "--pv-margin", "0.3"]) == 0
    info = json.loads((cascade / "metrics.json").read_text())["pv_cascade"]
    lines, full_pv = _jsonl(cascade / "queries.jsonl"), json.loads(
        (full / "metrics.json").read_text())
    posed = sum(c["has_pose"] for d in lines.values() for c in d["candidates"]) / len(lines)
    assert 0 < info["renders_per_query"] < posed and info["margin"] == 0.3
    assert "pv" in full_pv["accuracy"]
    with_scores = json.loads(json.dumps([  # the same PV score as full PV where verified
        (q, c["rank"], c["pv"]) for q, d in lines.items() for c in d["candidates"]
        if c["verified"]]))
    from verification.verify import read_scores

    full_scores, _ = read_scores(full / "pv.h5", list(lines))
    assert with_scores and all(s == pytest.approx(full_scores[q][r]) for q, r, s in with_scores)
    assert all(c["pv"] == 0 for d in lines.values() for c in d["candidates"]
               if not c["verified"])
    # a model must not learn from the cascade's partial scores
    assert cli(["-q", "train", str(cascade), "--out", str(tmp_path / "m.json"),
                "--features", "full+pv"]) != 0


@pytest.mark.slow
def test_cascade_whose_first_stage_is_the_colour_check_of_every_candidate(
        tiny_building, tiny_run, tmp_path, capsys):
    """A --model trained on colour-check scores: the cascade first checks the colour of every
    posed candidate (the scores of a full colour run), decides with that model's γ what to
    render, and renders only that; a --model trained on DensePV's scores is refused."""
    from confidence.cascade import COLOUR_FIRST_RIVAL_RATIO, to_verify, with_pv
    from confidence.model import load_model
    from confidence.table import gamma_of
    from pipeline.runs import read_run_candidates, run_table
    from verification.verify import read_scores

    colour, dense, cascade = tmp_path / "colour", tmp_path / "dense", tmp_path / "cascade"
    models = {}
    for run, conf, features in ((colour, "colour", "full+pv"), (dense, "fast", "full+pv")):
        shutil.copytree(tiny_run, run)
        assert cli(["-q", "localize", str(tiny_building), "--out", str(run), "--pv",
                    "--pv-conf", conf]) == 0
        models[conf] = tmp_path / f"model_{conf}.json"
        assert cli(["-q", "train", str(run), "--out", str(models[conf]), "--features",
                    features]) == 0
    shutil.copytree(tiny_run, cascade)
    args = ["-q", "localize", str(tiny_building), "--out", str(cascade), "--pv", "cascade",
            "--pv-conf", "fast", "--pv-model", str(models["fast"]), "--target-precision", "0.9"]
    assert cli(args + ["--model", str(models["fast"])]) == 2  # DensePV's feature: refused
    assert "colour check" in capsys.readouterr().err and not (cascade / "pv.h5").exists()
    assert cli(args + ["--model", str(models["colour"])]) == 0
    info = json.loads((cascade / "metrics.json").read_text())["pv_cascade"]
    assert info["first_stage_pv_conf"] == "colour"
    assert info["rival_ratio"] == COLOUR_FIRST_RIVAL_RATIO  # its default, chosen for it
    _, table = run_table(colour)  # the colour run's table: its scores as the PV feature
    names = sorted(set(table.query.tolist()))
    first, _ = read_scores(cascade / "cascade-first" / "pv.h5", names)
    assert first == read_scores(colour / "pv.h5", names)[0]
    ranker = load_model(models["colour"])
    plan = to_verify(with_pv(table, first), gamma_of(ranker, table),
                     read_run_candidates(colour, names), ranker.gate_for_precision(0.9),
                     rival_ratio=COLOUR_FIRST_RIVAL_RATIO)
    lines = _jsonl(cascade / "queries.jsonl")
    verified = {q: sorted(c["rank"] for c in d["candidates"] if c["verified"])
                for q, d in lines.items()}
    assert verified == {q: sorted(ranks) for q, ranks in plan.items()}
    # each candidate's colour score, which its γ without DensePV came from, beside DensePV's
    assert {(q, c["rank"]): c["first_stage_pv"] for q, d in lines.items()
            for c in d["candidates"]} == {
        (q, c["rank"]): first[q].get(c["rank"], 0.0) for q, d in lines.items()
        for c in d["candidates"]}
    posed = sum(c["has_pose"] for d in lines.values() for c in d["candidates"]) / len(lines)
    assert info["renders_per_query"] == pytest.approx(
        sum(map(len, plan.values())) / len(lines)) and info["renders_per_query"] < posed
    # the sequential cascade goes down the same γ's order: its rule replayed on DensePV's
    from confidence.cascade import sequential_plans

    seq = tmp_path / "seq"
    shutil.copytree(tiny_run, seq)
    assert cli(["-q", "localize", str(tiny_building), "--out", str(seq), "--pv", "sequential",
                "--pv-conf", "fast", "--pv-model", str(models["fast"]), "--model",
                str(models["colour"])]) == 0
    dense_scores, _ = read_scores(dense / "pv.h5", names)
    plans = sequential_plans(table, gamma_of(ranker, table), read_run_candidates(colour, names),
                             load_model(models["fast"]))
    scores, _ = read_scores(seq / "pv.h5", names, partial=True)
    assert {q: sorted(s) for q, s in scores.items()} == {
        q: sorted(p.replay(dense_scores[q])) for q, p in plans.items()}


def _brute_force_in_turn(cands, gammas, scores, stops, most):
    """The sequential rule read off its definition: valid candidates best γ first (ties: the
    better retrieval rank), a pose within 0.5 m, 5° of a verified one passed over, stop at the
    first whose score reaches its stop or after `most`."""
    valid = sorted((c for c in cands if c.pose is not None and c.num_inliers >= MIN_INLIERS),
                   key=lambda c: (-gammas[c.rank], c.rank))
    verified = []
    for c in valid:
        if len(verified) == most:
            break
        if any(np.linalg.norm(c.pose.center - v.pose.center) <= 0.5
               and rotation_angle_deg(c.pose.R @ v.pose.R.T) <= 5.0 for v in verified):
            continue
        verified.append(c)
        if scores[c.rank] >= stops[c.rank]:
            break
    return [c.rank for c in verified]


@given(queries, st.floats(0.0, 1.0), st.integers(1, 4), st.integers(0, 2**16),
       st.sampled_from([1.0, 0.0, 0.2, 0.5]))
def test_what_the_sequential_cascade_verifies_matches_its_rule(spec, stop_gamma, most, seed,
                                                               max_drop):
    from confidence.cascade import STOP_GRID, sequential_plans

    candidates, table, gamma = _run(spec)
    # γ with PV is the PV score: a candidate's stop is the lowest grid score that reaches
    # stop_gamma and its own γ without PV less max_drop
    plans = sequential_plans(table, gamma, candidates, _PVOnly(), stop_gamma, most, max_drop)
    rng = np.random.default_rng(seed)
    for q, cands in candidates.items():
        g = dict(zip((c.rank for c in cands), gamma[table.query == q], strict=True))
        stops = {k: STOP_GRID[STOP_GRID >= max(stop_gamma, v - max_drop)].min()
                 for k, v in g.items()}
        scores = {k: float(rng.choice([0.0, s, 2 * s, s - 1e-9, rng.random()]))
                  for k, s in stops.items()}
        plan = plans[q]
        assert dict(zip(plan.ranks, plan.stop_scores, strict=True)) == {
            k: stops[k] for k in plan.ranks}
        assert plan.replay(scores) == _brute_force_in_turn(cands, g, scores, stops, most)


@pytest.mark.slow
def test_sequential_cascade_verifies_in_turn_what_its_rule_gives_with_full_pv_scores(
        tiny_building, tiny_run, tiny_model, full_pv, tmp_path, capsys):
    """A real `--pv sequential` run: its scores are full PV's where verified, and what it
    verified is its rule replayed on full PV's scores; the other cascade's options refused."""
    from confidence.cascade import sequential_plans
    from confidence.model import load_model
    from confidence.table import gamma_of
    from pipeline.runs import read_run_candidates, run_table
    from verification.verify import read_scores

    (full, pv_model), seq = full_pv, tmp_path / "seq"
    shutil.copytree(tiny_run, seq)
    args = ["-q", "localize", str(tiny_building), "--out", str(seq), "--pv", "sequential",
            "--pv-conf", "fast", "--model", str(tiny_model), "--pv-model", str(pv_model)]
    assert cli(args + ["--pv-margin", "0.3"]) == 2  # the other cascade's option
    assert "--pv-margin is for --pv cascade" in capsys.readouterr().err
    assert cli(args + ["--pv-max-drop", "1.5"]) == 2
    assert "--pv-max-drop must be a number in [0, 1]" in capsys.readouterr().err
    assert cli(args + ["--pv-max-verified", "2", "--pv-stop-gamma", "0.6"]) == 0
    info = json.loads((seq / "metrics.json").read_text())["pv_cascade"]
    assert (info["mode"], info["max_verified"], info["stop_gamma"], info["max_drop"]) == (
        "sequential", 2, 0.6, 0.2)
    _, table = run_table(full)
    names = sorted(set(table.query.tolist()))
    full_scores, _ = read_scores(full / "pv.h5", names)
    plans = sequential_plans(table, gamma_of(load_model(tiny_model), table),
                             read_run_candidates(full, names), load_model(pv_model), 0.6, 2)
    replayed = {q: sorted(p.replay(full_scores[q])) for q, p in plans.items()}
    scores, _ = read_scores(seq / "pv.h5", names, partial=True)
    assert {q: sorted(s) for q, s in scores.items()} == replayed
    assert all(s == pytest.approx(full_scores[q][r]) for q in names for r, s in scores[q].items())
    assert any(len(r) == 2 for r in replayed.values())  # some query went on to a second
    assert info["renders_per_query"] == pytest.approx(sum(map(len, replayed.values())) / len(names))
    lines = _jsonl(seq / "queries.jsonl")
    assert all(c["verified"] == (c["rank"] in replayed[q]) for q, d in lines.items()
               for c in d["candidates"])
    # a rerun with another rule does not reuse the scores its plans did not ask for
    assert cli(args + ["--pv-max-verified", "1", "--pv-stop-gamma", "0.6"]) == 0
    scores, _ = read_scores(seq / "pv.h5", names, partial=True)
    assert all(len(s) <= 1 for s in scores.values()) and sum(map(len, scores.values())) == sum(
        bool(p.ranks) for p in plans.values())
