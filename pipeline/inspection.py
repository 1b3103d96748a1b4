"""`trustloc inspect RUN --out DIR`: a static HTML site of a run that shows why each final
pose was chosen and accepted or rejected.

DIR/index.html lists every query (thumbnail, chosen rank, γ, accepted or rejected, pose error
and right/wrong where there is ground truth, inliers, unmapped), sortable and filterable by a
few lines of plain JavaScript (nothing is loaded from the internet); DIR/q/NNNN.html shows a
query's candidates in rank order: database thumbnail, inliers, the model's features, γ, PV
score, error, the inlier matches drawn between the two images and the two coverage maps (the
paper's Fig. 4); with `pv`, the view rendered at the candidate pose and DensePV's error map.
Images are downscaled (≤ 640 px wide) and written once (a rerun keeps what exists). Every
name from the dataset is escaped (jinja2's autoescape); pages are named by number, never by
query name.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from confidence.coverage import coverage_map
from confidence.gate import resolve_gate
from confidence.model import load_model
from confidence.stage import final_poses
from confidence.table import gamma_of
from core.errors import DataError
from core.images import encode
from localizer.candidate import Candidate, pick_by_inliers
from verification.verify import BLANK, IMAGE_SUFFIX, PV_FILE, read_images, result_images

from .runs import (
    candidate_table,
    check_model_for_run,
    open_run,
    pv_scores,
    read_run_candidates,
)

logger = logging.getLogger("pipeline")

THUMB_WIDTH = 160  # index and candidate thumbnails
IMAGE_WIDTH = 480  # a query on its page, a match drawing (two of 240); never over 640
THREADS = 2  # image writing (OpenCV releases the GIL): a 360-query site in about a minute
MAX_LINES = 150  # match lines drawn (evenly chosen); every inlier gets its dot
THRESHOLD = (1.0, 10.0)  # right or wrong without a model (a model brings its own)


@dataclass
class CandidateView:
    rank: int
    db_name: str
    inliers: int
    has_pose: bool
    gamma: float | None
    pv: float | None
    features: dict[str, float]
    t_err: float | None
    r_err: float | None
    correct: bool | None
    images: dict[str, str] = field(default_factory=dict)  # role → path relative to DIR


@dataclass
class QueryView:
    index: int
    name: str
    page: str
    thumb: str
    image: str
    chosen_rank: int | None
    gamma: float | None
    gamma0: float | None
    accepted: bool | None  # None without a model: nothing is gated
    t_err: float | None
    r_err: float | None
    correct: bool | None
    inliers: int
    unmapped: bool
    reason: str
    candidates: list[CandidateView]


def main(run: str | Path, out: str | Path, model: str | Path | None = None,
         queries: Sequence[str] | None = None, limit: int | None = None, pv: bool = False,
         gate: float | None = None, target_precision: float | None = None) -> Path:
    """Write the site of `run` into `out`; returns DIR/index.html."""
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be at least 1, got {limit}")
    if model is None and (gate is not None or target_precision is not None):
        raise ValueError("--gate and --target-precision need --model")
    run, out = Path(run), Path(out)
    if out.resolve() == run.resolve():
        raise ValueError(f"--out {out}: the site goes into a folder of its own, not the run")
    loaded = load_model(model) if model is not None else None
    if loaded is not None:
        check_model_for_run(model, loaded, run)
    gamma0 = resolve_gate(loaded, gate, target_precision) if loaded is not None else None
    dataset, info = open_run(run)
    names = _chosen_queries(dataset.query_names(), queries, limit, run)
    candidates = read_run_candidates(run, names)
    scores = pv_scores(run, names)
    table = candidate_table(dataset, candidates, pv=scores)
    views = _query_views(dataset, table, candidates, loaded, gamma0)
    _write_all_images(out, dataset, views, candidates,
                      _pv_images(dataset, info.get("pv_conf"), run) if pv else None)
    summary = _summary(views, loaded, gamma0)
    _figures(out, views)
    return _write_pages(out, run, views, summary, loaded)


def _chosen_queries(names: list[str], wanted: Sequence[str] | None, limit: int | None,
                    run: Path) -> list[str]:
    if wanted:
        unknown = sorted(set(wanted) - set(names))
        if unknown:
            raise DataError(f"{run}: query {unknown[0]!r} is not in the run "
                            f"({len(unknown)} unknown)")
        names = [n for n in names if n in set(wanted)]
    return names[:limit] if limit is not None else names


def _query_views(dataset, table, candidates: dict[str, list[Candidate]], model,
                 gamma0: float | None) -> list[QueryView]:
    """What each page shows, from the table (features, errors) and the confidence stage."""
    gamma = gamma_of(model, table) if model is not None else None
    finals = final_poses(table, candidates, model, gamma0)[0] if model is not None else {}
    threshold = model.threshold_ if model is not None else THRESHOLD
    used = model.features_ if model is not None else ("inliers", "query_coverage",
                                                      "db_coverage")
    unmapped = set(_unmapped(table))
    row_of = {(str(q), int(r)): i for i, (q, r) in enumerate(zip(table.query, table.rank,
                                                                  strict=True))}
    views = []
    for index, name in enumerate(sorted(candidates)):
        cands = []
        for c in candidates[name]:
            row = row_of.get((name, c.rank))
            t_err, r_err = _errors(table, row)
            cands.append(CandidateView(
                c.rank, c.db_name, c.num_inliers, c.pose is not None,
                None if gamma is None or row is None else float(gamma[row]),
                None if row is None or "pv" not in table.features
                else float(table.features["pv"][row]),
                {} if row is None else {f: float(table.features[f][row]) for f in used
                                        if f in table.features and f != "inliers"},
                t_err, r_err,
                None if t_err is None else bool(t_err <= threshold[0] and r_err <= threshold[1])))
        inloc = pick_by_inliers(candidates[name])
        views.append(_query_view(index, name, cands, finals.get(name), gamma0,
                                 name in unmapped, None if inloc is None else inloc.rank))
    return views


def _errors(table, row: int | None) -> tuple[float | None, float | None]:
    if row is None or table.t_err is None or not np.isfinite(table.t_err[row]):
        return None, None
    return float(table.t_err[row]), float(table.r_err[row])


def _unmapped(table) -> list[str]:
    return [str(q) for q in np.unique(table.query[table.extra["unmapped"]])]


def _query_view(index: int, name: str, cands: list[CandidateView], final, gamma0,
                unmapped: bool, most_inliers: int | None) -> QueryView:
    """The chosen candidate and the reason, in words: γ's choice and the gate with a model,
    InLoc's most-inliers choice without one."""
    if final is not None:
        chosen = final.rank
        if chosen is None:
            reason = "no candidate has a pose: nothing to accept"
        else:
            verdict = "accepted" if final.accepted else "rejected"
            sign = "≥" if final.accepted else "<"
            reason = (f"rank {chosen} has the largest γ ({final.rank_gamma:.3f}); {verdict}: "
                      f"its confidence {final.gamma:.3f} {sign} γ0 = {gamma0:.3f}")
        gamma, accepted = (final.gamma if chosen is not None else None), final.accepted
    else:
        chosen = most_inliers
    pick = next((c for c in cands if c.rank == chosen), None)
    if final is None:
        reason = ("no candidate has a pose" if pick is None else
                  f"rank {chosen} has the most inliers ({pick.inliers}); no model given, so "
                  "nothing is gated")
        gamma, accepted = None, None
    return QueryView(index, name, f"q/{index:04d}.html", f"img/{index:04d}/query_thumb.jpg",
                     f"img/{index:04d}/query.jpg", chosen, gamma, gamma0, accepted,
                     pick.t_err if pick else None, pick.r_err if pick else None,
                     pick.correct if pick else None, pick.inliers if pick else 0, unmapped,
                     reason, cands)


