"""A run folder bound to its inputs: every cached stage is valid only for the database and the
query images it was computed from.

`RUN/inputs.json` records, per database image, its camera, its pose and the content of the
files it is read from (image, depth or XYZcut), and per query its camera and image files. A
query's record is also stored as a digest beside its candidates (`inputs` attribute of its
journal entry), so a query renamed, re-shot or re-calibrated is seen as changed.

Contents are SHA-256 hashes (files over 16 MiB: size plus three 1 MiB samples, head, middle
and tail, so a laser scan or an InLoc XYZcut is not read whole); a file's size and mtime are
kept only to skip re-hashing a file that was not touched, so a dataset copied elsewhere
(new paths, new mtimes, same bytes) is still the same input.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.dataset import MapDataset
from core.errors import DataError
from core.jsonfile import read_json_object, write_json

logger = logging.getLogger("localizer")

RECORD = "inputs.json"
RECORD_VERSION = 1
FULL_HASH_LIMIT = 16 << 20
SAMPLE_BYTES = 1 << 20


class InputsChanged(DataError):
    """A run folder's caches were computed from other inputs than the ones given now."""


def _hash_file(path: Path, size: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        if size <= FULL_HASH_LIMIT:
            for block in iter(lambda: handle.read(SAMPLE_BYTES), b""):
                digest.update(block)
        else:
            digest.update(str(size).encode())
            for offset in (0, size // 2, size - SAMPLE_BYTES):
                handle.seek(offset)
                digest.update(handle.read(SAMPLE_BYTES))
    return digest.hexdigest()


def file_record(path: Path, known: dict | None = None) -> dict:
    """{path, size, mtime_ns, sha256} of a file (sha256 None when missing); `known`, the
    record of an earlier look, is reused when the file's path, size and mtime are the same."""
    path = Path(os.path.abspath(path))
    try:
        stat = path.stat()
    except OSError:
        return {"path": str(path), "size": None, "mtime_ns": None, "sha256": None}
    record = {"path": str(path), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    if known and all(known.get(k) == record[k] for k in record) and known.get("sha256"):
        return known
    return {**record, "sha256": _hash_file(path, stat.st_size)}


def _files(records: list[dict]) -> list[tuple]:
    """What of a list of file records is content (not where or when)."""
    return [(r["size"], r["sha256"]) for r in records]


def _pose_values(pose) -> list[float]:
    return [float(v) for v in (*pose.qvec, *pose.t)]


def _file_records(paths: list[Path], known: dict | None) -> list[dict]:
    earlier = (known or {}).get("files", [])
    return [file_record(p, earlier[i] if i < len(earlier) else None)
            for i, p in enumerate(paths)]


def database_record(dataset: MapDataset, name: str, known: dict | None = None) -> dict:
    record = {"camera": dataset.database_camera(name).to_line(name),
              "files": _file_records(dataset.database_files(name), known)}
    if not dataset.poses_from_files:  # else the files hold the pose
        record["pose"] = _pose_values(dataset.database_pose(name))
    return record


def query_record(dataset: MapDataset, name: str, known: dict | None = None) -> dict:
    """A query's camera and files; a query held in memory (no files) by its pixels."""
    record = {"camera": dataset.query_camera(name).to_line(name),
              "files": _file_records(dataset.query_files(name), known)}
    if not record["files"]:
        pixels = np.ascontiguousarray(dataset.query_image(name))
        record["pixels"] = hashlib.sha256(pixels.tobytes()).hexdigest()
    return record


def _content(record: dict) -> dict:
    return {k: (_files(v) if k == "files" else v) for k, v in record.items()}


def _what_changed(old: dict, new: dict) -> str:
    parts = [k for k in ("camera", "pose") if old.get(k) != new.get(k)]
    if _files(old.get("files", [])) != _files(new.get("files", [])):
        changed = [n["path"] for o, n in zip(old.get("files", []), new["files"], strict=False)
                   if (o["size"], o["sha256"]) != (n["size"], n["sha256"])]
        parts.append("file " + (changed[0] if changed else "list"))
    return ", ".join(parts)


def query_digest(record: dict) -> str:
    """A short digest of a query's camera and image content, stored beside its candidates."""
    text = json.dumps(_content(record), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def read_record(out: Path) -> dict | None:
    path = Path(out) / RECORD
    if not path.is_file():
        return None
    record = read_json_object(path, "the run's inputs record", InputsChanged)
    if (record.get("version") != RECORD_VERSION
            or not isinstance(record.get("database"), dict)
            or not isinstance(record.get("queries"), dict)):
        raise InputsChanged(f"{path}: not an inputs record of version {RECORD_VERSION}; "
                            "use a new output folder")
    return record


def write_record(out: Path, record: dict) -> None:
    write_json(Path(out) / RECORD, record, indent=None, sort_keys=True)


def _progress(names: list[str], what: str) -> Iterable[str]:
    """A progress bar where checking can take a while (a large dataset's first look hashes
    every file); `-q`'s default of no bars still holds, as `disable` is not passed."""
    if len(names) < 200:
        return names
    return tqdm(names, desc=f"checking {what}", unit="img", leave=False)


def database_changes(dataset: MapDataset, previous: dict | None) -> tuple[dict, dict[str, str]]:
    """The database's record now, and {name: what changed} against `previous` (names added
    or removed included)."""
    old = (previous or {}).get("database", {})
    names = dataset.database_names()
    now = {n: database_record(dataset, n, old.get(n)) for n in _progress(names, "database")}
    changes = {n: "added" for n in now if n not in old}
    changes |= {n: "removed" for n in old if n not in now}
    changes |= {n: what for n in now if n in old
                if _content(old[n]) != _content(now[n]) and (what := _what_changed(old[n],
                                                                                 now[n]))}
    return now, changes


def query_records(dataset: MapDataset, names: list[str], previous: dict | None) -> dict[str, dict]:
    old = (previous or {}).get("queries", {})
    return {n: query_record(dataset, n, old.get(n)) for n in _progress(names, "queries")}


def describe(changes: dict[str, str], limit: int = 3) -> str:
    shown = [f"{name} ({what})" for name, what in sorted(changes.items())[:limit]]
    more = len(changes) - len(shown)
    return ", ".join(shown) + (f" and {more} more" if more else "")


def is_empty_run(out: Path, caches: Iterable[str]) -> bool:
    return not any((Path(out) / c).exists() for c in caches)


def remove(paths: Iterable[Path]) -> None:
    """Remove cached files and folders (only what `--recompute` asked to redo)."""
    import shutil

    for path in paths:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            os.remove(path)
