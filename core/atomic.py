"""Files written whole or not at all: every file trustloc writes is written to a temporary
file beside it, flushed to disk, and renamed onto its name, so a reader (or a rerun after a
kill) never sees half a file; a stray temporary file is ignored and cleaned up."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMPORARY_GLOB = ".*.tmp*"  # `.NAME.RANDOM.tmp.EXT`, as `atomic_path` makes them


@contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside `target` (with its extension, for writers that go by it) to
    write to; renamed onto `target` when the block ends, removed if it raises."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.",
                               suffix=f".tmp{target.suffix}")
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    finally:
        Path(tmp).unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 text whole or not at all."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def clean_temporaries(folder: str | os.PathLike) -> None:
    """Remove what killed writers left behind in `folder`."""
    for tmp in Path(folder).glob(TEMPORARY_GLOB):
        tmp.unlink(missing_ok=True)
    for legacy in Path(folder).glob(".tmp-*"):  # shards' temporaries before atomic_path
        legacy.unlink(missing_ok=True)
