"""Crash-safe HDF5 caches: a folder of immutable shard files, each written whole to a
temporary file and renamed into place, so a process killed at any moment leaves only
complete shards (and perhaps a stray temporary file, which is ignored and cleaned up).

Each shard lists the names it holds in a `names` dataset; names may contain '/' (they become
nested groups, as in hloc's caches). A name written again in a later shard wins.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import h5py
import numpy as np


class ShardedH5:
    """Read access to every complete shard of a store folder."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._where: dict[str, Path] = {}
        self._handles: dict[Path, h5py.File] = {}
        self.refresh()

    def refresh(self) -> None:
        self._where = {}
        if not self.folder.is_dir():
            return
        for shard in sorted(self.folder.glob("shard-*.h5")):
            with h5py.File(shard, "r") as h5:
                for name in h5["names"][()]:
                    self._where[name.decode()] = shard

    def __contains__(self, name: str) -> bool:
        return name in self._where

    def __len__(self) -> int:
        return len(self._where)

    def names(self) -> list[str]:
        return sorted(self._where)

    def __getitem__(self, name: str) -> h5py.Group:
        shard = self._where[name]
        if shard not in self._handles:
            self._handles[shard] = h5py.File(shard, "r")
        return self._handles[shard][name]

    def close(self) -> None:
        for handle in self._handles.values():
            handle.close()
        self._handles = {}

    def __enter__(self) -> ShardedH5:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_shard(folder: str | Path, items: Mapping[str, Callable[[h5py.Group], None]]) -> Path:
    """Write `items` (name → function filling that name's group) as one new shard."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    existing = sorted(folder.glob("shard-*.h5"))
    index = int(existing[-1].stem.split("-")[1]) + 1 if existing else 0
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".h5")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as h5:
            for name, fill in items.items():
                fill(h5.create_group(name))
            h5.create_dataset("names", data=np.array(list(items), dtype="S"))
            h5.flush()
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        target = folder / f"shard-{index:06d}.h5"
        os.replace(tmp, target)
        return target
    finally:
        Path(tmp).unlink(missing_ok=True)


def clean_temporaries(folder: str | Path) -> None:
    for tmp in Path(folder).glob(".tmp-*"):
        tmp.unlink(missing_ok=True)


def batches(items: list, size: int) -> Iterator[list]:
    for start in range(0, len(items), size):
        yield items[start:start + size]


def merge(folder: str | Path, target: str | Path) -> Path:
    """Copy every name of a store into one HDF5 file, written whole and renamed."""
    target = Path(target)
    tmp = target.with_name(f".{target.name}.tmp")
    with ShardedH5(folder) as store, h5py.File(tmp, "w") as h5:
        for name in store.names():
            group = store[name]
            group.file.copy(group, h5, name=name)
    os.replace(tmp, target)
    return target