# --- images ---------------------------------------------------------------------------------

def _resized(image: np.ndarray, width: int) -> np.ndarray:
    h, w = image.shape[:2]
    if w <= width:
        return image
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def _write(out: Path, relative: str, make: Callable[[], np.ndarray | bytes]) -> str:
    """The RGB image `make()` (or its file's bytes, kept by PV) written once (atomically:
    two threads may write one database thumbnail) as JPEG (photos) or PNG (maps), made only
    when the file is not there yet; returns its relative path."""
    from core.atomic import atomic_path

    path = out / relative
    if not path.is_file():
        made = make()
        data = made if isinstance(made, bytes) else encode(made, path.suffix)
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
    return relative


def match_image(query: np.ndarray, db: np.ndarray, inliers_query: np.ndarray,
                inliers_db: np.ndarray, half_width: int = IMAGE_WIDTH // 2) -> np.ndarray:
    """The two images side by side, each `half_width` wide, a line per inlier match."""
    left, right = _resized(query, half_width), _resized(db, half_width)
    sx_l, sx_r = left.shape[1] / query.shape[1], right.shape[1] / db.shape[1]
    height = max(left.shape[0], right.shape[0])
    canvas = np.zeros((height, left.shape[1] + right.shape[1], 3), np.uint8)
    canvas[:left.shape[0], :left.shape[1]] = left
    canvas[:right.shape[0], left.shape[1]:] = right
    inliers_query = np.asarray(inliers_query, float).reshape(-1, 2)
    inliers_db = np.asarray(inliers_db, float).reshape(-1, 2)
    drawn = set(np.linspace(0, len(inliers_query) - 1, min(len(inliers_query), MAX_LINES),
                            dtype=int).tolist())
    for i, ((xq, yq), (xd, yd)) in enumerate(zip(inliers_query, inliers_db, strict=True)):
        a = (round((xq - 0.5) * sx_l), round((yq - 0.5) * sx_l))  # COLMAP pixel centres
        b = (round((xd - 0.5) * sx_r) + left.shape[1], round((yd - 0.5) * sx_r))
        if i in drawn:
            cv2.line(canvas, a, b, (0, 220, 0), 1, cv2.LINE_AA)
        cv2.circle(canvas, a, 2, (255, 200, 0), -1)
        cv2.circle(canvas, b, 2, (255, 200, 0), -1)
    return canvas


def coverage_image(image: np.ndarray, points: np.ndarray, width: int = 320) -> np.ndarray:
    """The image darkened where the inliers' rectangles do not cover it (the paper's Fig. 4)."""
    h, w = image.shape[:2]
    covered = coverage_map(np.asarray(points, np.float64), w, h).astype(np.uint8)
    shown = np.array(_resized(image, width))
    mask = cv2.resize(covered, (shown.shape[1], shown.shape[0]),
                      interpolation=cv2.INTER_NEAREST) == 0
    # a quarter of the brightness where uncovered: the boolean index `shown[mask] //= 4`
    # took 5.6 ms of a 320 × 240 image, the shift and masked copy 0.2
    np.copyto(shown, shown >> 2, where=mask[..., None] if shown.ndim == 3 else mask)
    return shown


def _digest(name: str) -> str:
    import hashlib

    return hashlib.sha1(name.encode("utf-8")).hexdigest()[:16]


def _write_all_images(out: Path, dataset, views: list[QueryView],
                      candidates: dict[str, list[Candidate]],
                      pv_images: _PVImages | _ColourImages | None,
                      backlog: int = 2 * THREADS) -> None:
    """Every query's images, written by THREADS threads while this one reads the queries
    and, with `pv_images`, renders and verifies their candidates (at most `backlog` queries
    waiting to be written)."""
    from concurrent.futures import ThreadPoolExecutor

    try:
        with ThreadPoolExecutor(THREADS) as pool, \
                tqdm(total=len(views), desc="inspection site", unit="query") as bar:
            jobs = []
            for view in views:
                cands = candidates[view.name]
                query = _query_image(dataset, view)
                posed = [c for c in cands if c.pose is not None]
                verified = (dict(zip([c.rank for c in posed],
                                     pv_images(view.name, query, posed), strict=True))
                            if pv_images is not None and posed else {})
                jobs.append(pool.submit(_write_images, out, dataset, view, cands, query,
                                        verified))
                if len(jobs) > backlog:
                    jobs.pop(0).result()
                    bar.update()
            for job in jobs:
                job.result()
                bar.update()
    finally:
        if pv_images is not None:
            pv_images.close()


def _query_image(dataset, view: QueryView) -> np.ndarray:
    try:
        return dataset.query_image(view.name)
    except ValueError as err:  # a query that failed in localize (its image is damaged)
        logger.warning("query %s: %s", view.name, err)
        view.reason = f"its image could not be read ({err}); it has no candidates"
        return np.full((120, 160, 3), 128, np.uint8)  # a grey stand-in on its pages


def _write_images(out: Path, dataset, view: QueryView, cands: list[Candidate],
                  query: np.ndarray, verified: dict[int, tuple]) -> None:
    """A query's images and its candidates'; `verified`: rank → (render, error map, PV
    score) of the candidates verified."""
    folder = f"img/{view.index:04d}"
    _write(out, view.thumb, lambda: _resized(query, THUMB_WIDTH))
    _write(out, view.image, lambda: _resized(query, IMAGE_WIDTH))
    for cv, c in zip(view.candidates, cands, strict=True):
        db = functools.cache(lambda c=c: dataset.database_image(c.db_name))  # read if needed
        stem = f"{folder}/c{c.rank:02d}"
        # a database image's thumbnail is the same on every page: written once, named by
        # the digest of its name (any characters a dataset uses)
        cv.images["db"] = _write(out, f"img/db/{_digest(c.db_name)}.jpg",
                                 lambda db=db: _resized(db(), THUMB_WIDTH))
        cv.images["matches"] = _write(out, f"{stem}_matches.jpg", lambda c=c, db=db: match_image(
            query, db(), c.inliers_query, c.inliers_db))
        cv.images["coverage_query"] = _write(out, f"{stem}_cov_query.jpg",
                                             lambda c=c: coverage_image(query, c.inliers_query))
        cv.images["coverage_db"] = _write(out, f"{stem}_cov_db.jpg",
                                          lambda c=c, db=db: coverage_image(db(), c.inliers_db))
        if c.rank in verified:
            images, score = verified[c.rank]
            for key, image in images.items():
                cv.images[key] = _write(out, f"{stem}_{key}{PV_IMAGE_SUFFIX[key]}",
                                        lambda image=image: image)
            cv.pv = score if cv.pv is None else cv.pv  # the run's own score where it has one


# the PV images of a candidate: DensePV's render and error map, or the colour check's samples
PV_IMAGE_SUFFIX = {**IMAGE_SUFFIX, "colour": ".jpg"}


def _pv_images(dataset, pv_conf: str | None, run: Path) -> _PVImages | _ColourImages:
    """The images of the verification the run used: the colour check's samples for a run
    localized with `--pv-conf colour`, DensePV's render and error map otherwise (a run
    without PV is verified by DensePV's default conf, as `--pv` does)."""
    from verification.colour import confs as colour_confs

    if pv_conf in colour_confs:
        return _ColourImages(dataset, pv_conf)
    return _PVImages(dataset, pv_conf or "default", run / PV_FILE)


class _PVImages:
    """The view rendered at a candidate pose and DensePV's error map, at PV's resolution:
    those the run's PV kept (`localize --pv-images`) as they are, the others rendered and
    compared here (the dense model opened only then)."""

    def __init__(self, dataset, conf: str = "default", kept: Path | None = None) -> None:
        from verification.densepv import DensePV, confs

        self.dataset, self.conf, self.kept = dataset, conf, kept
        self.model = None
        self.pv = DensePV(**confs[conf])

    def __call__(self, query_name: str, query: np.ndarray, candidates: list[Candidate]
                 ) -> list[tuple[dict[str, np.ndarray | bytes], float | None]]:
        """({"render", "pv_error"}, PV score or None where kept) of each of a query's posed
        `candidates`; those not kept from one DensePV pass over them (renders and
        comparisons overlapped; each keeps its render)."""
        from verification.verify import open_dense_model

        kept = read_images(self.kept, query_name, candidates, self.conf) if self.kept else {}
        todo = [c for c in candidates if c.rank not in kept]
        if todo and self.model is None:
            self.model = open_dense_model(self.dataset)
        camera = self.dataset.query_camera(query_name)
        fresh = iter(self.pv.score_all(query, camera, (
            (c.pose, self.model.renderer_for(c.db_name)) for c in todo)) if todo else ())
        return [(kept[c.rank], None) if c.rank in kept else
                (result_images(result := next(fresh)), result.score) for c in candidates]

    def close(self) -> None:
        if self.model is not None:
            self.model.close()


class _ColourImages:
    """The colour check's database samples drawn into the query at a candidate pose (green:
    chroma agrees, red: it does not), with the check's score."""

    def __init__(self, dataset, conf: str) -> None:
        from verification.colour import confs, make_check

        self.dataset = dataset
        self.check, self.samples = make_check(dataset, **confs[conf])

    def __call__(self, query_name: str, query: np.ndarray, candidates: list[Candidate]
                 ) -> list[tuple[dict[str, np.ndarray], float]]:
        from verification.colour import agreement_image, as_rgb

        camera = self.dataset.query_camera(query_name)
        query = as_rgb(query)
        out = []
        for c in candidates:
            result, agreement = self.check.score_with_agreement(
                query, camera, c.pose, self.samples.renderer_for(c.db_name))
            image = (BLANK if agreement is None or not len(agreement[0])  # nothing to draw
                     else agreement_image(query, *agreement))
            out.append(({"colour": image}, result.score))
        return out

    def close(self) -> None:
        self.samples.close()


# --- pages ----------------------------------------------------------------------------------

def _summary(views: list[QueryView], model, gamma0: float | None) -> dict:
    known = [v for v in views if v.correct is not None]
    accepted = [v for v in views if v.accepted]
    right_accepted = [v for v in accepted if v.correct]
    return {
        "num_queries": len(views),
        "accuracy": len([v for v in known if v.correct]) / len(known) if known else None,
        "gamma0": gamma0,
        "accepted_share": len(accepted) / len(views) if model is not None and views else None,
        "precision": (len(right_accepted) / len(accepted)
                      if accepted and all(v.correct is not None for v in accepted) else None),
        "accepted_but_wrong": sum(1 for v in accepted if v.correct is False),
        "model": None if model is None else "+".join(model.features_),
    }


FIGURES = ("risk_coverage.png", "pr_final.png")


def _figures(out: Path, views: list[QueryView]) -> None:
    """With a model and ground truth: the precision–coverage curve of the final poses and
    their precision–recall curves by γ and by their inlier count."""
    rows = [v for v in views if v.gamma is not None and v.correct is not None]
    for name in FIGURES:
        (out / name).unlink(missing_ok=True)
    if rows:
        from .plots import pr_figure, risk_coverage_figure

        out.mkdir(parents=True, exist_ok=True)
        correct = np.array([bool(v.correct) for v in rows])
        gamma = np.array([v.gamma for v in rows])
        risk_coverage_figure(out / FIGURES[0], gamma, correct)
        pr_figure(out / FIGURES[1], {"inliers": np.array([float(v.inliers) for v in rows]),
                                     "confidence": gamma}, correct, "final poses")


def environment():
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("pipeline", "templates"),
                             autoescape=True, undefined=jinja2.StrictUndefined)
    env.filters["num"] = lambda v, digits=3: "—" if v is None else f"{v:.{digits}f}"
    env.filters["pct"] = lambda v: "—" if v is None else f"{100 * v:.1f}%"
    return env


def _write_pages(out: Path, run: Path, views: list[QueryView], summary: dict, model) -> Path:
    from core.atomic import atomic_write_text

    env = environment()
    figures = [name for name in FIGURES if (out / name).is_file()]
    for i, view in enumerate(views):
        atomic_write_text(out / view.page, env.get_template("query.html").render(
            view=view, summary=summary, run=str(run),
            previous=views[i - 1].page[2:] if i else None,
            next=views[i + 1].page[2:] if i + 1 < len(views) else None))
    index = out / "index.html"
    atomic_write_text(index, env.get_template("index.html").render(
        views=views, summary=summary, run=str(run), figures=figures,
        has_model=model is not None))
    logger.info("wrote the site of %d queries: %s", len(views), index)
    return index
