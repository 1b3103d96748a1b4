"""Crash-safe HDF5 caches: a folder of immutable shard files, each written whole to a
temporary file and renamed into place, so a process killed at any moment leaves only
complete shards (and perhaps a stray temporary file, which is ignored and cleaned up).

Each shard lists the names it holds in a `names` dataset; names may contain '/' (they become
nested groups, as in hloc's caches). A name written again in a later shard wins.
"""

from __future__ import annotations

import functools
import json
import logging
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import h5py
import numpy as np

from .atomic import atomic_path, clean_temporaries  # noqa: F401  (clean_temporaries: re-exported)
from .jsonfile import write_json

logger = logging.getLogger("core")

# Crash tests: `TRUSTLOC_KILL_AT=STORE:N` makes the process SIGKILL itself right after it has
# renamed shard N of the store folder named STORE into place, a deterministic kill point at
# any stage (features, sfm_matches, candidates.journal, pv.journal). A rerun starts past N.
KILL_AT_ENV = "TRUSTLOC_KILL_AT"


def _kill_if_asked(folder: Path, index: int) -> None:
    spec = os.environ.get(KILL_AT_ENV)
    if spec and spec.rpartition(":")[::2] == (folder.name, str(index)):
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def encode_names(names) -> np.ndarray:
    """Image names as an HDF5 byte-string array, UTF-8 (any file name a user has)."""
    return np.array([str(n).encode("utf-8") for n in names], dtype=bytes)


def decode_names(array) -> list[str]:
    return [bytes(n).decode("utf-8") for n in array]


# The names each shard file holds, in its order, with what each was computed from and
# whether it failed (`ShardedH5.inputs`), by (path, size, mtime): shards are immutable once
# renamed into place, so a worker process that opens a store again (a batch of a few queries
# each) reads only the shards written since, not every shard of a per-query store each time.
_SHARDS: dict[tuple[Path, int, int], dict[str, tuple[object, bool]]] = {}


def _shard_key(shard: Path, folder: Path) -> tuple[Path, int, int]:
    """A shard file's identity; `folder`: its folder, resolved (once for all its shards:
    resolving each shard's path took two thirds of opening a store of 200 shards)."""
    stat = shard.stat()
    return folder / shard.name, stat.st_size, stat.st_mtime_ns


def _shard_contents(shard: Path, key: tuple[Path, int, int]) -> dict[str, tuple[object, bool]]:
    """The names a shard holds → (`inputs` attribute, failed), read in one opening of the
    file (opening it a second time for the attributes was half the cost of a stage's first
    check of its queries)."""
    if key not in _SHARDS:
        with h5py.File(shard, "r") as h5:
            _SHARDS[key] = {n: (h5[n].attrs.get("inputs"), "error" in h5[n].attrs)
                            for n in decode_names(h5["names"][()])}
    return _SHARDS[key]


# What each shard of a store held when a process last read them, in the store's folder:
# {"shards": {file name: {"size", "mtime_ns", "names": [[name, inputs, failed], ...]}}}. A
# fresh process (every command, every worker) opened every shard of every store it read
# for its names, ~1.3 ms a shard: 2,000 shards a command on a finished run of 200 queries.
# An entry is used only while its shard's size and modification time are as recorded
# (shards are immutable once renamed into place, as `_SHARDS` relies on); a missing,
# damaged or stale file only costs the openings it would have saved. Written by whoever
# read at least SAVE_CONTENTS_AFTER shards from their files, best effort (a read-only
# folder, or another process's write at the same moment, leaves it as it was).
CONTENTS_FILE = "contents.json"
SAVE_CONTENTS_AFTER = 8


