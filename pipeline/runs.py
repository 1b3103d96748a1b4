"""Reading a localization run back: its dataset, its candidates as a confidence table."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import h5py

from confidence.table import CandidateTable, build_table
from core.jsonfile import field, read_json_object
from localizer.candidate import Candidate, read_candidates
from localizer.localize import CANDIDATES, check_inputs
from verification.verify import PV_FILE, read_scores

from .datasets import Dataset, DatasetError, open_dataset
from .run_folder import RUN_INFO


class RunError(DatasetError):
    """A run folder that is missing files or was made from another dataset."""


def open_run(run: str | Path, dataset: str | Path | None = None) -> tuple[Dataset, dict]:
    """A finished run's dataset (the one it recorded, or `dataset`: the same inputs moved
    elsewhere; either way checked against the run's record of its inputs) and its record."""
    run = Path(run)
    info_path = run / RUN_INFO
    if not info_path.is_file():
        raise RunError(f"{info_path}: missing; {run} is not a finished `trustloc localize` run")
    info = read_json_object(info_path, "a run's record", RunError)
    dataset_path = field(info, "dataset", str, info_path, RunError) if dataset is None \
        else str(dataset)
    fmt = field(info, "format", (str, type(None)), info_path, RunError, None)
    queries = field(info, "queries", (str, type(None)), info_path, RunError, None)
    field(info, "pv", bool, info_path, RunError, False)
    excluded = field(info, "exclude_database", list, info_path, RunError, [])
    only = field(info, "only", (list, type(None)), info_path, RunError, None)
    data = open_dataset(dataset_path, fmt, queries or None, excluded, only)
    if not (run / CANDIDATES).is_file():
        raise RunError(f"{run / CANDIDATES}: missing; run `trustloc localize` first")
    check_inputs(data, run, data.query_names())
    return data, info


# The candidates of the candidates.h5 files read last (path → the file's identity when read,
# and the candidates read from it). A benchmark's stages (train, evaluate, taxonomy, the
# inspection site) read the same file one after the other, and reading it costs ~2 ms a
# candidate (h5py's attributes): 4–5 s a pass on the default building. A file written again
# (candidates.h5 is replaced whole: a new inode, size or mtime) is read again.
_READ: OrderedDict[str, tuple[tuple, dict[str, list[Candidate]]]] = OrderedDict()
_FILES_KEPT = 2


def _identity(path: Path) -> tuple:
    stat = path.stat()
    return stat.st_ino, stat.st_size, stat.st_mtime_ns


def read_run_candidates(run: str | Path, queries: list[str]) -> dict[str, list[Candidate]]:
    """The run's candidates of `queries` (read once per version of the file in a process:
    the `Candidate` records are shared between calls, so treat them as read-only)."""
    path = Path(run) / CANDIDATES
    if not path.is_file():
        raise RunError(f"{path}: missing; run `trustloc localize` first")
    key, identity = str(path.resolve()), _identity(path)
    seen, held = _READ.pop(key, (None, {}))
    if seen != identity:
        held = {}
    todo = [q for q in dict.fromkeys(queries) if q not in held]
    if todo:
        with h5py.File(path, "r") as h5:
            missing = [q for q in todo if q not in h5]
            if missing:
                raise RunError(f"{path}: query {missing[0]} (and {len(missing) - 1} more) "
                               "not localized; rerun `trustloc localize` to finish the run")
            held.update({q: read_candidates(h5, q) for q in todo})
    _READ[key] = identity, held
    while len(_READ) > _FILES_KEPT:
        _READ.popitem(last=False)
    return {q: list(held[q]) for q in queries}


def pv_scores(run: str | Path, queries) -> dict[str, dict[int, float]] | None:
    """rank → PV score per query when the run was verified (RUN/pv.h5), else None."""
    path = Path(run) / PV_FILE
    found = read_scores(path, queries) if path.is_file() else None
    return found[0] if found else None


def check_pv_conf(path, model, pv_conf: str | None) -> None:
    """A model whose PV feature was learnt from one PV conf's scores (DensePV's or the colour
    check's, which are on other scales) is refused with another: its γ would be wrong, not
    fail. Models and runs made before the conf was recorded are not checked."""
    trained = model.training_.get("pv_conf")
    if "pv" in model.features_ and None not in (trained, pv_conf) and trained != pv_conf:
        raise ValueError(f"{path}: its PV feature was learnt from --pv-conf {trained} scores; "
                         f"run with --pv-conf {trained}, not {pv_conf}")


def recorded_pv_conf(run: str | Path) -> str | None:
    """The PV conf a run verified with, as its record says (None: no PV, a run made before
    the conf was recorded, or a folder that is no run, which `open_run` names)."""
    path_info = Path(run) / RUN_INFO
    info = read_json_object(path_info, "a run's record", RunError) if path_info.is_file() else {}
    return info.get("pv_conf") if info.get("pv") else None


def check_model_for_run(path, model, run: str | Path) -> None:
    """`check_pv_conf` of a model applied to a finished run, against the PV conf it
    recorded."""
    check_pv_conf(path, model, recorded_pv_conf(run))


def run_table(run: str | Path) -> tuple[Dataset, CandidateTable]:
    """A run's dataset and its candidate table, with the PV feature when the run has it."""
    dataset, _ = open_run(run)
    queries = dataset.query_names()
    return dataset, candidate_table(dataset, read_run_candidates(run, queries),
                                    pv=pv_scores(run, queries))


def candidate_table(dataset: Dataset, candidates: dict[str, list[Candidate]],
                    pv: dict[str, dict[int, float]] | None = None,
                    candidate_set: bool = True) -> CandidateTable:
    """The confidence table of a run's candidates on `dataset`: image sizes from its cameras,
    pose errors from its ground truth, its unmapped queries flagged (`candidate_set`: as
    `build_table`'s)."""
    def size(camera) -> tuple[int, int]:
        return camera.width, camera.height

    truth = {q: p for q in candidates if (p := dataset.query_pose(q)) is not None}
    return build_table(candidates, dataset.query_camera,
                       lambda name: size(dataset.database_camera(name)), pv=pv,
                       truth=truth if len(truth) == len(candidates) else None,
                       unmapped=dataset.unmapped_queries, candidate_set=candidate_set)