def _saved_contents(folder: Path) -> dict:
    try:
        saved = json.loads((folder / CONTENTS_FILE).read_text(encoding="utf-8"))["shards"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return saved if isinstance(saved, dict) else {}


def _as_json(contents: dict[str, tuple[object, bool]]) -> bool:
    """Whether JSON gives a shard's contents back as they are (each `inputs` a string or
    None; anything else is not saved, and not taken from the file)."""
    return all(inputs is None or isinstance(inputs, str) for inputs, _ in contents.values())


def _recall(saved: dict, shard: Path, key: tuple[Path, int, int]) -> bool:
    """Whether `saved` holds the shard as it is now (then into `_SHARDS`)."""
    entry = saved.get(shard.name)
    try:
        if (entry["size"], entry["mtime_ns"]) != key[1:]:
            return False
        contents = {str(name): (inputs, bool(failed)) for name, inputs, failed in entry["names"]}
    except (KeyError, TypeError, ValueError):
        return False
    if not _as_json(contents):
        return False
    _SHARDS[key] = contents
    return True


def _save_contents(folder: Path, keys) -> None:
    shards = {}
    for key in keys:
        contents = _SHARDS[key]
        if not _as_json(contents):
            return  # nothing saved
        shards[key[0].name] = {"size": key[1], "mtime_ns": key[2],
                               "names": [[n, i, f] for n, (i, f) in contents.items()]}
    try:
        write_json(folder / CONTENTS_FILE, {"shards": shards}, indent=None)
    except OSError as err:
        logger.debug("%s: contents not saved (%s)", folder, err)


# Shard files a store keeps open at once, the least recently used closed first: a stage's
# worker keeps its stores for a whole run, and kept every shard it had read open, one file
# a query and store — the pose stage of 200 queries failed at its 89th with at most 300
# files open (`ulimit -n`; Debian's default is 1,024: a run of ~330 queries).
MAX_OPEN_SHARDS = 64


class ShardedH5:
    """Read access to every complete shard of a store folder. A group it gives is valid
    until MAX_OPEN_SHARDS other shards of the store have been opened after it."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._where: dict[str, Path] = {}
        self._keys: dict[Path, tuple[Path, int, int]] = {}
        self._handles: OrderedDict[Path, h5py.File] = OrderedDict()
        self.refresh()

    def refresh(self) -> None:
        self._where, self._keys = {}, {}
        if not self.folder.is_dir():
            return
        folder = self.folder.resolve()
        saved, read = None, 0
        for shard in sorted(self.folder.glob("shard-*.h5")):
            try:
                key = _shard_key(shard, folder)
                if key not in _SHARDS:
                    saved = _saved_contents(folder) if saved is None else saved
                    read += not _recall(saved, shard, key)
                names = _shard_contents(shard, key)
            except (OSError, KeyError, UnicodeDecodeError) as err:
                _set_aside(shard, err)
                continue
            self._keys[shard] = key
            for name in names:
                self._where[name] = shard
        if read >= SAVE_CONTENTS_AFTER:
            _save_contents(folder, self._keys.values())

    def shard_of(self, name: str) -> Path:
        return self._where[name]

    def fingerprint(self) -> str:
        """The shards the store's names are read from, with their sizes and modification
        times (a shard is written once, whole), as one string."""
        shards = sorted(set(self._where.values()))
        return json.dumps([[s.name, (st := s.stat()).st_size, st.st_mtime_ns] for s in shards])

    def __contains__(self, name: str) -> bool:
        return name in self._where

    def __len__(self) -> int:
        return len(self._where)

    def names(self) -> list[str]:
        return sorted(self._where)

    def __getitem__(self, name: str) -> h5py.Group:
        shard = self._where[name]
        handle = self._handles.get(shard)
        if handle is None:
            handle = self._handles[shard] = h5py.File(shard, "r")
            if len(self._handles) > MAX_OPEN_SHARDS:
                self._handles.popitem(last=False)[1].close()
        else:
            self._handles.move_to_end(shard)
        return handle[name]

    def inputs(self, name: str) -> tuple[object, bool]:
        """`name`'s `inputs` attribute (the digest of what it was computed from; None
        without one) and whether it failed (an `error` attribute): read once per shard file
        in a process (with its names), as every stage checks them for every query before it
        works."""
        return _SHARDS[self._keys[self._where[name]]][name]

    def close(self) -> None:
        for handle in self._handles.values():
            handle.close()
        self._handles = OrderedDict()

    def __enter__(self) -> ShardedH5:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# The index the next shard of a folder takes, by the folder's resolved path: one past the
# last this process wrote there, with the folder's modification time after that write.
# Listing the folder for each shard made writing a store of N per-query shards cost O(N²):
# 3,000 shards of one attribute in 38.7 s, the last quarter at 19.5 ms a shard (6.3 s so).
_NEXT_SHARD: dict[Path, tuple[int, int]] = {}


def _shard_path(folder: Path, index: int) -> Path:
    return folder / f"shard-{index:06d}.h5"


def _next_index(folder: Path) -> int:
    """One past the highest shard index in `folder`: this process's record of what it wrote
    last where nothing else has changed the folder since (its modification time as recorded,
    that shard still there, none after it); else the folder is listed (another writer, a
    store removed or a shard discarded since)."""
    index, mtime = _NEXT_SHARD.get(folder, (None, None))
    if index is not None and folder.stat().st_mtime_ns == mtime \
            and _shard_path(folder, index - 1).is_file() \
            and not _shard_path(folder, index).exists():
        return index
    existing = sorted(folder.glob("shard-*.h5"))
    return int(existing[-1].stem.split("-")[1]) + 1 if existing else 0


def write_shard(folder: str | Path, items: Mapping[str, Callable[[h5py.Group], None]]) -> Path:
    """Write `items` (name → function filling that name's group) as one new shard."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = folder.resolve()
    index = _next_index(key)
    target = _shard_path(folder, index)
    with atomic_path(target) as tmp, h5py.File(tmp, "w") as h5:
        for name, fill in items.items():
            fill(h5.create_group(name))
        h5.create_dataset("names", data=encode_names(items))
    _NEXT_SHARD[key] = index + 1, key.stat().st_mtime_ns
    _kill_if_asked(folder, index)
    return target


def _set_aside(shard: Path, err: Exception) -> None:
    """A damaged shard (truncated, zero bytes, not HDF5) is renamed, never deleted, and its
    names are recomputed."""
    target = shard.with_name(f"damaged-{shard.name}")
    os.replace(shard, target)
    logger.warning("%s is damaged (%s): set aside as %s; its entries are recomputed",
                   shard, str(err).splitlines()[0], target.name)


def _copy_group(group: h5py.Group, source: Path, name: str) -> None:
    with h5py.File(source, "r") as h5:
        src = h5[name]
        for key in src:
            h5.copy(src[key], group, name=key)
        group.attrs.update(src.attrs)


def discard(folder: str | Path, names) -> None:
    """Drop `names` from a store: each shard holding the live copy of one is rewritten
    without it (the rest of the shard into a new shard first, then the old one removed, so
    a kill in between loses nothing)."""
    folder, names = Path(folder), set(names)
    with ShardedH5(folder) as store:
        where = {n: store.shard_of(n) for n in store.names()}
    for shard in sorted({where[n] for n in names if n in where}):
        keep = [n for n, s in where.items() if s == shard and n not in names]
        if keep:
            write_shard(folder, {n: functools.partial(_copy_group, source=shard, name=n)
                                 for n in keep})
        shard.unlink()


def batches(items: list, size: int) -> Iterator[list]:
    for start in range(0, len(items), size):
        yield items[start:start + size]


MERGED_FROM = "merged_from"  # the merged file's attribute: the shards it was made of


def merge(folder: str | Path, target: str | Path) -> Path:
    """Copy every name of a store into one HDF5 file, written whole and renamed — unless
    `target` was merged from the store's shards as they are now (their names, sizes and
    modification times, kept in its `merged_from` attribute): a rerun that computed nothing
    leaves the file, and so what readers keep of it by its identity, as it was."""
    target = Path(target)
    with ShardedH5(folder) as store:
        source = store.fingerprint()
        if _merged_from(target) == source:
            return target
        with atomic_path(target) as tmp, h5py.File(tmp, "w") as h5:
            for name in store.names():
                group = store[name]
                group.file.copy(group, h5, name=name)
            h5.attrs[MERGED_FROM] = source
    return target


def _merged_from(path: Path) -> str | None:
    try:
        with h5py.File(path, "r") as h5:
            value = h5.attrs.get(MERGED_FROM)
    except (OSError, KeyError):  # missing or unreadable: merged again
        return None
    return None if value is None else str(value)


def is_current(path: Path, names: list[str]) -> bool:
    """Whether `path` is a complete cache of exactly `names` (its `names` dataset), the one
    freshness check of the caches built from the whole database; an unreadable file is
    reported and rebuilt."""
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as h5:
            return decode_names(h5["names"][()]) == names
    except (OSError, KeyError, UnicodeDecodeError):
        logger.warning("%s is unreadable: building it again", path)
        return False
